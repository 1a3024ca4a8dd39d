"""``sb3_tdmpc.compare`` on hand-made run folders (no training): the band, the plot and results.md."""

import json
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_tdmpc.compare import (
    PAPER_RESULTS_DEFAULT,
    Curves,
    confidence_band,
    draw_curves,
    format_cell,
    load_paper_curves,
    main,
)

ENV_ID = "Pendulum-v1"


def write_zoo_run(
    log_folder: Path,
    algo: str,
    run_id: int,
    returns: list[float],
    seed: int,
    eval_freq: int = 1000,
    eval_episodes: int = 3,
    n_eval_envs: int = 2,
    n_timesteps: int = -1,
    env_name: str = ENV_ID,
) -> Path:
    """
    Write a run folder as the zoo does (``exp_manager._save_config`` and SB3's ``EvalCallback``): one evaluation
    every ``eval_freq`` steps, all episodes of an evaluation returning ``returns[i]``, the yml's budget 5000 steps.
    """
    run = log_folder / algo / f"{env_name}_{run_id}"
    (run / env_name).mkdir(parents=True)
    results = np.repeat(np.array(returns)[:, None], eval_episodes, axis=1)
    timesteps = eval_freq * np.arange(1, len(returns) + 1)
    np.savez(run / "evaluations", timesteps=timesteps, results=results, ep_lengths=np.full(results.shape, 200))
    args = {"algo": algo, "env": ENV_ID, "eval_episodes": eval_episodes, "eval_freq": eval_freq, "log_folder": "logs"}
    args |= {"n_eval_envs": n_eval_envs, "n_timesteps": n_timesteps, "seed": seed}
    with open(run / env_name / "args.yml", "w") as file:
        yaml.dump(OrderedDict(sorted(args.items())), file)
    with open(run / env_name / "config.yml", "w") as file:
        yaml.dump(OrderedDict([("n_timesteps", 5000.0), ("policy", "MlpPolicy")]), file)
    return run


def read_results(output: Path) -> str:
    return (output / "results.md").read_text()


def test_band_stays_within_the_runs():
    # Two runs far apart: the 95% t-interval of their mean (t = 12.7) would reach about ±1270 around -500.
    scores = np.array([[-600.0, -1000.0, -10.0], [-400.0, 0.0, -10.0]])
    mean, lower, upper = confidence_band(scores)
    np.testing.assert_allclose(mean, [-500.0, -500.0, -10.0])
    np.testing.assert_allclose(lower, [-600.0, -1000.0, -10.0])
    np.testing.assert_allclose(upper, [-400.0, 0.0, -10.0])
    assert format_cell(scores[:, 1], decimals=1) == "-500.0 [-1000.0, 0.0]"


def test_band_is_the_t_interval_when_the_runs_reach_beyond_it():
    scores = np.array([[0.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0], [2.0]])
    mean, lower, upper = confidence_band(scores)
    half_width = 2.262 * scores.std(ddof=1) / np.sqrt(10)  # t quantile of 9 degrees of freedom
    assert lower[0] > 0.0 and upper[0] < 2.0
    np.testing.assert_allclose([lower[0], mean[0], upper[0]], [1.0 - half_width, 1.0, 1.0 + half_width], rtol=1e-3)


def test_band_of_a_single_run_is_the_run():
    mean, lower, upper = confidence_band(np.array([[3.0, 4.0]]))
    for edge in (mean, lower, upper):
        np.testing.assert_array_equal(edge, [3.0, 4.0])
    assert format_cell(np.array([3.0]), decimals=2) == "3.00 [3.00, 3.00]"


@pytest.mark.parametrize("n_runs", [2, 3, 5])
def test_band_within_min_max_for_random_runs(n_runs: int):
    scores = np.random.default_rng(n_runs).normal(size=(n_runs, 50)) * 100
    mean, lower, upper = confidence_band(scores)
    assert np.all(scores.min(axis=0) <= lower) and np.all(lower <= mean)
    assert np.all(mean <= upper) and np.all(upper <= scores.max(axis=0))


