"""
The benchmarks run end to end: the prepared GPU check (as a CPU dry run, so it works the day a GPU is lent), the
planner-vs-prior evaluation and the multitask benchmark.
"""

import collections
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common import precision as precision_module
from sb3_tdmpc.common.precision import native_bfloat16
from tests.conftest import small_kwargs

ROOT = Path(__file__).resolve().parents[1]


def test_device_check_dry_run_on_cpu(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable}
    result = subprocess.run(
        ["bash", "benchmarks/device_check.sh", "--device", "cpu", "--quick"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1500,
        check=False,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = (tmp_path / "summary.txt").read_text()
    assert re.search(r"CUDA tests +passed", summary)  # collected, and skipped without a GPU
    assert re.search(r"size 1 float32 eager +plan [\d.]+ ms, update [\d.]+ ms, learn [\d.]+ env steps/s", summary)
    assert ("size 1 bfloat16 eager" in summary) == native_bfloat16("cpu")
    assert re.search(r"first run \(README\) +finished in \d+ s wall", summary)
    assert re.search(r"official TD-MPC2, size 5 \(published\) +about 185 env steps/s", summary)
    assert re.search(r"training +finished; 300 of 300 env steps", summary)
    assert re.search(r"training eval return +step 300: -?\d+", summary)
    assert re.search(r"replication +finished", summary)
    assert re.search(r"replication dmc-reacher-easy-v0_1 +last evaluation step 200: \d+", summary)
    # pixels: the three algorithms through compare, episodes of 20 agent steps, the evaluation at agent step 40
    assert re.search(r"pixels +finished after \d+ s wall", summary)
    for algo in ("tdmpc2", "sac", "tdmpc"):
        row = rf"pixels {algo} +40 agent steps \((training [\d.]+ env steps/s|no training episode timed)\)"
        assert re.search(row + r", last evaluation agent step 40: \d+", summary), summary
    pixels = json.loads((tmp_path / "pixels.json").read_text())
    assert list(pixels["runs"]) == ["tdmpc2", "sac", "tdmpc"] and pixels["env"] == "dmc/finger-spin-pixels-v0"
    for name in ("speed_cpu.json", "tests.log", "train.log", "device.txt"):
        assert (tmp_path / name).is_file(), name


def test_planner_vs_prior_evaluates_every_checkpoint_both_ways(tmp_path):
    spec = importlib.util.spec_from_file_location("planner_vs_prior", ROOT / "benchmarks" / "planner_vs_prior.py")
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)

    # a zoo-like run folder: a checkpoint, the final model and the saved arguments
    run = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_1"
    (run / "Pendulum-v1").mkdir(parents=True)
    (run / "Pendulum-v1" / "args.yml").write_text(yaml.dump(collections.OrderedDict(env="Pendulum-v1")))
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs())
    model.learn(60)
    model.save(run / "rl_model_60_steps.zip")
    model.learn(20, reset_num_timesteps=False)
    model.save(run / "rl_model_80_steps.zip")
    model.save(run / "Pendulum-v1.zip")  # the final model, the same as the last checkpoint: evaluated once

    output = tmp_path / "result.json"
    benchmark.main([str(run), "--episodes", "1", "--seed", "3", "--output", str(output)])
    result = json.loads(output.read_text())
    rows = result["runs"]["logs/tdmpc2/Pendulum-v1_1"]  # named from the log folder on, no absolute path
    assert [row["step"] for row in rows] == [60, 80]
    benchmark.main([str(run), "--episodes", "1", "--steps", "80", "--output", str(tmp_path / "only.json")])
    assert [row["step"] for row in json.loads((tmp_path / "only.json").read_text())["runs"]["logs/tdmpc2/Pendulum-v1_1"]] == [
        80
    ]
    # the same numbers as evaluate_policy on the final model, planning and with the prior alone
    for mpc, label in ((True, "planner"), (False, "prior")):
        final = TDMPC2.load(run / "Pendulum-v1.zip", mpc=mpc)
        env = make_vec_env("Pendulum-v1", seed=3)
        returns, _ = evaluate_policy(final, env, n_eval_episodes=1, deterministic=True, return_episode_rewards=True)
        assert rows[-1][f"{label}_mean"] == pytest.approx(returns[0], rel=1e-5)


