"""
Hyperparameter search over several workers: two ``python -m sb3_tdmpc.train -optimize`` processes at once on one Optuna
study in a journal file (``--storage <file>.log``, as on a folder that the machines share), as two machines would run
it. Each trial runs once, both workers run trials, and the best trial's settings are what the workers report.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import optuna
import pandas as pd

TRIALS_PER_WORKER = 3
# TD-MPC2's sampler on InvertedPendulum, whose episodes end within a few steps of an untrained agent: each trial (100
# random steps of the seed phase, one evaluation episode planned with the sampled settings) takes a second or two.
SEARCH = ["--algo", "tdmpc2", "--env", "InvertedPendulum-v5", "-optimize", "--n-trials", str(TRIALS_PER_WORKER)]
SEARCH += ["-n", "100", "--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots"]
SEARCH += ["--storage", "logs/study.log", "--study-name", "workers", "-params", "learning_starts:1000", "iterations:1"]


def finished_trials(output: str) -> set[int]:
    """:return: the trials a worker ran (Optuna's log line of each)"""
    return {int(number) for number in re.findall(r"Trial (\d+) finished with value", output)}


def reported_best(output: str) -> tuple[float, dict[str, str]]:
    """:return: the value and the settings of the best trial, as the zoo prints them at the end of a search"""
    block = output[output.index("Best trial:") :]
    value = float(re.search(r"Value:\s+(\S+)", block).group(1))
    params = block[block.index("Params:") : block.index("User Attributes:")]
    return value, dict(re.findall(r"^\s+(\w+): (\S+)$", params, flags=re.M))


def test_two_workers_share_one_study(tmp_path: Path):
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    # Each worker its own seed: with the same seed, both samplers would draw the same settings for their first trials.
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "sb3_tdmpc.train", *SEARCH, "--seed", str(seed)],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (1, 2)
    ]
    outputs = [worker.communicate(timeout=400)[0] for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-4000:]

    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(tmp_path / "logs" / "study.log")))
    study = optuna.load_study(study_name="workers", storage=storage)
    trials = study.get_trials(states=[optuna.trial.TrialState.COMPLETE])
    assert sorted(trial.number for trial in trials) == list(range(2 * TRIALS_PER_WORKER))
    # no trial twice: every trial is one worker's, and their settings differ
    by_worker = [finished_trials(output) for output in outputs]
    assert [len(numbers) for numbers in by_worker] == [TRIALS_PER_WORKER] * 2
    assert not by_worker[0] & by_worker[1] and by_worker[0] | by_worker[1] == {trial.number for trial in trials}
    settings = [tuple(sorted(trial.params.items())) for trial in trials]
    assert len(set(settings)) == len(settings)
    # at once: each worker started a trial before the other finished its last one
    times = [[trial for trial in trials if trial.number in numbers] for numbers in by_worker]
    for mine, theirs in (times, times[::-1]):
        assert min(t.datetime_start for t in mine) < max(t.datetime_complete for t in theirs)

    # The worker that finished last saw every trial: it reports the study's best trial, and its report lists them all.
    best = study.best_trial
    reports = [reported_best(output) for output in outputs]
    expected = {name: str(value) for name, value in best.params.items()}
    assert (best.value, expected) in reports, (best.number, reports)
    csv_reports = [pd.read_csv(path) for path in (tmp_path / "logs" / "tdmpc2").glob("report_*.csv")]
    assert len(csv_reports) == 2 and max(len(report) for report in csv_reports) == 2 * TRIALS_PER_WORKER
