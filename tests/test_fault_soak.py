"""
benchmarks/fault_soak.py end to end on a tiny budget: two kills (a SIGKILL and a SIGINT), each run continued from its
newest complete save, every file checked; and its file check finds a damaged checkpoint.
"""

import importlib.util
import json
import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ABSOLUTE_PATH = re.compile(r"(?<![\w.~])/(tmp|work|root|home|Users|mnt)/")
TINY_TDMPC2 = [
    "policy_kwargs:dict(model_size=1, mlp_dim=32, latent_dim=16, enc_dim=32, num_q=2)",
    "num_samples:16",
    "num_elites:4",
    "num_pi_trajs:2",
    "iterations:1",
    "learning_starts:10",
    "batch_size:8",
]


def load_benchmark():
    spec = importlib.util.spec_from_file_location("fault_soak", ROOT / "benchmarks" / "fault_soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def soak_report(tmp_path_factory):
    benchmark = load_benchmark()
    folder = tmp_path_factory.mktemp("soak")
    output = folder / "fault_soak_tdmpc2.json"
    argv = ["--steps", "40", "--save-freq", "10", "--kills", "2", "--signals", "KILL", "INT", "--seed", "9"]
    argv += ["--aim-at-saves", "0", "--log-folder", str(folder / "runs"), "--output", str(output), "--params", *TINY_TDMPC2]
    status = benchmark.main(argv)
    return benchmark, folder, status, json.loads(output.read_text())


def test_two_kills_are_counted_and_the_chain_reaches_the_reference(soak_report):
    _, _, status, result = soak_report
    assert status == 0, result["failures"]
    chain, reference = result["chain"], result["reference"]
    assert chain["kills"] == 2 and chain["kills_by_signal"] == {"SIGKILL": 1, "SIGINT": 1}
    assert chain["resumes"] == 2 and chain["files_checked"] > 0 and chain["files_corrupted"] == 0
    assert reference["steps"] == chain["final_steps"] == 40
    assert all(0 <= kill["steps_trained_again"] <= 10 for kill in result["kills"])
    graceful = next(kill for kill in result["kills"] if kill["signal"] == "SIGINT")
    assert graceful["exit_code"] == 0 and graceful["steps_trained_again"] == 0  # continued from its final save
    # each resume from a checkpoint misses at most the transition of the checkpoint's step
    assert reference["transitions"] - chain["final_transitions"] <= chain["resumes"]
    assert result["passed"] and not ABSOLUTE_PATH.search(json.dumps(result))


def test_a_damaged_checkpoint_is_reported(soak_report):
    benchmark, folder, _, _ = soak_report
    runs = folder / "runs"
    run = runs / "chain" / "tdmpc2" / "Pendulum-v1_1"  # the first run, killed after its checkpoint of step 10
    damaged = folder / "damaged" / "tdmpc2" / "Pendulum-v1_1"
    shutil.copytree(run, damaged)
    for name in ("rl_model_10_steps.zip", "rl_model_replay_buffer_10_steps.pkl"):
        (damaged / name).write_bytes((damaged / name).read_bytes()[:1000])
    args = benchmark.parse_args(["--steps", "40", "--save-freq", "10"])
    checker = benchmark.FileChecker(args, folder)
    checks = checker.check_folder(damaged, benchmark.Segment(0, benchmark.Resume()))
    assert {Path(check.path).name for check in checker.corrupted} == {
        "rl_model_10_steps.zip",
        "rl_model_replay_buffer_10_steps.pkl",
    }
    assert "does not load" in checks["rl_model_10_steps.zip"].problem
    assert all(point.steps != 10 for point in benchmark.resume_points(damaged, checks, checker.final_model))