def test_multitask_benchmark_reports_every_task_of_both_kinds_of_runs(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("multitask_benchmark", ROOT / "benchmarks" / "multitask.py")
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    # a tiny model and planner instead of the published size-1 settings
    monkeypatch.setattr(benchmark, "model_settings", lambda args, seed: {**small_kwargs(learning_starts=20), "seed": seed})
    output = tmp_path / "multitask.json"
    budget = ["--steps-per-task", "40", "--eval-freq", "20", "--eval-episodes", "1"]
    benchmark.main([*budget, "--single-task-envs", "Reacher-v5", "-f", str(tmp_path / "logs"), "--output", str(output)])
    result = json.loads(output.read_text())
    pendulum, reacher = result["runs"]["Pendulum-v1"], result["runs"]["Reacher-v5"]
    assert list(pendulum["multitask"][0]) == list(reacher["multitask"][0]) == ["20", "40"]  # steps of each task
    assert pendulum["single-task"] == [] and list(reacher["single-task"][0]) == ["20", "40"]
    with np.load(tmp_path / "logs" / "multitask_seed0" / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [40, 80]  # transitions of both columns
        last = log["results"][-1][log["episode_tasks"][-1] == 1]  # Reacher's episode of the last evaluation
    assert reacher["multitask"][0]["40"] == pytest.approx(float(last.mean()))
    assert len(result["train_seconds"]["multitask"]) == 1 and len(result["train_seconds"]["single-task"]) == 1


def test_adaptation_benchmark_compares_adapted_and_scratch_runs(tmp_path):
    from sb3_tdmpc.envs import make_multitask_vec_env

    known = ["InvertedPendulum-v5", "Reacher-v5"]
    trained = TDMPC2("MultiInputPolicy", make_multitask_vec_env(known, seed=0), **small_kwargs())
    trained.learn(40)
    trained.save(tmp_path / "multitask.zip")
    output = tmp_path / "adaptation.json"
    budget = ["--steps", "40", "--eval-freq", "20", "--eval-episodes", "1", "--learning-starts", "20", "--jobs", "2"]
    arguments = ["--model", str(tmp_path / "multitask.zip"), "--env", "Pendulum-v1", "--modes", "embedding", "scratch"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "benchmarks/adaptation.py", *arguments, *budget, "-f", str(tmp_path / "logs")]
    result = subprocess.run(
        [*command, "--output", str(output)], cwd=ROOT, env=env, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "embedding     scratch" in result.stdout
    result = json.loads(output.read_text())
    assert list(result["runs"]) == ["embedding", "scratch"]
    for mode in ("embedding", "scratch"):
        assert list(result["runs"][mode][0]) == ["20", "40"] and len(result["train_seconds"][mode]) == 1
        with np.load(tmp_path / "logs" / f"{mode}_seed0" / "evaluations.npz") as log:
            assert result["runs"][mode][0]["40"] == pytest.approx(float(log["results"][-1].mean()))
    assert result["settings"]["trained_tasks"] == known and result["settings"]["model"] == "multitask.zip"


def test_gemm_shapes_benchmark_times_every_shape_dtype_and_row_count(tmp_path):
    output = tmp_path / "gemm.json"
    arguments = ["--rows", "8", "24", "--shapes", "16x8", "18x8", "--calls", "2", "--repeats", "1", "--threads", "1"]
    command = [sys.executable, "benchmarks/gemm_shapes.py", *arguments, "--dtypes", "float32", "--output", str(output)]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(output.read_text())
    assert report["threads"] == 1
    rows = [(row["shape"], row["rows"]) for row in report["results"]]
    assert rows == [("16x8", 8), ("16x8", 24), ("18x8", 8), ("18x8", 24)]
    for row in report["results"]:
        assert row["dtype"] == "float32" and row["linear_us"] > 0 and row["halves_us"] > 0
        in_dim, out_dim = (int(n) for n in row["shape"].split("x"))
        assert row["linear_gflops"] == pytest.approx(2 * row["rows"] * in_dim * out_dim / row["linear_us"] / 1e3)
    assert re.search(r"float32 +18x8 +24 ", result.stdout)


def test_conv_layout_benchmark_times_both_layouts_of_each_conv_stack(tmp_path):
    output = tmp_path / "conv_layout_cpu.json"
    arguments = ["--images", "2", "3", "--repeats", "2", "--threads", "1", "--output", str(output)]
    result = subprocess.run(
        [sys.executable, "benchmarks/conv_layout.py", *arguments], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(output.read_text())
    assert report["threads"] == 1 and report["command"].startswith("python benchmarks/conv_layout.py --images 2 3")
    cells = [(row["algo"], row["shape"], row["images"]) for row in report["results"]]
    assert cells == [
        ("TDMPC2", [9, 64, 64], 2),
        ("TDMPC2", [9, 64, 64], 3),
        ("TDMPC", [9, 84, 84], 2),
        ("TDMPC", [9, 84, 84], 3),
    ]
    for row in report["results"]:
        assert [len(times) for times in row["samples_ms"].values()] == [2, 2]
        assert row["channel_first_ms"] == pytest.approx(np.median(row["samples_ms"]["channel_first"]))
        assert row["speedup"] == pytest.approx(row["channel_first_ms"] / row["channels_last_ms"])
    assert re.search(r"TDMPC +3x9x84x84 +[0-9.]+ +[0-9.]+ +[0-9.]+x", result.stdout)
    page = "\n".join(load_benchmark("results_pages").PAGES["conv_layout_"]("conv_layout_cpu", report))
    assert "   * - TDMPC\n     - 3 x 9x84x84\n" in page and "1 torch thread" in page


def test_product_in_halves_equals_the_whole_product():
    spec = importlib.util.spec_from_file_location("gemm_shapes", ROOT / "benchmarks" / "gemm_shapes.py")
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    x, weight = th.randn(7, 5, dtype=th.float64), th.randn(3, 5, dtype=th.float64)
    th.testing.assert_close(benchmark.product_in_halves(x, weight), x @ weight.T)


def load_learning_benchmark():
    spec = importlib.util.spec_from_file_location("learning_benchmark", ROOT / "benchmarks" / "learning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def learning_results(tmp_path, name: str, first_seed: int, per_seed: list[list[float]], **command) -> Path:
    settings = dict(env="Pendulum-v1", algos=["tdmpc2"], steps=2000, eval_freq=1000, eval_episodes=10)
    settings |= dict(algo_args=[["tdmpc2", "--num-threads 1"]], precisions=["float32"], first_seed=first_seed)
    curve = {"steps": [1000, 2000], "per_seed": per_seed, "mean": np.mean(per_seed, 0).tolist()}
    path = tmp_path / name
    path.write_text(json.dumps({"command": settings | command, "curves": {"tdmpc2 float32": curve}}))
    return path


def test_learning_benchmark_merges_the_runs_of_earlier_results(tmp_path):
    benchmark = load_learning_benchmark()
    from sb3_tdmpc.compare import Curves

    args = benchmark.argparse.Namespace(
        env="Pendulum-v1",
        algos=["tdmpc2"],
        steps=2000,
        eval_freq=1000,
        eval_episodes=10,
        algo_args=[["tdmpc2", "--num-threads 1"]],
        precisions=["float32"],
    )
    ours = {"tdmpc2 float32": Curves("tdmpc2 float32", np.array([1000, 2000]), np.array([[-1300.0, -200.0]]))}
    earlier = benchmark.load_results(learning_results(tmp_path, "a.json", 0, [[-1200.0, -150.0]]))
    curves, seeds = benchmark.merged(ours, {"tdmpc2 float32": [1]}, earlier, args, Path("a.json"), "float32")
    assert seeds == {"tdmpc2 float32": [0, 1]}
    np.testing.assert_array_equal(curves["tdmpc2 float32"].scores, [[-1200.0, -150.0], [-1300.0, -200.0]])
    np.testing.assert_array_equal(curves["tdmpc2 float32"].timesteps, [1000, 2000])
    # a label only the earlier file has (a precision not trained this time) is kept
    both = json.loads(json.dumps(earlier))
    both["curves"]["tdmpc2 bfloat16"] = both["curves"]["tdmpc2 float32"] | {"per_seed": [[-1100.0, -140.0]]}
    curves, seeds = benchmark.merged(ours, {"tdmpc2 float32": [1]}, both, args, Path("a.json"), "float32")
    assert list(curves) == ["tdmpc2 float32", "tdmpc2 bfloat16"]
    assert seeds == {"tdmpc2 float32": [0, 1], "tdmpc2 bfloat16": [0]}
    np.testing.assert_array_equal(curves["tdmpc2 bfloat16"].scores, [[-1100.0, -140.0]])

    with pytest.raises(ValueError, match="seeds \\[1\\] are in both; train other seeds with --first-seed"):
        shifted = earlier | {"command": earlier["command"] | {"first_seed": 1}}
        benchmark.merged(ours, {"tdmpc2 float32": [1]}, shifted, args, Path("a.json"), "float32")
    other_steps = benchmark.load_results(learning_results(tmp_path, "b.json", 0, [[-1.0, -2.0]], steps=3000))
    with pytest.raises(ValueError, match="made with steps=3000, this run has steps=2000"):
        benchmark.merged(ours, {"tdmpc2 float32": [1]}, other_steps, args, Path("b.json"), "float32")
    other_evals = json.loads(json.dumps(earlier))
    other_evals["curves"]["tdmpc2 float32"]["steps"] = [500, 2000]
    with pytest.raises(ValueError, match="evaluated at \\[500, 2000\\], this run at \\[1000, 2000\\]"):
        benchmark.merged(ours, {"tdmpc2 float32": [1]}, other_evals, args, Path("c.json"), "float32")
    # "auto" runs join only runs that computed in the same precision (a bfloat16 machine's auto runs are not float32's)
    auto_args = benchmark.argparse.Namespace(**vars(args) | {"precisions": ["auto"]})
    auto_ours = {"tdmpc2 auto": ours["tdmpc2 float32"]}
    auto_earlier = json.loads(json.dumps(earlier))
    auto_earlier["curves"] = {"tdmpc2 auto": auto_earlier["curves"]["tdmpc2 float32"]}
    auto_earlier["machine"] = {"auto_precision": "bfloat16"}
    curves, seeds = benchmark.merged(auto_ours, {"tdmpc2 auto": [1]}, auto_earlier, auto_args, Path("d.json"), "bfloat16")
    assert seeds == {"tdmpc2 auto": [0, 1]}
    with pytest.raises(ValueError, match="tdmpc2 auto runs computed in bfloat16, this machine's 'auto' is float32"):
        benchmark.check_settings(auto_earlier, auto_args, Path("d.json"), "float32")
    del auto_earlier["machine"]
    with pytest.raises(ValueError, match="do not record what 'auto' computed in"):
        benchmark.merged(auto_ours, {"tdmpc2 auto": [1]}, auto_earlier, auto_args, Path("d.json"), "float32")
    with pytest.raises(FileNotFoundError, match="no such results file"):
        benchmark.load_results(tmp_path / "missing.json")
    (tmp_path / "other.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match=r"not a results file of benchmarks/learning\.py"):
        benchmark.load_results(tmp_path / "other.json")


def test_machine_summary_says_what_auto_precision_computes_in(monkeypatch):
    from sb3_tdmpc.common import hardware

    for native, expected in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(precision_module, "native_bfloat16", lambda device, native=native: native)
        monkeypatch.setattr(hardware, "native_bfloat16", lambda device, native=native: native)
        summary = hardware.machine_summary("cpu")
        assert summary["auto_precision"] == expected and summary["native_bfloat16"] is native
        assert summary["device"] == "cpu" and summary["cpus"] == os.cpu_count() and summary["cpu"]


def load_benchmark(name: str):
    """Import ``benchmarks/<name>.py`` as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_replication_run(log_folder: Path, algo: str, run_id: int, task: str, returns: list[float], repeat: int) -> None:
    """A zoo run folder of ``dmc/<task>-v0`` at ``repeat``: evaluations every 5000 agent steps with ``returns``."""
    env_name = f"dmc-{task}-v0"
    run = log_folder / algo / f"{env_name}_{run_id}"
    (run / env_name).mkdir(parents=True)
    results = np.repeat(np.array(returns)[:, None], 10, axis=1)
    timesteps = 5000 * np.arange(1, len(returns) + 1)
    np.savez(run / "evaluations", timesteps=timesteps, results=results, ep_lengths=np.full(results.shape, 250))
    args = collections.OrderedDict(eval_episodes=10, eval_freq=5000, n_eval_envs=1, n_timesteps=10000, seed=run_id - 1)
    (run / env_name / "args.yml").write_text(yaml.dump(args))
    config = collections.OrderedDict(env_kwargs={"action_repeat": repeat}, n_timesteps=125000, policy="MlpPolicy")
    (run / env_name / "config.yml").write_text(yaml.dump(config))
    train = f"{sys.executable} -m sb3_tdmpc.train --algo {algo} --env dmc/{task}-v0 --seed {run_id - 1} -f {log_folder}"
    (run / env_name / "command.txt").write_text(train)


def test_replication_report_against_the_published_seeds(tmp_path, capsys, monkeypatch):
    replication = load_benchmark("replication")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    # cup-catch, official seeds at 20k / 40k env steps: 387 31 42 549 870 (mean 375.8) / 959 914 950 940 891 (930.8)
    for run_id, returns in enumerate([[300.0, 900.0], [500.0, 950.0]], start=1):
        write_replication_run(logs, "tdmpc", run_id, "cup-catch", returns, repeat=4)
        write_replication_run(logs, "sac", run_id, "cup-catch", [10.0, 20.0], repeat=4)
    output = Path("replication.json")
    arguments = ["--algo", "tdmpc", "--tasks", "cup-catch", "--seeds", "2", "-f", str(logs), "--plot-only"]
    replication.main([*arguments, "--output", str(output)])
    result = json.loads(output.read_text())
    report = result["tasks"]["cup-catch"]
    assert report["steps"] == [20000, 40000] and report["step_unit"] == "env"  # 5000 and 10000 agent steps x 4
    np.testing.assert_allclose(report["ours"]["tdmpc"]["at_published_steps"], [[300, 900], [500, 950]])
    np.testing.assert_allclose(np.mean(report["authors_at_published_steps"], axis=0), [375.8, 930.8])
    assert report["mean_within_authors_seeds"]["tdmpc"] == [True, True]  # 400 in [31, 870], 925 in [891, 959]
    aggregate = result["aggregate"]["40000"]
    assert aggregate["ours:tdmpc"]["iqm"] == pytest.approx(0.925)  # the mean of 0.9 and 0.95 (two values)
    lower, upper = aggregate["ours:tdmpc"]["ci"]
    assert 0.9 <= lower <= 0.925 <= upper <= 0.95
    assert aggregate["paper"]["iqm"] == pytest.approx(np.mean([0.914, 0.94, 0.95]))  # the middle of 5 seeds
    assert "python -m sb3_tdmpc.compare --algos tdmpc sac --env dmc/cup-catch-v0" in result["compare_commands"]["cup-catch"]
    assert "--env-kwargs action_repeat:4" in result["compare_commands"]["cup-catch"]  # SAC at TD-MPC's action repeat
    assert (
        "| cup-catch | 40,000 | 925 [900, 950] (n=2) | 20 [20, 20] (n=2) | 931 [891, 959] (n=5) | yes |"
        in capsys.readouterr().out
    )
    assert str(tmp_path) not in output.read_text()
    # the results page's plot of it: one panel per task
    pages = load_benchmark("results_pages")
    pages.plot_replication(result, tmp_path / "replication.png")
    assert (tmp_path / "replication.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = "\n".join(pages.replication_page({"replication_tdmpc": result}))
    assert ".. image:: /results/plots/replication_tdmpc.png" in page and "cup-catch, env" in page


def test_replication_report_uses_the_seeds_that_reached_each_point(tmp_path, capsys, monkeypatch):
    replication = load_benchmark("replication")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    # TD-MPC: seed 1 has reached 20k env steps only; SAC: no seed has reached 40k
    for run_id, returns in enumerate([[300.0, 900.0], [500.0]], start=1):
        write_replication_run(logs, "tdmpc", run_id, "cup-catch", returns, repeat=4)
        write_replication_run(logs, "sac", run_id, "cup-catch", [10.0], repeat=4)
    output = Path("replication.json")
    arguments = ["--algo", "tdmpc", "--tasks", "cup-catch", "--seeds", "2", "-f", str(logs), "--plot-only"]
    replication.main([*arguments, "--output", str(output)])
    text = output.read_text()
    assert "NaN" not in text  # strict JSON: a point not reached is null
    result = json.loads(text)
    report = result["tasks"]["cup-catch"]
    assert report["ours"]["tdmpc"]["per_seed"] == [[300.0, 900.0], [500.0, None]]
    assert report["ours"]["tdmpc"]["at_published_steps"] == [[300.0, 900.0], [500.0, None]]
    assert report["mean_within_authors_seeds"]["tdmpc"] == [True, True]  # 400 in [31, 870]; seed 0's 900 in [891, 959]
    assert result["aggregate"]["40000"]["ours:tdmpc"]["iqm"] == pytest.approx(0.9)
    assert result["aggregate"]["40000"]["ours:sac"] is None
    assert list(result["aggregate"]["40000"]) == ["ours:tdmpc", "ours:sac", "paper"]
    out = capsys.readouterr().out
    assert "| cup-catch | 40,000 | 900 [900, 900] (n=1) | not reached | 931 [891, 959] (n=5) | yes |" in out
    assert re.search(r"\| 40,000 \| 0\.900 \[[0-9.]+, [0-9.]+\] \| not reached \| 0\.\d+ \[", out)
    pages = load_benchmark("results_pages")
    page = "\n".join(pages.replication_page({"replication_tdmpc": result}))
    assert "not reached" in page
    pages.plot_replication(result, tmp_path / "replication.png")  # a mean over the seeds that reached each point
    assert (tmp_path / "replication.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_replication_report_merges_the_runs_of_an_earlier_report(tmp_path, capsys, monkeypatch):
    replication = load_benchmark("replication")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    for run_id, returns in enumerate([[300.0, 900.0], [500.0, 950.0]], start=1):  # seeds 0 and 1
        write_replication_run(logs, "tdmpc", run_id, "cup-catch", returns, repeat=4)
        write_replication_run(logs, "sac", run_id, "cup-catch", [10.0, 20.0], repeat=4)
    arguments = ["--algo", "tdmpc", "--tasks", "cup-catch", "--seeds", "3", "-f", str(logs), "--plot-only"]
    replication.main([*arguments, "--output", "earlier.json"])
    earlier = json.loads(Path("earlier.json").read_text())
    assert earlier["tasks"]["cup-catch"]["seeds"] == {"tdmpc": [0, 1], "sac": [0, 1]}
    # the log folder is gone; seed 2 is trained, and seed 0 again (it replaces the recorded seed 0)
    shutil.rmtree(logs)
    write_replication_run(logs, "tdmpc", 3, "cup-catch", [100.0, 800.0], repeat=4)  # seed 2
    write_replication_run(logs, "tdmpc", 1, "cup-catch", [350.0, 920.0], repeat=4)  # seed 0
    with pytest.raises(subprocess.CalledProcessError):  # without --merge, compare finds no SAC run
        replication.main([*arguments, "--output", "merged.json"])
    replication.main([*arguments, "--output", "merged.json", "--merge", "earlier.json"])
    result = json.loads(Path("merged.json").read_text())
    report = result["tasks"]["cup-catch"]
    assert report["seeds"] == {"tdmpc": [0, 2, 1], "sac": [0, 1]}
    assert report["ours"]["tdmpc"]["at_published_steps"] == [[350.0, 920.0], [100.0, 800.0], [500.0, 950.0]]
    assert report["ours"]["sac"]["at_published_steps"] == [[10.0, 20.0], [10.0, 20.0]]
    assert report["action_repeats"] == {"tdmpc": [4, 4, 4], "sac": [4, 4]}
    assert [origin["command"] for origin in report["origins"]["tdmpc"]] == [
        result["command"],
        result["command"],
        earlier["command"],
    ]
    # a run found on disk records the command that trained it, portable (no absolute path of this machine)
    assert [origin["train_command"] for origin in report["origins"]["tdmpc"][:2]] == [
        "python -m sb3_tdmpc.train --algo tdmpc --env dmc/cup-catch-v0 --seed 0 -f logs",
        "python -m sb3_tdmpc.train --algo tdmpc --env dmc/cup-catch-v0 --seed 2 -f logs",
    ]
    assert report["mean_within_authors_seeds"]["tdmpc"] == [True, False]  # 316.7 in [31, 870]; 890 below 891
    assert "| cup-catch | 40,000 | 890 [800, 950] (n=3) | 20 [20, 20] (n=2) |" in capsys.readouterr().out
    pages = load_benchmark("results_pages")
    page = "\n".join(pages.replication_page({"replication_tdmpc": result}))
    trained = "python -m sb3_tdmpc.train --algo {} --env dmc/cup-catch-v0 --seed {} -f logs"
    assert (
        "Read from an earlier report (the evaluations it stored): "
        f"tdmpc cup-catch seed 1 (trained with ``{trained.format('tdmpc', 1)}``), "
        f"sac cup-catch seed 0 (trained with ``{trained.format('sac', 0)}``), "
    ) in page
    assert f"``{earlier['command']}``" in page
    # a merge of the merged report keeps where each run came from
    replication.main([*arguments, "--output", "again.json", "--merge", "merged.json"])
    again = json.loads(Path("again.json").read_text())["tasks"]["cup-catch"]
    assert again["seeds"] == report["seeds"] and again["origins"]["tdmpc"][2]["command"] == earlier["command"]
    # the runs read from merged.json now: their train commands are on the page, under merged.json's command
    shutil.rmtree(logs)
    write_replication_run(logs, "tdmpc", 4, "cup-catch", [200.0, 910.0], repeat=4)  # seed 3
    write_replication_run(logs, "sac", 4, "cup-catch", [10.0, 20.0], repeat=4)
    replication.main([*arguments, "--output", "fourth.json", "--merge", "merged.json"])
    page = "\n".join(pages.replication_page({"replication_tdmpc": json.loads(Path("fourth.json").read_text())}))
    assert f"tdmpc cup-catch seed 2 (trained with ``{trained.format('tdmpc', 2)}``)" in page
    with pytest.raises(SystemExit):
        replication.main([*arguments, "--merge", "missing.json"])
    Path("other.json").write_text(json.dumps({**earlier, "algo": "tdmpc2"}))
    with pytest.raises(SystemExit):
        replication.main([*arguments, "--merge", "other.json"])
    err = capsys.readouterr().err
    assert "--merge missing.json: no such file" in err and "not a replication report of --algo tdmpc" in err


def test_curves_of_runs_of_different_lengths_truncate_or_pad(tmp_path):
    from sb3_tdmpc.compare import load_curves, values_at

    for run_id, returns in enumerate([[300.0, 900.0], [500.0]], start=1):
        write_replication_run(tmp_path, "tdmpc", run_id, "cup-catch", returns, repeat=4)
    runs = [tmp_path / "tdmpc" / f"dmc-cup-catch-v0_{run_id}" for run_id in (1, 2)]
    truncated = load_curves("tdmpc", runs, "reward")
    np.testing.assert_array_equal(truncated.timesteps, [5000])
    np.testing.assert_array_equal(truncated.scores, [[300.0], [500.0]])
    padded = load_curves("tdmpc", runs, "reward", pad=True)
    np.testing.assert_array_equal(padded.timesteps, [5000, 10000])
    np.testing.assert_array_equal(padded.scores, [[300.0, 900.0], [500.0, np.nan]])
    # each run is interpolated within the evaluations it has, NaN beyond them
    values = values_at(padded, np.array([5000.0, 7500.0, 10000.0]))
    np.testing.assert_allclose(values, [[300, 600, 900], [500, np.nan, np.nan]])


def test_an_evaluation_within_an_episode_after_a_published_point_matches_it():
    replication = load_benchmark("replication")
    from sb3_tdmpc.compare import Curves

    # evaluations at 21000 (after the episode that began at 20k, as the official code evaluates) and at 40000
    curves = Curves("tdmpc", np.array([21000, 40000]), np.array([[300.0, 900.0]]))
    values = replication.values_at_published_steps(curves, [20000, 30000, 40000, 60000], episode_steps=1000)
    np.testing.assert_allclose(values[0, [0, 2]], [300.0, 900.0])
    assert values[0, 1] == pytest.approx(300 + 600 * 9 / 19)  # between evaluations: interpolated
    assert np.isnan(values[0, 3])  # not reached


def test_replication_passes_the_ray_flags_to_compare_instead_of_jobs():
    replication = load_benchmark("replication")
    args = replication.parse_args(["--tasks", "cup-catch", "--ray-address", "local", "--gpus-per-run", "0.5"])
    argv = replication.compare_argv(args, "cup-catch")
    assert "--jobs" not in argv
    start = argv.index("--ray-address")
    assert argv[start : start + 7] == [
        "--ray-address",
        "local",
        "--cpus-per-run",
        "1.0",
        "--gpus-per-run",
        "0.5",
        "--max-retries",
    ]
    from sb3_tdmpc import compare

    assert compare.parse_args(argv).gpus_per_run == 0.5  # compare accepts what the benchmark passes
    local = replication.compare_argv(replication.parse_args(["--tasks", "cup-catch", "--jobs", "3"]), "cup-catch")
    assert "--ray-address" not in local and local[local.index("--jobs") + 1] == "3"


def test_tdmpc_replication_trains_the_episode_after_its_last_evaluation():
    # the official loop evaluates at 40k env steps after the updates of the episode that begins there: 10,000 agent
    # steps at action repeat 4, and one episode of 250 more
    replication = load_benchmark("replication")
    argv = replication.compare_argv(replication.parse_args(["--algo", "tdmpc", "--tasks", "cup-catch"]), "cup-catch")
    assert argv[argv.index("-n") + 1] == "10250" and argv[argv.index("--eval-freq") + 1] == "5000"
    argv = replication.compare_argv(replication.parse_args(["--algo", "tdmpc", "--steps", "20000"]), "cup-catch")
    assert argv[argv.index("-n") + 1] == "5250"  # past the seed phase's 5000 steps: its burst of updates comes first
    argv = replication.compare_argv(replication.parse_args(["--algo", "tdmpc2", "--tasks", "cup-catch"]), "cup-catch")
    assert argv[argv.index("-n") + 1] == "100000"  # TD-MPC2 updates every step and evaluates at its step


def test_mutation_coverage_merge_test_order_and_exit_codes():
    mutation = load_benchmark("mutation")
    old = {f"tests/test_a.py::{name}": {"seconds": 1.0} for name in ("test_x[1-2]", "test_x[3-4]", "test_y", "test_xy")}
    old["tests/test_b.py::test_z"] = {"seconds": 2.0}
    added = {"tests/test_a.py::test_x[1-2-True]": {"seconds": 3.0}}
    # the files and ids (parametrized ones included) of which a coverage holds no record
    traced = ["tests/test_a.py", "tests/test_a.py::test_x", "tests/test_b.py::test_z"]
    assert mutation.untraced_tests(old, [*traced, "tests/test_c.py", "tests/test_b.py::test_w"]) == [
        "tests/test_c.py",
        "tests/test_b.py::test_w",
    ]
    # an id drops its parametrizations that no longer exist, and nothing else
    merged = mutation.merged_coverage(old, added, ["tests/test_a.py::test_x"])
    assert sorted(merged) == sorted(["tests/test_a.py::test_x[1-2-True]", *list(old)[2:]])
    # a file drops all of its records
    assert sorted(mutation.merged_coverage(old, added, ["tests/test_a.py"])) == sorted([*added, "tests/test_b.py::test_z"])
    # the tests of a mutant's line: those written for it first, then those that killed most, then the fastest
    mutant = mutation.Mutant("m", "f", 0, "constant", 3, 0, 3, "1", "2", "x = 1")
    lines = {str(mutation.module_path("m")): [3]}
    coverage = {name: {"seconds": seconds, "passed": True, "lines": lines} for name, seconds in [("a", 1), ("b", 2), ("c", 5)]}
    assert mutation.covering_tests(mutant, coverage, 60, 60, {"b": 3}) == [("b", 2), ("a", 1), ("c", 5)]
    assert mutation.covering_tests(mutant, coverage, 60, 60, {"b": 3}, frozenset({"c"})) == [("c", 5), ("b", 2), ("a", 1)]
    assert mutation.covering_tests(mutant, coverage, 60, 3, {}) == [("a", 1), ("b", 2)]  # within the budget
    assert [mutation.outcome(code) for code in (0, 1, 2, 3, 4, 5, 99, -11)] == [
        "survived", "killed", "killed", "error", "error", "error", "error", "killed"
    ]  # fmt: skip


def test_mutation_notes_show_as_written_in_the_results_page():
    pages = load_benchmark("results_pages")
    text = r"the per-tensor lerp_ and *args of a|b, `x` in C:\dir, snake_case kept"
    assert pages.plain_text(text) == r"the per-tensor lerp\_ and \*args of a\|b, \`x\` in C:\\dir, snake_case kept"
    from docutils.core import publish_string

    html = publish_string(pages.plain_text(text), writer="html", settings_overrides={"report_level": 2}).decode()
    assert "lerp_ and *args of a|b, `x` in C:\\dir, snake_case kept" in html


def test_mutation_page_names_the_test_files_of_each_module():
    pages = load_benchmark("results_pages")
    mutants = [{"module": "a"}, {"module": "b"}]
    same = {
        "test_files": ["t1.py"],
        "test_files_by_module": {"a": ["t1.py"], "b": ["t1.py"], "c": ["t2.py"]},
        "mutants": mutants,
    }
    assert pages.mutation_test_files_text(same) == "``t1.py``."  # module c has no mutant in the file
    differ = {**same, "test_files_by_module": {"a": ["t1.py"], "b": ["t2.py", "t3.py"]}}
    assert pages.mutation_test_files_text(differ) == "per module: ``a``: ``t1.py``; ``b``: ``t2.py``, ``t3.py``."
    assert pages.mutation_test_files_text({"test_files": ["t1.py"], "mutants": mutants}) == "``t1.py``."  # older files


def test_mutation_coverage_follows_the_unchanged_lines_of_a_changed_source():
    mutation = load_benchmark("mutation")
    old, new = "a\nb\nc\nd\n", "a\nnew\nb\nC\nd\n"  # a line added after line 1, line 3 changed
    assert mutation.line_mapping(old, new) == {1: 1, 2: 3, 4: 5}
    coverage = {"t": {"seconds": 1.0, "passed": True, "lines": {"m.py": [1, 2, 3, 4], "other.py": [2]}}}
    moved = mutation.remapped_coverage(coverage, {"m.py": old, "other.py": "x\ny\n"}, {"m.py": new, "other.py": "x\ny\n"})
    assert moved["t"]["lines"] == {"m.py": [1, 3, 5], "other.py": [2]}  # the changed line has no record left


def test_mutation_testing_kills_a_changed_operator_and_names_the_equivalent_survivors(tmp_path):
    """benchmarks/mutation.py on two lines of two_hot and symlog, against tests/test_math.py."""
    output = tmp_path / "mutation.json"
    command = [sys.executable, "benchmarks/mutation.py", "--modules", "sb3_tdmpc.common.distributional"]
    tests = [f"tests/test_math.py::test_{name}" for name in ("symlog_symexp_inverse", "two_hot_expectation_and_clamping")]
    command += ["--test-files", *tests, "--only-lines", "14,41", "--output", str(output)]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    data = json.loads(output.read_text())
    by_text = {(mutant["line"], mutant["original"], mutant["mutated"]): mutant for mutant in data["mutants"]}
    # symlog's sign(x) * log1p(|x|) with / instead of *: test_math's symlog tests fail
    assert by_text[(14, "th.sign(x) * th.log1p(th.abs(x))", "th.sign(x) / th.log1p(th.abs(x))")]["status"] == "killed"
    # two_hot's clamp of the lower bin: 0 -> 1 is caught, the other three change nothing and say why
    assert by_text[(41, "0", "1")]["status"] == "killed"
    for original, mutated in (("num_bins - 1", "num_bins + 1"), ("1", "2"), ("0.0", "1.0")):
        mutant = by_text[(41, original, mutated)]
        assert mutant["status"] == "survived" and mutant["equivalent"], mutant
    (row,) = data["summary"]
    assert row["mutants"] == len(data["mutants"]) == row["killed"] + row["survived"] == 5
    assert row["equivalent"] == 3 and row["score"] == 0.4 and row["score_without_equivalent"] == 1.0
    assert data["machine"]["cpus"] == os.cpu_count() and data["versions"]["sb3_tdmpc"]
    assert "| sb3_tdmpc.common.distributional | 5 | 2 |" in result.stdout
    # a run of fewer lines keeps the results of the lines it leaves out
    command = [sys.executable, "benchmarks/mutation.py", "--modules", "sb3_tdmpc.common.distributional", "--test-files"]
    command += [*tests, "--only-lines", "14", "--output", str(output), "--rerun-survivors"]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "(0 to run)" in result.stdout  # line 14's mutant was killed: nothing to rerun
    again = json.loads(output.read_text())
    assert [(m["line"], m["status"]) for m in again["mutants"]] == [(m["line"], m["status"]) for m in data["mutants"]]
    assert again["test_files_by_module"]["sb3_tdmpc.common.distributional"] == tests
    # a coverage file naming a test that no longer exists: the mutant's run says nothing of it, an error (not a kill)
    stale = tmp_path / "stale_coverage.json"
    covered = {str(ROOT / "sb3_tdmpc" / "common" / "distributional.py"): [14]}
    stale.write_text(json.dumps({"tests/test_math.py::test_gone": {"seconds": 0.1, "passed": True, "lines": covered}}))
    command = [sys.executable, "benchmarks/mutation.py", "--modules", "sb3_tdmpc.common.distributional", "--only-lines"]
    command += ["14", "--coverage", str(stale), "--output", str(tmp_path / "stale.json"), "--max-mutants", "1"]
    result = subprocess.run(
        [*command, "--test-files", "tests/test_math.py"], cwd=ROOT, capture_output=True, text=True, timeout=900
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (mutant,) = json.loads((tmp_path / "stale.json").read_text())["mutants"]
    assert mutant["status"] == "error" and mutant["killed_by"] is None
    # a --coverage file traced on other test files is refused (its mutants would count as not covered)
    result = subprocess.run([*command, "--test-files", "tests/test_planner.py"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 1 and "holds no test of tests/test_planner.py" in result.stderr, result.stderr[-3000:]


PIXEL_ENV = "dmc-finger-spin-pixels-v0"


def write_pixel_run(
    logs: Path, algo: str, run_id: int, episodes: list[tuple[int, float, float]], model: dict, continues: Path | None = None
) -> Path:
    """
    A zoo run folder of ``dmc/finger-spin-pixels-v0`` with a ``Monitor`` file of ``episodes`` (length, return, time
    since the run's start), its final model's ``data`` and, for a run continued with ``train -i``, the model it loaded.
    """
    run = logs / algo / f"{PIXEL_ENV}_{run_id}"
    (run / PIXEL_ENV).mkdir(parents=True)
    lines = ['#{"t_start": 0.0, "env_id": "dmc/finger-spin-pixels-v0"}', "r,l,t"]
    (run / "0.monitor.csv").write_text("\n".join([*lines, *(f"{r},{length},{t}" for length, r, t in episodes)]) + "\n")
    with zipfile.ZipFile(run / f"{PIXEL_ENV}.zip", "w") as archive:
        archive.writestr("data", json.dumps(model))
    args = collections.OrderedDict(eval_episodes=3, eval_freq=40, n_eval_envs=1, n_timesteps=85, seed=0)
    if continues is not None:
        args["trained_agent"] = str(continues / f"{PIXEL_ENV}.zip")
    (run / PIXEL_ENV / "args.yml").write_text(yaml.dump(args))
    (run / PIXEL_ENV / "config.yml").write_text(yaml.dump(collections.OrderedDict(policy="CnnPolicy")))
    command = f"{sys.executable} -m sb3_tdmpc.train --algo {algo} --env dmc/finger-spin-pixels-v0 -f {logs} -n 85"
    (run / PIXEL_ENV / "command.txt").write_text(command + ("" if continues is None else f" -i {continues}"))
    return run


def test_pixels_report_follows_continued_runs_and_times_each_phase(tmp_path, monkeypatch, capsys):
    pixels = load_benchmark("pixels")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    # 10-step episodes, 20 seed steps, an evaluation (3 episodes) every 40 steps; the first run stops at step 55
    first = write_pixel_run(
        logs,
        "tdmpc2",
        1,
        [(10, 1.0, 5.0), (10, 3.0, 6.0), (10, 4.0, 50.0), (10, 0.0, 60.0), (10, 0.0, 82.0)],
        {"num_timesteps": 55, "learning_starts": 20},
    )
    second = write_pixel_run(
        logs,
        "tdmpc2",
        2,
        [(10, 0.0, 100.0), (10, 6.0, 110.0), (10, 0.0, 126.0)],
        {"num_timesteps": 85, "learning_starts": 20},
        continues=first,
    )
    np.savez(second / "evaluations", timesteps=[40, 80], results=[[0.0] * 3, [300.0] * 3], ep_lengths=[[10] * 3] * 2)
    sac = write_pixel_run(logs, "sac", 1, [(10, 2.0, 4.0), (10, 4.0, 8.0)], {"num_timesteps": 20, "learning_starts": 5})
    np.savez(sac / "evaluations", timesteps=[10], results=[[7.0] * 3], ep_lengths=[[10] * 3])
    output = Path("pixels.json")
    pixels.main(["--algos", "tdmpc2", "sac", "-f", str(logs), "--conditions", "nothing else", "--output", str(output)])
    result = json.loads(output.read_text())
    report = result["runs"]["tdmpc2"]
    assert report["runs"] == [f"logs/tdmpc2/{PIXEL_ENV}_1", f"logs/tdmpc2/{PIXEL_ENV}_2"]
    assert len(report["commands"]) == 2 and all(
        command.startswith("python -m sb3_tdmpc.train") for command in report["commands"]
    )
    assert report["eval_steps"] == [40, 80] and report["eval_returns"] == [0.0, 300.0] and report["agent_steps"] == 85
    assert report["seed_phase_returns"] == [1.0, 3.0] and report["action_repeat"] == 2
    # training episodes by block of eval_freq = 40 agent steps: (20, 30] and (30, 40]; (40, 50], (55, 65], (65, 75]; (75, 85]
    assert report["training_returns"] == [
        {"from": 0, "to": 40, "mean": 2.0, "episodes": 2, "returns": [4.0, 0.0]},
        {"from": 40, "to": 80, "mean": 2.0, "episodes": 3, "returns": [0.0, 0.0, 6.0]},
        {"from": 80, "to": 120, "mean": 0.0, "episodes": 1, "returns": [0.0]},
    ]
    assert result["runs"]["sac"]["training_returns"] == [{"from": 0, "to": 40, "mean": 4.0, "episodes": 1, "returns": [4.0]}]
    speed = report["throughput"]
    # seed phase: the second episode only (the first holds the run's start), 10 agent steps = 20 env steps in 1 s
    assert speed["seed_phase_env_steps_per_s"] == pytest.approx(20.0) and speed["seed_phase_episodes"] == 1
    # training: (30, 40] and (65, 75], 10 s each; (20, 30] holds the seed-phase updates, (55, 65] a run's start
    assert speed["training_env_steps_per_s"] == pytest.approx(2.0) and speed["training_episodes"] == 2
    assert speed["training_env_steps_per_s_by_run"] == pytest.approx([2.0, 2.0])  # one such episode in each run
    # (40, 50] took 22 s, (75, 85] 16 s: 12 s and 6 s beyond a training episode, over 3 evaluation episodes each
    assert speed["eval_seconds_per_episode"] == pytest.approx(3.0) and speed["evaluations_timed"] == 2
    assert result["runs"]["sac"]["eval_returns"] == [7.0] and result["runs"]["sac"]["throughput"]["training_episodes"] == 0
    assert result["random_actions"] == {"episodes": 2, "mean": 2.0, "max": 3.0}
    assert result["published"]["agent_steps"] == 100000 and result["published"]["seeds"] == 3
    assert 977 <= result["published"]["min"] <= result["published"]["mean"] <= result["published"]["max"] <= 990
    assert result["conditions"] == "nothing else" and str(tmp_path) not in output.read_text()
    assert re.search(r"^tdmpc2 +0\.0 +300\.0$", capsys.readouterr().out, re.MULTILINE)
    pages = load_benchmark("results_pages")
    page = "\n".join(pages.pixels_page("pixels_finger-spin-pixels", result))
    assert "40 (80)" in page and "     - 300" in page and "mean return 2 over 2 episodes, highest 3" in page
    training = page[page.index("Training episodes after the seed phase") :]
    assert "     - 1-40\n     - 41-80\n     - 81-120\n   * - tdmpc2\n     - 2 (2)\n     - 2 (3)\n     - 0 (1)" in training
    assert "   * - sac\n     - 4 (1)\n     - n/a\n     - n/a" in training
    pages.plot_pixels(result, tmp_path / "pixels.png")
    assert (tmp_path / "pixels.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pixels_report_refuses_a_chain_whose_earlier_run_is_gone(tmp_path, monkeypatch):
    pixels = load_benchmark("pixels")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    second = write_pixel_run(logs, "tdmpc2", 2, [(10, 0.0, 1.0)], {"num_timesteps": 10}, continues=logs / "tdmpc2" / "gone")
    np.savez(second / "evaluations", timesteps=[10], results=[[0.0] * 3], ep_lengths=[[10] * 3])
    with pytest.raises(FileNotFoundError, match="gone, which does not exist"):
        pixels.main(["--algos", "tdmpc2", "-f", str(logs), "--output", "pixels.json"])


def test_pixels_report_of_a_continued_run_still_before_its_first_evaluation(tmp_path, monkeypatch):
    """The evaluations come from the run it continues, the steps from its finished episodes (it saved no model yet)."""
    pixels = load_benchmark("pixels")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    first = write_pixel_run(logs, "tdmpc2", 1, [(10, 1.0, 1.0), (10, 2.0, 2.0)], {"num_timesteps": 20, "learning_starts": 20})
    np.savez(first / "evaluations", timesteps=[20], results=[[5.0] * 3], ep_lengths=[[10] * 3])
    second = write_pixel_run(logs, "tdmpc2", 2, [(10, 0.0, 30.0), (10, 0.0, 40.0)], {}, continues=first)
    (second / f"{PIXEL_ENV}.zip").unlink()
    pixels.main(["--algos", "tdmpc2", "-f", str(logs), "--output", "pixels.json"])
    report = json.loads(Path("pixels.json").read_text())["runs"]["tdmpc2"]
    assert report["eval_steps"] == [20] and report["eval_returns"] == [5.0]
    assert report["agent_steps"] == 40 and report["learning_starts"] == 20
    assert report["throughput"]["training_env_steps_per_s"] == pytest.approx(2.0)  # (30, 40] in 10 s


def test_pixels_report_holds_the_evaluations_of_every_run_of_the_chain(tmp_path, monkeypatch):
    """A run without evaluations between two with them (stopped before its first): the chain's evaluations, all of them."""
    pixels = load_benchmark("pixels")
    monkeypatch.chdir(tmp_path)
    logs = Path("logs")
    first = write_pixel_run(logs, "tdmpc2", 1, [(10, 1.0, 1.0), (10, 2.0, 2.0)], {"num_timesteps": 20, "learning_starts": 20})
    np.savez(first / "evaluations", timesteps=[20], results=[[5.0] * 3], ep_lengths=[[10] * 3])
    second = write_pixel_run(logs, "tdmpc2", 2, [(10, 0.0, 30.0)], {"num_timesteps": 30}, continues=first)
    third = write_pixel_run(logs, "tdmpc2", 3, [(10, 0.0, 30.0)], {"num_timesteps": 40}, continues=second)
    np.savez(third / "evaluations", timesteps=[40], results=[[8.0] * 3], ep_lengths=[[10] * 3])
    pixels.main(["--algos", "tdmpc2", "-f", str(logs), "--output", "pixels.json"])
    report = json.loads(Path("pixels.json").read_text())["runs"]["tdmpc2"]
    assert report["eval_steps"] == [20, 40] and report["eval_returns"] == [5.0, 8.0]


def test_pixels_throughput_where_updates_follow_episodes():
    # Episodes of 100 agent steps, 1 s each with no update; learning_starts 200: updating after episodes, the burst
    # (1000 s) follows the episode ending at 300 and lands in the time of the one ending at 400, an evaluation due at
    # 400 (50 s) in that of the one ending at 600; the training episodes after them take 11 s (100 updates).
    pixels = load_benchmark("pixels")
    seconds = [1, 1, 1, 1011, 11, 61, 11]
    episodes = [pixels.Episode(100 * i, 100 * (i + 1), s, 0.0, i == 0, 0) for i, s in enumerate(seconds)]
    speed = pixels.throughput(episodes, 200, [400], 1, 2, after_episodes=True)
    assert speed["training_env_steps_per_s"] == pytest.approx(2 * 200 / 22)  # the episodes ending at 500 and 700
    assert speed["eval_seconds_per_episode"] == pytest.approx(50)
    assert speed["seed_phase_env_steps_per_s"] == pytest.approx(2 * 100 / 1)  # the second episode (the first is a run's)