def test_plot_marks_a_single_evaluation_and_draws_each_run():
    one_eval = Curves("sac", np.array([1000]), np.array([[-300.0], [-500.0]]))
    three_scores = np.array([[-900.0, -200.0, -150.0], [-1100.0, -400.0, -160.0]])
    three_evals = Curves("tdmpc2", np.array([1000, 2000, 3000]), three_scores)
    ax = draw_curves([one_eval, three_evals], [], "Pendulum-v1", "Episode return").axes[0]
    lines = ax.get_lines()
    assert [line.get_label() for line in lines if not line.get_label().startswith("_")] == ["sac (n=2)", "tdmpc2 (n=2)"]
    # a line through one point draws nothing: only its marker shows it
    assert all(line.get_marker() not in ("None", "", " ", None) for line in lines)
    one_eval_lines = [line for line in lines if len(line.get_xdata()) == 1]
    assert sorted(float(line.get_ydata()[0]) for line in one_eval_lines) == [-500.0, -400.0, -300.0]  # 2 runs and mean
    unlabelled = [line for line in lines if line.get_label().startswith("_")]
    assert [line.get_ydata().tolist() for line in unlabelled if len(line.get_xdata()) == 3] == three_scores.tolist()
    assert "clipped to the lowest and highest run" in " ".join(ax.get_legend().get_title().get_text().split())


def test_plot_only_reports_the_settings_saved_in_the_runs(tmp_path: Path, capsys):
    logs = tmp_path / "logs"
    for run_id, seed in ((1, 7), (2, 8)):
        write_zoo_run(logs, "sac", run_id, [-1500.0, -800.0, -200.0 - run_id], seed=seed, n_timesteps=3000)
    write_zoo_run(logs, "tdmpc2", 1, [-1400.0, -150.0, -160.0], seed=9, n_timesteps=3000)
    # The command line's settings (defaults: every 25000 steps, 5 episodes, 1 env; 3 seeds) are not the runs' ones.
    main(["--algos", "sac", "tdmpc2", "--env", ENV_ID, "-f", str(logs), "--plot-only", "-o", str(tmp_path / "out")])
    results = read_results(tmp_path / "out")
    assert "Evaluation: every 1000 steps, 3 episodes, 2 eval env(s), 3000 training steps." in results
    assert "25000" not in results and "5 episodes" not in results
    assert "different evaluation settings" not in results and "WARNING" not in capsys.readouterr().out
    for algo, run_id, seed in (("sac", 1, 7), ("sac", 2, 8), ("tdmpc2", 1, 9)):
        run_line = next(line for line in results.splitlines() if f"{algo}/{ENV_ID}_{run_id}`" in line)
        assert run_line.startswith(f"- {algo} ")
        settings = "every 1000 steps, 3 episodes, 2 eval env(s), 3000 training steps; 3 evaluations up to step 3000"
        assert run_line.endswith(f": seed {seed}, {settings}")


def test_training_steps_default_to_the_yml_budget(tmp_path: Path):
    write_zoo_run(tmp_path / "logs", "sac", 1, [-1500.0], seed=0)  # no -n: args.yml holds n_timesteps -1
    main(["--algos", "sac", "--env", ENV_ID, "-f", str(tmp_path / "logs"), "--plot-only", "-o", str(tmp_path / "out")])
    assert "Evaluation: every 1000 steps, 3 episodes, 2 eval env(s), 5000 training steps." in read_results(tmp_path / "out")


def test_plot_only_says_when_the_runs_were_evaluated_differently(tmp_path: Path, capsys):
    logs = tmp_path / "logs"
    write_zoo_run(logs, "sac", 1, [-1500.0, -800.0], seed=0, eval_episodes=3)
    write_zoo_run(logs, "sac", 2, [-1400.0, -700.0], seed=1, eval_episodes=5)
    write_zoo_run(logs, "tdmpc2", 1, [-1400.0, -150.0], seed=0, n_eval_envs=1)
    main(["--algos", "sac", "tdmpc2", "--env", ENV_ID, "-f", str(logs), "--plot-only", "-o", str(tmp_path / "out")])
    results = read_results(tmp_path / "out")
    assert "**The runs used different evaluation settings:** eval_episodes: 3 vs 5; n_eval_envs: 1 vs 2" in results
    assert "WARNING: the runs were not evaluated alike: eval_episodes: 3 vs 5; n_eval_envs: 1 vs 2" in capsys.readouterr().out
    assert "Evaluation: every" not in results
    run_lines = [line for line in results.splitlines() if line.startswith("- ")]
    assert [line.split(", ")[2] for line in run_lines] == ["3 episodes", "5 episodes", "3 episodes"]
    assert [line.split(", ")[3] for line in run_lines] == ["2 eval env(s)", "2 eval env(s)", "1 eval env(s)"]


