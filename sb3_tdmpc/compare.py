"""
``python -m sb3_tdmpc.compare``: train several algorithms on one task through the identical zoo pipeline and compare them.

Each (algorithm, seed) is one ``python -m sb3_tdmpc.train`` run with the same ``--eval-freq``, ``--eval-episodes``,
``--n-eval-envs``, seeds and log folder, so the runs land in the zoo's usual ``<folder>/<algo>/<env>_<id>/``
folders. Then one output folder (default ``<folder>/compare/<env>_<id>/``) receives:

- ``learning_curves.png``: mean eval return (or success rate), its band and each run (thin) per algorithm,
  x = environment (agent) steps, with the published TD-MPC2 and SAC curves (and TD-MPC's when ``tdmpc`` is compared)
  on the same axes when the task is in the paper's results;
- ``results.md``: a markdown table of mean [band] at fixed steps, and the runs with their seed, training steps and
  evaluation settings as saved in their folders (``args.yml``, ``config.yml``, ``evaluations.npz``);
- for a multitask env (``mt/...``, evaluated per task): a table per task in ``results.md`` and
  ``learning_curves_<task>.png``;
- ``results.pkl``: the curves in the format of the zoo's ``all_plots -o`` output, so the zoo's
  ``plot_from_file`` reads it (``python -m rl_zoo3.cli plot_from_file -i results.pkl``).

The band is the 95% Student-t confidence interval of the mean over runs, clipped at each evaluation to the lowest
and highest run: with 2-3 seeds the interval alone reaches far beyond the runs (t = 12.7 for 2 runs) and would
show returns no run reached.

Example::

    python -m sb3_tdmpc.compare --algos tdmpc2 sac --env dmc/walker-walk-v0 --seeds 3 -n 500000 --eval-freq 10000
"""

import argparse
import importlib.util
import os
import pickle
import shlex
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytablewriter
from huggingface_sb3 import EnvironmentName
from matplotlib.figure import Figure
from rl_zoo3.utils import get_latest_run_id
from scipy import stats

from sb3_tdmpc.common.callbacks import short_task_name
from sb3_tdmpc.envs import paper_task_name
from sb3_tdmpc.envs.dmc import PAPER_ACTION_REPEAT, tdmpc_action_repeat
from sb3_tdmpc.run_folders import continued_run, run_env_kwargs, saved_model_timesteps, saved_yaml

# Where to look for the published curves (``<algo>/<task>.csv``) when --paper-results is not given.
PAPER_RESULTS_ENV_VAR = "SB3_TDMPC_PAPER_RESULTS"
# Published curves of the official TD-MPC2 and SAC runs (MIT licence, Hansen et al.), shipped with the package.
PACKAGE_DIR = Path(__file__).parent
PAPER_RESULTS_DEFAULT = PACKAGE_DIR / "data" / "paper_results"
PAPER_LABELS = {
    "tdmpc2": "TD-MPC2",
    "sac": "SAC",
    "tdmpc": "TD-MPC",
    "dreamerv3": "DreamerV3",
    "tdmpc_official": "TD-MPC official repo",
}
# Published curves drawn unless --paper-algos says otherwise, besides those of the compared algorithms.
DEFAULT_PAPER_ALGOS = ("tdmpc2", "sac")
# The published curves drawn besides an algorithm's own when it is compared.
RELATED_PAPER_ALGOS = {"tdmpc": ("tdmpc", "tdmpc_official")}
# Folders of published curves whose steps are simulator steps (the TD-MPC repository's, at its action repeat); the
# others count agent steps at the dmc/ and mw/ ids' action repeat (the TD-MPC2 repository's curves).
SIMULATOR_STEP_PAPER_ALGOS = ("tdmpc_official",)

# Hyperparameters that change the environment an algorithm sees; they must agree for a fair comparison.
ENV_HYPERPARAMS = ("env_wrapper", "vec_env_wrapper", "normalize", "frame_stack", "env_kwargs", "n_envs")
# Saved settings of a run that decide what its curve measures; they must agree too, and results.md reports them.
EVAL_SETTINGS = ("n_timesteps", "eval_freq", "eval_episodes", "n_eval_envs")
CONFIDENCE = 0.95
BAND_DESCRIPTION = f"{CONFIDENCE:.0%} Student-t confidence interval of the mean, clipped to the lowest and highest run"
MAX_TABLE_COLUMNS = 5


@dataclass
class Curves:
    """
    Evaluation scores of several runs of one algorithm.

    :param label: legend / table label
    :param timesteps: steps of the evaluations (agent or simulator steps, see ``StepAxis``), shape (n_evals,)
    :param scores: mean score of each run at each evaluation, shape (n_runs, n_evals)
    """

    label: str
    timesteps: np.ndarray
    scores: np.ndarray