@pytest.mark.parametrize("own_paper_results", [False, True])
def test_written_files_hold_no_absolute_path(tmp_path: Path, own_paper_results: bool):
    logs = tmp_path / "bench" / "logs"
    env_name = "dmc-cartpole-swingup-v0"  # a task of the published results, so results.md names their folder
    for run_id in (1, 2):
        write_zoo_run(logs, "sac", run_id, [100.0, 200.0 + run_id], seed=run_id, env_name=env_name)
    compare = ["--algos", "sac", "--env", "dmc/cartpole-swingup-v0", "-f", str(logs), "--plot-only", "--seeds", "2"]
    if own_paper_results:
        (tmp_path / "published" / "sac").mkdir(parents=True)
        (tmp_path / "published" / "sac" / "cartpole-swingup.csv").write_text("step,reward,seed\n0,1.0,1\n1000,300.0,1\n")
        compare += ["--paper-results", str(tmp_path / "published")]
    main([*compare, "-o", str(tmp_path / "out")])
    results = read_results(tmp_path / "out")
    paper_folder = "published" if own_paper_results else "sb3_tdmpc/data/paper_results"
    assert f"Published curves: `{paper_folder}/<algo>/cartpole-swingup.csv`" in results
    assert f"- sac `logs/sac/{env_name}_1`: seed 1" in results and f"- sac `logs/sac/{env_name}_2`: seed 2" in results
    for written in ("results.md", "results.pkl", "learning_curves.png"):
        content = (tmp_path / "out" / written).read_bytes()
        for absolute in (str(tmp_path), str(Path(__file__).parents[1])):
            assert absolute.encode() not in content, f"{written} holds {absolute}"
    assert not any(word.strip("`").startswith("/") for word in results.split())


def test_run_folders_of_the_current_folder_are_named(tmp_path: Path, monkeypatch):
    write_zoo_run(tmp_path / "bench", "sac", 1, [-1500.0], seed=0)
    monkeypatch.chdir(tmp_path / "bench")
    main(["--algos", "sac", "--env", ENV_ID, "-f", ".", "--plot-only", "-o", "out"])
    results = read_results(tmp_path / "bench" / "out")
    assert f"- sac `bench/sac/{ENV_ID}_1`: seed 0" in results and "Runs in the log folder `bench`" in results


def test_published_td_mpc_curves_are_drawn_when_tdmpc_is_compared(tmp_path: Path):
    logs = tmp_path / "logs"
    env_name = "dmc-cartpole-swingup-v0"
    for algo in ("tdmpc", "tdmpc2", "sac"):
        write_zoo_run(logs, algo, 1, [100.0, 300.0], seed=0, eval_freq=100_000, env_name=env_name)
    common = ["--env", "dmc/cartpole-swingup-v0", "-f", str(logs), "--plot-only", "--seeds", "1"]

    def paper_rows(*arguments: str) -> dict[str, str]:
        output = tmp_path / f"out{len(list(tmp_path.iterdir()))}"
        main([*common, *arguments, "-o", str(output)])
        rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in read_results(output).splitlines()]
        return {row[0]: row[2] for row in rows if row and row[0].endswith("(paper)")}

    rows = paper_rows("--algos", "tdmpc", "tdmpc2", "sac")
    assert list(rows) == ["TD-MPC2 (paper)", "SAC (paper)", "TD-MPC (paper)", "TD-MPC official repo (paper)"]
    # The official TD-MPC curves count simulator steps, so the axis does: the runs' first evaluation (100k agent steps
    # at action repeat 2) is at 200k. There, the TD-MPC2 repository's curve (agent steps at action repeat 2) is its
    # value at 100k, the official one its value at 200k; both the mean of the published seeds.
    published = np.loadtxt(PAPER_RESULTS_DEFAULT / "tdmpc" / "cartpole-swingup.csv", delimiter=",", skiprows=1)
    expected = published[published[:, 0] == 100_000, 1].mean()
    assert rows["TD-MPC (paper)"].startswith(f"{expected:.1f} [")
    official = np.loadtxt(PAPER_RESULTS_DEFAULT / "tdmpc_official" / "cartpole-swingup.csv", delimiter=",", skiprows=1)
    expected = official[official[:, 0] == 200_000, 1].mean()
    assert rows["TD-MPC official repo (paper)"].startswith(f"{expected:.1f} [")
    agent_rows = paper_rows("--algos", "tdmpc", "--steps", "agent", "--table-steps", "50000")
    expected = official[official[:, 0] == 50_000 * 8, 1].mean()  # the official action repeat of cartpole is 8
    assert agent_rows["TD-MPC official repo (paper)"].startswith(f"{expected:.1f} [")
    assert list(paper_rows("--algos", "tdmpc2", "sac")) == ["TD-MPC2 (paper)", "SAC (paper)"]
    assert list(paper_rows("--algos", "sac", "--paper-algos", "tdmpc")) == ["TD-MPC (paper)"]


def test_multitask_runs_get_a_table_and_a_plot_per_task(tmp_path: Path):
    logs, group = tmp_path / "logs", "mt/dmc-cartpole-v0"
    task_names = ["dmc/cartpole-balance-v0", "dmc/cartpole-swingup-v0"]
    for algo, offset in (("tdmpc2", 0.0), ("sac", 100.0)):
        run = write_zoo_run(logs, algo, 1, [0.0, 0.0], seed=0, eval_episodes=4, env_name="mt-dmc-cartpole-v0")
        # 4 episodes per evaluation, in the order they finished: tasks 1, 0, 0, 1
        episode_tasks = np.array([[1, 0, 0, 1], [1, 0, 0, 1]])
        results = np.array([[10.0, 1.0, 3.0, 30.0], [50.0, 5.0, 7.0, 70.0]]) + offset
        np.savez(
            run / "evaluations",
            timesteps=np.array([1000, 2000]),
            results=results,
            ep_lengths=np.full(results.shape, 500),
            episode_tasks=episode_tasks,
            task_names=task_names,
        )
    main(
        [
            "--algos",
            "tdmpc2",
            "sac",
            "--env",
            group,
            "--seeds",
            "1",
            "-f",
            str(logs),
            "--plot-only",
            "-o",
            str(tmp_path / "out"),
        ]
    )
    results = read_results(tmp_path / "out")
    balance = results[results.index("### cartpole-balance") : results.index("### cartpole-swingup")]
    swingup = results[results.index("### cartpole-swingup") :]
    # the mean over each task's own episodes at each evaluation
    assert "2.0 [2.0, 2.0]" in balance and "6.0 [6.0, 6.0]" in balance and "20.0 [20.0, 20.0]" not in balance
    assert "102.0 [102.0, 102.0]" in balance and "106.0 [106.0, 106.0]" in balance
    assert "20.0 [20.0, 20.0]" in swingup and "60.0 [60.0, 60.0]" in swingup and "160.0 [160.0, 160.0]" in swingup
    for task in ("cartpole-balance", "cartpole-swingup"):
        assert (tmp_path / "out" / f"learning_curves_{task}.png").is_file()


def test_train_all_runs_the_seeds_from_first_seed(tmp_path: Path, monkeypatch):
    from huggingface_sb3 import EnvironmentName

    from sb3_tdmpc import compare

    started = []

    class FinishedRun:
        """Stands in for a training process: writes the run folder the zoo would, at once."""

        def __init__(self, command: list[str]):
            algo, seed = command[command.index("--algo") + 1], int(command[command.index("--seed") + 1])
            started.append((algo, seed))
            write_zoo_run(tmp_path / "logs", algo, sum(a == algo for a, _ in started), [-1000.0], seed=seed)

        def poll(self) -> int:
            return 0

        def wait(self) -> int:
            return 0

    monkeypatch.setattr(compare.subprocess, "Popen", FinishedRun)
    flags = ["--algos", "sac", "--env", ENV_ID, "-f", str(tmp_path / "logs"), "--seeds", "2", "--first-seed", "3"]
    args = compare.parse_args(flags)
    runs = compare.train_all(args, EnvironmentName(ENV_ID))
    assert started == [("sac", 3), ("sac", 4)]
    assert [path.name for path in runs["sac"]] == [f"{ENV_ID}_1", f"{ENV_ID}_2"]
    assert compare.parse_args(["--env", ENV_ID]).first_seed == 0