@dataclass
class StepAxis:
    """
    What the x axis of a comparison counts: agent steps (one ``env.step`` of the agent; the zoo's ``n_timesteps`` and
    the TD-MPC2 paper's count) or simulator steps (agent steps times the action repeat; the TD-MPC paper's count).

    :param unit: ``"agent"`` or ``"env"``
    :param task: the paper task name of the env (None: not a task of the published results)
    """

    unit: str
    task: str | None

    def run_scale(self, action_repeat: int) -> float:
        """:return: steps on this axis per agent step of a run with ``action_repeat``"""
        return float(action_repeat) if self.unit == "env" else 1.0

    def paper_scale(self, algo: str) -> float:
        """:return: steps on this axis per step of the published curves of ``algo``"""
        assert self.task is not None
        if algo in SIMULATOR_STEP_PAPER_ALGOS:
            return 1.0 if self.unit == "env" else 1.0 / tdmpc_action_repeat(self.task)
        return float(PAPER_ACTION_REPEAT) if self.unit == "env" else 1.0

    @property
    def label(self) -> str:
        """:return: the axis label"""
        return "Environment steps (simulator steps)" if self.unit == "env" else "Environment steps (agent steps)"

    def description(self, action_repeats: dict[str, list[int]]) -> str:
        """:return: what the steps of the table count, with each algorithm's action repeat"""
        repeats = ", ".join(
            f"{algo} {'/'.join(str(r) for r in dict.fromkeys(per_algo))}" for algo, per_algo in action_repeats.items()
        )
        unit = "simulator steps (agent steps x action repeat)" if self.unit == "env" else "agent steps"
        return f"{unit}; action repeat of the runs: {repeats}."


def add_algo_args_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--algo-args ALGO ARGS`` (repeatable): extra train flags of one algorithm, as a list of (algo, flags)."""
    parser.add_argument(
        "--algo-args",
        nargs=2,
        action="append",
        default=[],
        metavar=("ALGO", "ARGS"),
        help='Extra train flags for one algorithm (repeatable), e.g. --algo-args tdmpc2 "-params horizon:5"',
    )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["tdmpc2", "sac"], help="Algorithms to compare (zoo names)")
    parser.add_argument("--env", required=True, help="Environment id, e.g. dmc/walker-walk-v0")
    parser.add_argument("--seeds", type=int, default=3, help="Number of seeds per algorithm (seeds 0..N-1)")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="First seed: the runs use seeds FIRST..FIRST+N-1 (more seeds later)"
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1, help="Training steps (default: the yml's n_timesteps)")
    parser.add_argument("-f", "--log-folder", default="logs", help="The train command's log folder")
    parser.add_argument(
        "--eval-freq", type=int, help="Evaluate every n agent steps (train command flag; default: the yml entry's or 25000)"
    )
    parser.add_argument(
        "--eval-episodes", type=int, help="Episodes per evaluation (train command flag; default: the yml entry's or 5)"
    )
    parser.add_argument("--n-eval-envs", type=int, default=1, help="Evaluation environments (train command flag)")
    parser.add_argument("-P", "--progress", action="store_true", help="Show each run's progress bar (needs tqdm and rich)")
    parser.add_argument("--verbose", type=int, default=1, help="Verbosity of the training runs")
    parser.add_argument("--jobs", type=int, default=1, help="Runs trained in parallel (each gets cpu_count // jobs threads)")
    parser.add_argument("--train-args", default="", help='Extra train flags for every algorithm, e.g. "--num-threads 1"')
    add_algo_args_argument(parser)
    parser.add_argument("--plot-only", action="store_true", help="Do not train: use the latest --seeds runs of each algorithm")
    parser.add_argument("--metric", choices=["auto", "reward", "success"], default="auto", help="auto: success when logged")
    parser.add_argument(
        "--steps",
        choices=["auto", "agent", "env"],
        default="auto",
        help="x axis and table steps: agent steps, or simulator steps (agent steps x action repeat); auto: simulator "
        "steps on a dmc/ task when a run's action repeat is not 2 or the official TD-MPC curves are drawn",
    )
    parser.add_argument("--table-steps", type=int, nargs="+", help=f"Steps of the table (default: {MAX_TABLE_COLUMNS} evals)")
    parser.add_argument("--paper-results", type=Path, help=f"Published curves folder (default: ${PAPER_RESULTS_ENV_VAR})")
    parser.add_argument(
        "--paper-algos",
        nargs="*",
        help="Published curves to draw (default: tdmpc2, sac and every compared algorithm that has published curves)",
    )
    parser.add_argument("-o", "--output", type=Path, help="Output folder (default: <log-folder>/compare/<env>_<id>)")
    add_ray_arguments(parser)
    args = parser.parse_args(argv)
    check_ray_arguments(parser, args)
    return args


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the flags that train the runs on a Ray cluster (see :mod:`sb3_tdmpc.distributed`)."""
    ray = parser.add_argument_group("Ray cluster (pip install sb3-tdmpc[distributed])")
    ray.add_argument(
        "--ray-address",
        nargs="?",
        const="auto",
        help="Train each run as a Ray task on this cluster: host:port, ray://host:10001, local (Ray on this machine) or, "
        "without a value, auto (the cluster $RAY_ADDRESS names, else the one started on this machine); runs the log "
        "folder holds finished are skipped",
    )
    ray.add_argument("--cpus-per-run", type=float, help="CPUs of each run (default 1; also its --num-threads)")
    ray.add_argument("--gpus-per-run", type=float, help="GPUs of each run (default 0; 0.5: two runs share a GPU)")
    ray.add_argument("--max-retries", type=int, help="Restarts of a run whose node died (default 3; -1: without limit)")
    ray.add_argument(
        "--ray-local-runs",
        action="store_true",
        help="Train each run in a temporary folder of its node and copy its results back, even where the nodes see the "
        "log folder (no resuming from checkpoints)",
    )