def test_runs_at_another_action_repeat_are_drawn_in_simulator_steps(tmp_path: Path):
    logs, env_name = tmp_path / "logs", "dmc-cup-catch-v0"
    for algo in ("tdmpc", "sac"):
        run = write_zoo_run(logs, algo, 1, [100.0, 300.0], seed=0, eval_freq=5000, env_name=env_name)
        config = OrderedDict([("env_kwargs", {"action_repeat": 4}), ("n_timesteps", 10000.0), ("policy", "MlpPolicy")])
        (run / env_name / "config.yml").write_text(yaml.dump(config))
    output = tmp_path / "out"
    common = ["--env", "dmc/cup-catch-v0", "-f", str(logs), "--plot-only", "--seeds", "1", "-o", str(output)]
    main(["--algos", "tdmpc", "sac", *common, "--paper-algos", "tdmpc_official"])
    results = read_results(output)
    header = next(line for line in results.splitlines() if line.startswith("|") and "Algorithm" in line)
    assert [cell.strip() for cell in header.split("|")[3:-1]] == ["20,000", "40,000"]  # 5k and 10k agent steps x 4
    assert "simulator steps (agent steps x action repeat); action repeat of the runs: tdmpc 4, sac 4." in results
    # the official seeds at 20k and 40k environment steps: 387, 31, 42, 549, 870 and 959, 914, 950, 940, 891
    row = next(line for line in results.splitlines() if line.startswith("| TD-MPC official repo (paper)"))
    assert "375.8 [" in row and "930.8 [" in row
    assert "**The runs used different environment settings" not in results


def test_action_repeat_given_on_the_command_line_counts(tmp_path: Path):
    # tdmpc.yml sets the action repeat (config.yml); sac.yml does not, the run got --env-kwargs action_repeat:4, which
    # the zoo saves in args.yml only
    logs, env_name = tmp_path / "logs", "dmc-cup-catch-v0"
    tdmpc = write_zoo_run(logs, "tdmpc", 1, [100.0, 300.0], seed=0, eval_freq=5000, n_timesteps=10000, env_name=env_name)
    config = OrderedDict([("env_kwargs", {"action_repeat": 4}), ("n_timesteps", 10000.0), ("policy", "MlpPolicy")])
    (tdmpc / env_name / "config.yml").write_text(yaml.dump(config))
    sac = write_zoo_run(logs, "sac", 1, [200.0, 250.0], seed=0, eval_freq=5000, n_timesteps=10000, env_name=env_name)
    args = yaml.unsafe_load((sac / env_name / "args.yml").read_text())
    args["env_kwargs"] = {"action_repeat": 4}
    (sac / env_name / "args.yml").write_text(yaml.dump(OrderedDict(sorted(args.items()))))
    output = tmp_path / "out"
    main(["--algos", "tdmpc", "sac", "--env", "dmc/cup-catch-v0", "-f", str(logs), "--plot-only", "-o", str(output)])
    results = read_results(output)
    assert "action repeat of the runs: tdmpc 4, sac 4." in results
    assert "**The runs used different environment settings" not in results
    sac_row = next(line for line in results.splitlines() if line.startswith("| sac "))
    header = next(line for line in results.splitlines() if line.startswith("|") and "Algorithm" in line)
    assert [cell.strip() for cell in header.split("|")[3:-1]] == ["20,000", "40,000"]
    assert "200.0 [" in sac_row.split("|")[3] and "250.0 [" in sac_row.split("|")[4]


def test_a_continued_run_counts_the_steps_of_the_model_it_continued(tmp_path: Path):
    logs = tmp_path / "logs"
    write_zoo_run(logs, "tdmpc", 1, [-1500.0], seed=0, n_timesteps=10000)  # stopped after its first evaluation
    write_zoo_run(logs, "sac", 1, [-1400.0, -700.0], seed=0, n_timesteps=10000)
    continued = write_zoo_run(logs, "tdmpc", 2, [-1500.0, -300.0], seed=0, n_timesteps=2000)  # -n 2000 from step 8000
    model = logs / "tdmpc" / f"{ENV_ID}_1" / f"{ENV_ID}.zip"
    with zipfile.ZipFile(model, "w") as archive:  # the entry of SB3's model file that holds num_timesteps
        archive.writestr("data", json.dumps({"num_timesteps": 8000, "learning_rate": 0.001}))
    args_file = continued / ENV_ID / "args.yml"
    args = yaml.unsafe_load(args_file.read_text())
    args["trained_agent"] = str(model)
    args_file.write_text(yaml.dump(OrderedDict(sorted(args.items()))))
    main(["--algos", "tdmpc", "sac", "--env", ENV_ID, "-f", str(logs), "--plot-only", "-o", str(tmp_path / "out")])
    results = read_results(tmp_path / "out")
    assert "different evaluation settings" not in results
    assert "Evaluation: every 1000 steps, 3 episodes, 2 eval env(s), 10000 training steps." in results
    model.unlink()  # the continued model gone: its -n steps only
    main(["--algos", "tdmpc", "sac", "--env", ENV_ID, "-f", str(logs), "--plot-only", "-o", str(tmp_path / "out")])
    assert "n_timesteps: 10000 vs 2000" in read_results(tmp_path / "out")


def test_run_files_are_read_without_running_code_from_them(tmp_path: Path):
    run = write_zoo_run(tmp_path / "logs", "sac", 1, [-1500.0], seed=0)
    marker = tmp_path / "ran"
    config = run / ENV_ID / "config.yml"
    crafted = f"!!python/object/apply:os.system [touch {marker}]\n"
    config.write_text(
        config.read_text().replace(
            "- - policy", f"- - train_freq\n    - !!python/tuple [1, episode]\n  - - evil\n    - {crafted}  - - policy"
        )
    )
    from sb3_tdmpc.run_folders import saved_yaml

    loaded = saved_yaml(run, "config.yml")
    assert not marker.exists()
    assert loaded["train_freq"] == (1, "episode") and loaded["evil"] == "<python/object/apply:os.system>"
    assert loaded["n_timesteps"] == 5000.0 and loaded["policy"] == "MlpPolicy"
    main(
        [
            "--algos",
            "sac",
            "--env",
            ENV_ID,
            "-f",
            str(tmp_path / "logs"),
            "--plot-only",
            "--seeds",
            "1",
            "-o",
            str(tmp_path / "out"),
        ]
    )
    assert not marker.exists()


def test_plot_only_counts_a_continued_run_once(tmp_path: Path):
    """A run continued by a later one (train -i) is left out: the later run's evaluations hold its evaluations."""
    logs = tmp_path / "logs"
    write_zoo_run(logs, "sac", 1, [-1500.0], seed=0)  # seed 0, first part
    write_zoo_run(logs, "sac", 2, [-1400.0, -700.0], seed=1)
    continued = write_zoo_run(logs, "sac", 3, [-1500.0, -300.0], seed=0)  # seed 0 continued from run 1
    args_file = continued / ENV_ID / "args.yml"
    args = yaml.unsafe_load(args_file.read_text())  # the zoo's OrderedDict
    args["trained_agent"] = str(logs / "sac" / f"{ENV_ID}_1" / "rl_model_1000_steps.zip")
    args_file.write_text(yaml.dump(OrderedDict(sorted(args.items()))))
    main(["--algos", "sac", "--env", ENV_ID, "-f", str(logs), "--seeds", "3", "--plot-only", "-o", str(tmp_path / "out")])
    runs = [line for line in read_results(tmp_path / "out").splitlines() if line.startswith("- sac ")]
    assert len(runs) == 2
    assert any(f"{ENV_ID}_2`" in line for line in runs) and any(f"{ENV_ID}_3`" in line for line in runs)


def test_pixel_ids_get_the_published_pixel_curves():
    from sb3_tdmpc.envs import paper_task_name, pixel_env_ids

    folder = PAPER_RESULTS_DEFAULT
    pixel_files = sorted(path.name for path in (folder / "tdmpc2").glob("*-pixels.csv"))
    assert len(pixel_files) == 12
    ids_with_curves = [env_id for env_id in pixel_env_ids() if f"{paper_task_name(env_id)}.csv" in pixel_files]
    assert len(ids_with_curves) == 12  # every published pixel task is a registered pixel id
    curves = load_paper_curves(folder, "tdmpc2", paper_task_name("dmc/walker-walk-pixels-v0"), "reward")
    assert curves is not None and curves.scores.shape[0] == 3 and curves.timesteps[-1] == 2_000_000
    assert curves.scores[:, 0].max() < 100 < 900 < curves.scores[:, -1].min()  # from a random start to near 1000
    states = load_paper_curves(folder, "tdmpc2", paper_task_name("dmc/walker-walk-v0"), "reward")
    assert not np.array_equal(states.scores[:, 1], curves.scores[:, 1])  # the pixel file, not the state one