def ray_argv(args: argparse.Namespace) -> list[str]:
    """:return: the Ray flags of ``args`` (:func:`add_ray_arguments`) as compare arguments, for commands that run it"""
    if args.ray_address is None:
        return []
    argv = ["--ray-address", args.ray_address, *["--ray-local-runs"] * args.ray_local_runs]
    settings = {"--cpus-per-run": args.cpus_per_run, "--gpus-per-run": args.gpus_per_run, "--max-retries": args.max_retries}
    return argv + [part for flag, value in settings.items() if value is not None for part in (flag, str(value))]


def check_ray_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse Ray settings without ``--ray-address``, beside ``--jobs`` or ``--plot-only``, or out of range, and fill in
    their defaults."""
    check_ray_settings(parser, args)
    if args.ray_address is None:
        return
    if args.plot_only:
        parser.error("--ray-address trains the runs; --plot-only trains nothing")
    if args.jobs != 1:
        parser.error("--jobs is for this machine; on a Ray cluster, --cpus-per-run and --gpus-per-run set how many runs train")


def check_ray_settings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse the flags of :func:`add_ray_arguments` without ``--ray-address`` or out of range, and fill in their
    defaults (also for the benchmarks that run compare)."""
    settings = {"--cpus-per-run": args.cpus_per_run, "--gpus-per-run": args.gpus_per_run, "--max-retries": args.max_retries}
    given = [flag for flag, value in settings.items() if value is not None] + ["--ray-local-runs"] * args.ray_local_runs
    if args.ray_address is None:
        if given:
            parser.error(f"{', '.join(given)} set how runs use a Ray cluster: give --ray-address too")
        return
    if importlib.util.find_spec("ray") is None:
        parser.error('--ray-address needs Ray: pip install "sb3-tdmpc[distributed]"')
    args.cpus_per_run = 1.0 if args.cpus_per_run is None else args.cpus_per_run
    args.gpus_per_run = 0.0 if args.gpus_per_run is None else args.gpus_per_run
    args.max_retries = 3 if args.max_retries is None else args.max_retries
    if not args.cpus_per_run > 0 or not args.gpus_per_run >= 0 or args.max_retries < -1:
        parser.error("--cpus-per-run must be > 0, --gpus-per-run >= 0 and --max-retries >= -1")


def paper_algos(args: argparse.Namespace) -> list[str]:
    """:return: the algorithms whose published curves to draw: ``--paper-algos``, or the defaults and the compared ones"""
    if args.paper_algos is not None:
        return list(args.paper_algos)
    algos = list(DEFAULT_PAPER_ALGOS)
    for algo in args.algos:
        algos += [related for related in RELATED_PAPER_ALGOS.get(algo, (algo,)) if related in PAPER_LABELS]
    return list(dict.fromkeys(algos))


def run_dir(log_folder: str, algo: str, env_name: EnvironmentName, run_id: int) -> Path:
    """:return: the folder the zoo writes run ``run_id`` of ``algo`` on ``env_name`` to"""
    return Path(log_folder) / algo / f"{env_name}_{run_id}"


def train_command(args: argparse.Namespace, algo: str, seed: int) -> list[str]:
    """:return: the ``sb3_tdmpc.train`` command line of one run"""
    command = [sys.executable, "-m", "sb3_tdmpc.train", "--algo", algo, "--env", args.env, "--seed", str(seed)]
    command += ["-f", args.log_folder]
    if args.eval_freq is not None:
        command += ["--eval-freq", str(args.eval_freq)]
    if args.eval_episodes is not None:
        command += ["--eval-episodes", str(args.eval_episodes)]
    command += ["--n-eval-envs", str(args.n_eval_envs), "--verbose", str(args.verbose)]
    if args.n_timesteps > 0:
        command += ["-n", str(args.n_timesteps)]
    if args.progress:
        command.append("-P")
    extra_args = shlex.split(args.train_args)
    if getattr(args, "ray_address", None) is not None and "--num-threads" not in extra_args:
        command += ["--num-threads", str(max(1, int(args.cpus_per_run)))]  # the CPUs Ray gives the run
    elif args.jobs > 1 and "--num-threads" not in extra_args:
        # parallel runs share the CPU cores instead of each using all of them
        command += ["--num-threads", str(max(1, (os.cpu_count() or 1) // args.jobs))]
    command += extra_args
    for name, extra in args.algo_args:
        if name == algo:
            command += shlex.split(extra)
    return command


def train_on_ray(args: argparse.Namespace, env_name: EnvironmentName) -> dict[str, list[Path]]:
    """
    Train every algorithm on every seed as Ray tasks on the cluster of ``--ray-address`` (the runs the log folder holds
    finished are skipped), see :mod:`sb3_tdmpc.distributed`.

    :return: the run folders of each algorithm, by seed
    """
    from sb3_tdmpc import distributed  # Ray is imported only with --ray-address

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    grid = [distributed.GridRun(algo, seed, train_command(args, algo, seed)) for algo in args.algos for seed in seeds]
    options = distributed.RayOptions(
        args.ray_address, args.cpus_per_run, args.gpus_per_run, args.max_retries, local_runs=args.ray_local_runs
    )
    runs = distributed.train_grid(grid, args.log_folder, str(env_name), options)
    return {algo: [runs[algo, seed] for seed in seeds] for algo in args.algos}


def train_all(args: argparse.Namespace, env_name: EnvironmentName) -> dict[str, list[Path]]:
    """
    Train every algorithm on every seed, ``--jobs`` runs at a time, or on a Ray cluster with ``--ray-address``
    (:func:`train_on_ray`). A local run is started only once the previous one has created its folder, so the zoo's run
    ids never race.

    :return: the run folders of each algorithm
    """
    if getattr(args, "ray_address", None) is not None:
        return train_on_ray(args, env_name)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [(algo, seed) for algo in args.algos for seed in seeds]
    runs: dict[str, list[Path]] = {algo: [] for algo in args.algos}
    running: list[tuple[subprocess.Popen, list[str], Path]] = []
    start = time.time()

    def wait_for_one() -> None:
        process, command, expected_dir = running.pop(0)
        if process.wait() != 0:
            raise RuntimeError(f"Training run failed: {shlex.join(command)}")
        if not (expected_dir / "evaluations.npz").is_file():
            raise RuntimeError(f"{expected_dir} has no evaluations.npz: was --eval-freq larger than the budget?")

    for index, (algo, seed) in enumerate(jobs):
        if len(running) >= args.jobs:
            wait_for_one()
        expected_dir = run_dir(args.log_folder, algo, env_name, get_latest_run_id(f"{args.log_folder}/{algo}", env_name) + 1)
        elapsed = time.time() - start
        print(f"=== [{index + 1}/{len(jobs)}] {algo} seed {seed} -> {expected_dir} ({elapsed / 60:.1f} min elapsed)")
        command = train_command(args, algo, seed)
        process = subprocess.Popen(command)
        running.append((process, command, expected_dir))
        runs[algo].append(expected_dir)
        while args.jobs > 1 and not expected_dir.exists() and process.poll() is None:
            time.sleep(0.5)
    while running:
        wait_for_one()
    print(f"=== {len(jobs)} runs done in {(time.time() - start) / 60:.1f} min")
    return runs


def continued_runs(candidates: list[Path]) -> set[Path]:
    """
    :param candidates: run folders
    :return: those that one of them continues (``train -i <run>/...zip``): the continuing run's ``evaluations.npz``
        holds theirs, so only the last run of a chain counts as a seed
    """
    continued = set()
    for path in candidates:
        earlier = continued_run(path)
        if earlier is not None:
            folder = earlier.resolve()
            continued.update(run for run in candidates if run.resolve() in (folder, *folder.parents))
    return continued


def latest_runs(args: argparse.Namespace, env_name: EnvironmentName) -> dict[str, list[Path]]:
    """
    :return: the latest ``--seeds`` runs (with evaluations) of each algorithm, for ``--plot-only``; a run continued by
        a later one (``train -i``) is left out, its evaluations being in the later run's
    """
    runs = {}
    for algo in args.algos:
        last_id = get_latest_run_id(f"{args.log_folder}/{algo}", env_name)
        candidates = [run_dir(args.log_folder, algo, env_name, run_id) for run_id in range(last_id, 0, -1)]
        candidates = [path for path in candidates if (path / "evaluations.npz").is_file()]
        skipped = continued_runs(candidates)
        found = [path for path in candidates if path not in skipped][: args.seeds]
        if not found:
            raise FileNotFoundError(f"No {algo} run with evaluations for {env_name} in {args.log_folder}/{algo}")
        runs[algo] = sorted(found)
    return runs


def logs_success(path: Path) -> bool:
    """:return: whether the run's evaluations recorded ``is_success``"""
    with np.load(path / "evaluations.npz") as log:
        return "successes" in log and log["successes"].size > 0


def run_action_repeat(path: Path, env_id: str) -> int:
    """
    :param path: zoo run folder
    :param env_id: the env id the run trained on
    :return: the run's action repeat: its ``env_kwargs`` (:func:`~sb3_tdmpc.run_folders.run_env_kwargs`: the command
        line's, else the yml entry's) or the default of the id (2 for ``dmc/`` and ``mw/`` ids, else 1)
    """
    env_kwargs = run_env_kwargs(path)
    if "action_repeat" in env_kwargs:
        return int(env_kwargs["action_repeat"])
    return PAPER_ACTION_REPEAT if paper_task_name(env_id) is not None else 1


def load_curves(
    label: str, run_dirs: list[Path], metric: str, step_scales: list[float] | None = None, pad: bool = False
) -> Curves:
    """
    Read ``evaluations.npz`` of each run (mean over the eval episodes), truncated to the evaluations all runs have.

    :param label: label of the curves
    :param run_dirs: zoo run folders
    :param metric: ``"reward"`` (eval return) or ``"success"`` (success rate)
    :param step_scales: steps on the x axis per agent step of each run (None: agent steps)
    :param pad: keep the evaluations of the longest run instead, a shorter run's scores NaN after its last one
    """
    key = "successes" if metric == "success" else "results"
    timesteps, scores = [], []
    for index, path in enumerate(run_dirs):
        with np.load(path / "evaluations.npz") as log:
            scale = 1.0 if step_scales is None else step_scales[index]
            timesteps.append((log["timesteps"] * scale).round().astype(np.int64))
            scores.append(log[key].mean(axis=1))
    kept = max(timesteps, key=len) if pad else timesteps[0][: min(len(steps) for steps in timesteps)]
    for steps in timesteps:
        if not np.array_equal(steps[: len(kept)], kept[: len(steps)]):
            raise ValueError(f"The {label} runs were evaluated at different steps: {run_dirs}")
    table = np.full((len(scores), len(kept)), np.nan)
    for row, score in zip(table, scores, strict=True):
        row[: min(len(score), len(kept))] = score[: len(kept)]
    return Curves(label, kept, table)


def load_task_curves(
    label: str, run_dirs: list[Path], metric: str, step_scales: list[float] | None = None
) -> dict[str, Curves] | None:
    """
    Per-task curves of runs on a multitask env (``episode_tasks`` in ``evaluations.npz``, written by
    :class:`~sb3_tdmpc.common.callbacks.MultitaskEvalCallback`): at each evaluation, the mean over that task's episodes.

    :param label: label of the curves
    :param run_dirs: zoo run folders
    :param metric: ``"reward"`` or ``"success"``
    :param step_scales: steps on the x axis per agent step of each run (None: agent steps)
    :return: task name -> curves, or None when a run has no per-task evaluations
    """
    key = "successes" if metric == "success" else "results"
    per_task: dict[str, list[np.ndarray]] = {}
    timesteps = []
    for index, path in enumerate(run_dirs):
        with np.load(path / "evaluations.npz") as log:
            if "episode_tasks" not in log:
                return None
            scale = 1.0 if step_scales is None else step_scales[index]
            timesteps.append((log["timesteps"] * scale).round().astype(np.int64))
            values, episode_tasks = log[key], log["episode_tasks"]
            for index, task in enumerate(log["task_names"]):
                mask = episode_tasks == index
                # an evaluation without an episode of the task (fewer episodes than tasks) has no value for it
                means = np.where(mask.any(axis=1), (values * mask).sum(axis=1) / np.maximum(mask.sum(axis=1), 1), np.nan)
                per_task.setdefault(short_task_name(str(task)), []).append(means)
    n_evals = min(len(steps) for steps in timesteps)
    return {
        task: Curves(label, timesteps[0][:n_evals], np.stack([run[:n_evals] for run in runs]))
        for task, runs in per_task.items()
        if len(runs) == len(run_dirs)
    }


def portable_path(path: Path, base: Path) -> str:
    """
    :return: ``path`` from the last folder of ``base`` on (``logs/sac/Pendulum-v1_1`` for ``base=/home/me/logs``;
        resolved, so that ``base="."`` is named too): the files compare writes are shared, and must not carry the
        absolute paths of this machine
    """
    return (Path(base.resolve().name) / path.relative_to(base)).as_posix()


def paper_results_dir(args: argparse.Namespace) -> Path | None:
    """:return: the folder of published curves, if there is one"""
    for candidate in (args.paper_results, os.environ.get(PAPER_RESULTS_ENV_VAR), PAPER_RESULTS_DEFAULT):
        if candidate is not None and Path(candidate).is_dir():
            return Path(candidate)
    return None


def load_paper_curves(folder: Path, algo: str, task: str, metric: str, step_scale: float = 1.0) -> Curves | None:
    """
    Read a published learning curve ``<folder>/<algo>/<task>.csv`` (columns ``step,reward|success,seed``).

    :param step_scale: steps on the x axis per step of the file
    :return: the curves at the steps every seed has, or None when the file or the metric is missing
    """
    path = folder / algo / f"{task}.csv"
    if not path.is_file():
        return None
    table = pd.read_csv(path)
    if metric not in table.columns:
        return None
    by_seed = table.pivot_table(index="seed", columns="step", values=metric).dropna(axis="columns")
    label = f"{PAPER_LABELS.get(algo, algo)} (paper)"
    steps = (by_seed.columns.to_numpy() * step_scale).round().astype(np.int64)
    return Curves(label, steps, by_seed.to_numpy())


def confidence_band(scores: np.ndarray, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Mean over runs and its Student-t confidence interval, clipped to the lowest and highest run. With 2-3 runs the
    interval of the mean reaches far past every run (t = 12.7 for 2 runs), and an unclipped band would show returns
    that no run reached.

    :param scores: shape (n_runs, n_points)
    :return: mean, lower and upper edge of the band, shape (n_points,) each (all equal with a single run)
    """
    n_runs = scores.shape[0]
    mean = scores.mean(axis=0)
    if n_runs < 2:
        return mean, mean, mean
    t_quantile = stats.t.ppf((1 + confidence) / 2, df=n_runs - 1)
    half_width = t_quantile * scores.std(axis=0, ddof=1) / np.sqrt(n_runs)
    return mean, np.maximum(mean - half_width, scores.min(axis=0)), np.minimum(mean + half_width, scores.max(axis=0))


def values_at(curves: Curves, steps: np.ndarray) -> np.ndarray:
    """
    Each run's score at ``steps``, linearly interpolated between evaluations (NaN outside the range the run evaluated:
    NaN scores are evaluations it has not reached).

    :return: shape (n_runs, len(steps))
    """
    values = np.full((len(curves.scores), len(steps)), np.nan)
    for row, run in zip(values, curves.scores, strict=True):
        evaluated = ~np.isnan(run)
        if evaluated.any():
            timesteps = curves.timesteps[evaluated]
            inside = (steps >= timesteps[0]) & (steps <= timesteps[-1])
            row[inside] = np.interp(steps[inside], timesteps, run[evaluated])
    return values


def clip_to(curves: Curves, max_step: float) -> Curves:
    """:return: the curves up to ``max_step``, ending exactly there when they extend beyond it"""
    kept = curves.timesteps <= max_step
    steps = curves.timesteps[kept]
    if curves.timesteps[-1] > max_step:
        steps = np.append(steps, max_step)
    return Curves(curves.label, steps, values_at(curves, steps))


def draw_curves(
    curves: list[Curves], paper: list[Curves], title: str, ylabel: str, xlabel: str = "Environment steps"
) -> Figure:
    """
    Draw each algorithm's runs (thin), their mean and its band (see ``confidence_band``); ours solid, the published
    ones dashed. Every evaluation gets a marker, so that a curve with a single evaluation is still visible.

    :return: the figure, not yet saved
    """
    figure = Figure(figsize=(7, 4.5), layout="constrained")
    ax = figure.subplots()
    max_step = max(curve.timesteps[-1] for curve in curves)
    for curve, style in [(curve, "-") for curve in curves] + [(clip_to(curve, max_step), "--") for curve in paper]:
        mean, lower, upper = confidence_band(curve.scores)
        label = f"{curve.label} (n={len(curve.scores)})"
        (line,) = ax.plot(curve.timesteps, mean, style, marker="o", markersize=4, linewidth=2, label=label)
        color = line.get_color()
        ax.plot(curve.timesteps, curve.scores.T, style, marker="o", markersize=2, linewidth=0.8, color=color, alpha=0.35)
        ax.fill_between(curve.timesteps, lower, upper, color=color, alpha=0.2)
    ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
    ax.grid(alpha=0.3)
    caption = textwrap.fill(f"Thick: mean, thin: each run, band: {BAND_DESCRIPTION}.", width=50)
    ax.legend(title=caption, title_fontsize="small", fontsize="small")
    return figure


def format_cell(values: np.ndarray, decimals: int) -> str:
    """:return: ``mean [lower, upper]`` (see ``confidence_band``) over the runs of one column, or ``n/a``"""
    if np.isnan(values).any():
        return "n/a"
    mean, lower, upper = (edge[0] for edge in confidence_band(values[:, None]))
    return f"{mean:.{decimals}f} [{lower:.{decimals}f}, {upper:.{decimals}f}]"


def table_steps(curves: list[Curves], requested: list[int] | None) -> np.ndarray:
    """:return: the requested steps, or up to ``MAX_TABLE_COLUMNS`` evenly spaced evaluations (always the last)"""
    if requested:
        return np.array(requested)
    timesteps = min((curve.timesteps for curve in curves), key=len)
    indices = np.unique(np.linspace(0, len(timesteps) - 1, min(MAX_TABLE_COLUMNS, len(timesteps))).round().astype(int))
    return timesteps[indices]


def results_table(curves: list[Curves], paper: list[Curves], steps: np.ndarray, decimals: int) -> str:
    """:return: markdown table, one row per algorithm, one column per step"""
    writer = pytablewriter.MarkdownTableWriter()
    writer.headers = ["Algorithm", "Runs", *[f"{step:,}" for step in steps]]
    writer.value_matrix = [
        [curve.label, len(curve.scores), *[format_cell(column, decimals) for column in values_at(curve, steps).T]]
        for curve in curves + paper
    ]
    writer.margin = 1
    return writer.dumps()


def differences(settings: list[dict[str, Any]], keys: tuple[str, ...]) -> list[str]:
    """:return: ``key: value vs value`` for each of ``keys`` whose value is not the same in all ``settings``"""
    values = {key: sorted({repr(setting.get(key)) for setting in settings}) for key in keys}
    return [f"{key}: {' vs '.join(found)}" for key, found in values.items() if len(found) > 1]


def environment_differences(runs: dict[str, list[Path]]) -> list[str]:
    """
    :return: the env-related hyperparameters (wrappers, normalization...) that differ between runs (``env_kwargs``:
        those each run trained with, its command line's over its yml entry's)
    """
    configs = []
    for path in (path for run_dirs in runs.values() for path in run_dirs):
        config = saved_yaml(path, "config.yml")
        if config:
            configs.append({**config, "env_kwargs": run_env_kwargs(path) or None})
    return differences(configs, ENV_HYPERPARAMS)


def run_settings(path: Path) -> dict[str, Any]:
    """
    The settings a run was trained and evaluated with, as the zoo saved them into its folder: with ``--plot-only``
    the command line at hand need not be the one that trained the runs.

    :param path: zoo run folder
    :return: ``seed`` and the ``EVAL_SETTINGS`` (from ``args.yml``, the training steps from ``config.yml`` when
        ``-n`` was not given; None when not saved; a run that continued a model, ``-i``, counts the model's steps
        too where its file can be read), ``n_evaluations`` and ``last_evaluation`` (from ``evaluations.npz``)
    """
    args, config = saved_yaml(path, "args.yml"), saved_yaml(path, "config.yml")
    n_timesteps = args.get("n_timesteps", -1)
    if n_timesteps <= 0:
        n_timesteps = config.get("n_timesteps")
    trained_agent = args.get("trained_agent") or ""
    if trained_agent and n_timesteps is not None:
        n_timesteps += saved_model_timesteps(Path(trained_agent)) or 0  # the continued model's steps
    with np.load(path / "evaluations.npz") as log:
        timesteps = log["timesteps"]
    return {
        "seed": args.get("seed"),
        "n_timesteps": None if n_timesteps is None else int(n_timesteps),
        "eval_freq": args.get("eval_freq"),
        "eval_episodes": args.get("eval_episodes"),
        "n_eval_envs": args.get("n_eval_envs"),
        "n_evaluations": len(timesteps),
        "last_evaluation": int(timesteps[-1]),
    }


def describe_settings(settings: dict[str, Any]) -> str:
    """:return: the ``EVAL_SETTINGS`` of ``run_settings`` in words"""
    return (
        f"every {settings['eval_freq']} steps, {settings['eval_episodes']} episodes, {settings['n_eval_envs']} eval env(s), "
        f"{settings['n_timesteps']} training steps"
    )


def zoo_results(curves_by_algo: dict[str, Curves], env_name: str, folder_label: str) -> dict:
    """:return: the curves in the format of ``rl_zoo3.plots.all_plots -o`` (read by ``plot_from_file``)"""
    results: dict = {env_name: {}}
    headers, row = ["Environments"], [env_name]
    for algo, curve in curves_by_algo.items():
        n_runs = len(curve.scores)
        std_error = curve.scores.std(axis=0) / np.sqrt(n_runs)
        key = f"{algo.upper()}-{folder_label}"
        results[env_name][key] = {
            "timesteps": curve.timesteps,
            "mean": curve.scores.mean(axis=0),
            "std_error": std_error,
            "last_evals": curve.scores[:, -1],
            "std_error_last_eval": std_error[-1],
            "mean_per_eval": curve.scores.T,
        }
        headers.append(algo.upper())
        row.append(f"{curve.scores[:, -1].mean():.0f} +/- {std_error[-1]:.0f}")
    results["results_table"] = {"headers": headers, "value_matrix": [["", *[folder_label] * len(curves_by_algo)], row]}
    return results


def step_axis(
    args: argparse.Namespace, task: str | None, action_repeats: dict[str, list[int]], drawn_paper_algos: list[str]
) -> StepAxis:
    """
    :param args: the command line (``--steps``)
    :param task: the paper task name of the env (None: not a task of the published results)
    :param action_repeats: action repeat of each run, per algorithm
    :param drawn_paper_algos: the published curves to draw
    :return: the x axis: ``--steps``, or for ``auto`` simulator steps on a ``dmc/`` task when a run's action repeat is
        not the TD-MPC2 protocol's or the official TD-MPC curves (which count simulator steps) are drawn
    """
    unit = args.steps
    if unit == "auto":
        repeats = {repeat for per_algo in action_repeats.values() for repeat in per_algo}
        official = any(algo in SIMULATOR_STEP_PAPER_ALGOS for algo in drawn_paper_algos)
        unit = "env" if args.env.startswith("dmc/") and (repeats != {PAPER_ACTION_REPEAT} or official) else "agent"
    return StepAxis(unit, task)


def write_report(
    args: argparse.Namespace, runs: dict[str, list[Path]], env_name: EnvironmentName, output: Path
) -> tuple[Path, Path]:
    """
    Aggregate the runs and write the PNG, the markdown table and the zoo pickle into ``output``.

    :return: paths of the PNG and of the markdown file
    """
    metric = args.metric
    if metric == "auto":
        metric = "success" if all(logs_success(path) for paths in runs.values() for path in paths) else "reward"
    task = paper_task_name(args.env)
    paper_dir = paper_results_dir(args)
    drawn_paper_algos = paper_algos(args) if task is not None and paper_dir is not None else []
    action_repeats = {algo: [run_action_repeat(path, args.env) for path in paths] for algo, paths in runs.items()}
    axis = step_axis(args, task, action_repeats, drawn_paper_algos)
    step_scales = {algo: [axis.run_scale(repeat) for repeat in repeats] for algo, repeats in action_repeats.items()}
    curves_by_algo = {algo: load_curves(algo, run_dirs, metric, step_scales[algo]) for algo, run_dirs in runs.items()}
    curves = list(curves_by_algo.values())

    paper: list[Curves] = []
    if drawn_paper_algos:
        assert task is not None and paper_dir is not None
        for algo in drawn_paper_algos:
            published = load_paper_curves(paper_dir, algo, task, metric, axis.paper_scale(algo))
            if published is not None:
                paper.append(published)
        shipped = paper_dir.resolve() == PAPER_RESULTS_DEFAULT.resolve()
        paper_source = portable_path(PAPER_RESULTS_DEFAULT, PACKAGE_DIR) if shipped else paper_dir.name

    ylabel = "Success rate" if metric == "success" else "Episode return"
    output.mkdir(parents=True, exist_ok=True)
    png_path, table_path = output / "learning_curves.png", output / "results.md"
    draw_curves(curves, paper, args.env, ylabel, axis.label).savefig(png_path, dpi=120)

    settings_by_algo = {algo: [run_settings(path) for path in paths] for algo, paths in runs.items()}
    all_settings = [settings for algo_settings in settings_by_algo.values() for settings in algo_settings]
    eval_differences = differences(all_settings, EVAL_SETTINGS)
    if eval_differences:
        print("WARNING: the runs were not evaluated alike:", "; ".join(eval_differences))
        evaluation = "**The runs used different evaluation settings:** " + "; ".join(eval_differences) + " (runs below)."
    else:
        evaluation = f"Evaluation: {describe_settings(all_settings[0])}."

    steps = table_steps(curves, args.table_steps)
    lines = [
        f"# {' vs '.join(args.algos)} on {args.env}",
        "",
        f"{ylabel} of the evaluations: mean over runs [{BAND_DESCRIPTION}].",
        evaluation,
        f"Steps: {axis.description(action_repeats)}",
        "",
        results_table(curves, paper, steps, decimals=2 if metric == "success" else 1).strip(),
        "",
    ]
    if paper:
        source = f"`{paper_source}/<algo>/{task}.csv`"
        lines += [f"Published curves: {source} (linearly interpolated between their evaluations).", ""]
    env_differences = environment_differences(runs)
    if env_differences:
        print("WARNING: the algorithms did not see the same environment:", "; ".join(env_differences))
        lines += ["**The runs used different environment settings:** " + "; ".join(env_differences), ""]
    task_curves = {algo: load_task_curves(algo, run_dirs, metric, step_scales[algo]) for algo, run_dirs in runs.items()}
    if all(task_curves.values()):
        tasks = list(next(iter(task_curves.values())).keys())  # type: ignore[union-attr]
        lines += [f"## Per task ({len(tasks)} tasks; the table above is the mean over all evaluation episodes)", ""]
        for task in tasks:
            curves_of_task = [by_task[task] for by_task in task_curves.values() if by_task and task in by_task]
            lines += [
                f"### {task}",
                "",
                results_table(curves_of_task, [], steps, decimals=2 if metric == "success" else 1).strip(),
                "",
            ]
            draw_curves(curves_of_task, [], f"{args.env}: {task}", ylabel, axis.label).savefig(
                output / f"learning_curves_{task}.png", dpi=120
            )
    log_folder = Path(args.log_folder)
    lines += [f"Runs in the log folder `{log_folder.resolve().name}`, with their settings as saved in their folders:", ""]
    for algo, paths in runs.items():
        for path, settings in zip(paths, settings_by_algo[algo], strict=True):
            evaluations = f"{settings['n_evaluations']} evaluations up to step {settings['last_evaluation']}"
            run = portable_path(path, log_folder)
            lines.append(f"- {algo} `{run}`: seed {settings['seed']}, {describe_settings(settings)}; {evaluations}")
    lines.append("")
    table_path.write_text("\n".join(lines))

    with open(output / "results.pkl", "wb") as file:
        pickle.dump(zoo_results(curves_by_algo, env_name, log_folder.name), file)
    return png_path, table_path


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command line arguments without the program name (default: ``sys.argv[1:]``)
    """
    args = parse_args(argv)
    env_name = EnvironmentName(args.env)
    runs = latest_runs(args, env_name) if args.plot_only else train_all(args, env_name)
    compare_folder = f"{args.log_folder}/compare"
    output = args.output or Path(compare_folder) / f"{env_name}_{get_latest_run_id(compare_folder, env_name) + 1}"
    png_path, table_path = write_report(args, runs, env_name, output)
    print(table_path.read_text())
    print(f"Learning curves: {png_path}\nTable: {table_path}")


if __name__ == "__main__":
    main()
