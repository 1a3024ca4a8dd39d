"""
The training runs of ``python -m sb3_tdmpc.compare --ray-address ADDRESS`` as Ray tasks.

Each run of the grid is one task that asks for its CPUs and GPUs and runs the train command that ``--jobs`` runs locally,
with the node's Python and a log folder of its own. Its results come back to the driver's log folder:

- where the node sees the driver's log folder (the driver's machine, or a filesystem the nodes share), the run trains
  in ``<log folder>/.ray_runs/<algo>/<env>-seed<seed>-<key>/``; a run retried after its node died continues from its
  last checkpoint there (train flags ``--save-freq N --save-replay-buffer``), else it starts over;
- on a node that does not see it (or with ``local_runs``), the run trains in a temporary folder of the node and comes
  back as a zip archive through Ray's object store: evaluations, monitor files, config, output, final and best model,
  the replay buffer when the command saves it (``--save-replay-buffer``), no checkpoints; a retried run starts over.

The driver moves each finished run to the next zoo run folder ``<log folder>/<algo>/<env>_<id>/``, with ``train.log``
(the run's output) and ``ray_run.yml`` (the grid command and each attempt's node and resume step). A run folder whose
``ray_run.yml`` names the same command (but for the Python, the log folder and the thread count) and that holds the final
model is finished: the next call skips it.

Ray is imported only here, and only when a grid is trained.
"""

import ctypes
import datetime
import hashlib
import itertools
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from collections import deque
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

import yaml
from rl_zoo3.utils import get_latest_run_id

from sb3_tdmpc.run_folders import run_id, saved_yaml, zoo_runs

INSTALL_HINT = 'pip install "sb3-tdmpc[distributed]"'
# Inside the log folder: the runs under way on nodes that see it, and the token that tells a node it sees it.
STAGING_FOLDER = ".ray_runs"
RUN_RECORD = "ray_run.yml"
RUN_LOG = "train.log"
# Flags of the train command that do not change what a run computes: left out of the key that recognises a run.
NEUTRAL_FLAGS = ("-f", "--log-folder", "--num-threads")
CHECKPOINT = re.compile(r"rl_model_(\d+)_steps\.zip")
OUTPUT_LINES_IN_ERRORS = 30


@dataclass(frozen=True)
class GridRun:
    """
    One training run of a grid.

    :param algo: zoo algorithm name
    :param seed: the run's seed
    :param command: the ``sb3_tdmpc.train`` command line as ``--jobs`` runs it (Python first)
    """

    algo: str
    seed: int
    command: list[str]


@dataclass(frozen=True)
class RayOptions:
    """
    How the runs use the cluster.

    :param address: the cluster (``ray.init``'s address: ``auto``, ``host:port``, ``ray://host:10001``; ``local`` starts
        Ray on this machine)
    :param cpus_per_run: CPUs each run asks for (also its ``--num-threads`` unless the command sets it)
    :param gpus_per_run: GPUs each run asks for (fractions share a GPU)
    :param max_retries: how often a run whose node died is started again (-1: without limit)
    :param local_runs: train every run in a temporary folder of its node and send it back, even where the node sees
        the log folder
    """

    address: str
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    max_retries: int = 3
    local_runs: bool = False


@dataclass(frozen=True)
class RunTask:
    """
    What a node needs to train one run (see :func:`train_run`).

    :param run: the run of the grid
    :param env_name: the env as the zoo names its run folders
    :param log_folder: the driver's log folder (absolute)
    :param token: the content of the driver's token file in ``<log_folder>/.ray_runs/``, which only a node that sees the
        log folder finds (None: train in a temporary folder of the node)
    :param cwd: the driver's working folder: the command runs there where the node has it
    """

    run: GridRun
    env_name: str
    log_folder: str
    token: str | None
    cwd: str

    @property
    def key(self) -> str:
        """:return: what the run is recognised by (:func:`run_key`)"""
        return run_key(self.run.command)


def import_ray() -> Any:
    """:return: the ``ray`` module, or an ImportError that says how to install it"""
    try:
        import ray
    except ImportError as error:
        raise ImportError(f"--ray-address needs Ray: {INSTALL_HINT}") from error
    return ray


def run_key(command: list[str]) -> str:
    """:return: the command without its Python, log folder and thread count: what a finished run is recognised by"""
    kept: list[str] = []
    arguments = iter(command[1:])
    for argument in arguments:
        if argument in NEUTRAL_FLAGS:
            next(arguments, None)
        else:
            kept.append(argument)
    return shlex.join(kept)


def with_flag(command: list[str], flags: tuple[str, ...], value: str) -> list[str]:
    """:return: the command with the value of the first of ``flags`` it has replaced, or ``flags[0] value`` added"""
    for index, argument in enumerate(command[:-1]):
        if argument in flags:
            return [*command[: index + 1], value, *command[index + 2 :]]
    return [*command, flags[0], value]


def finished_run(log_folder: Path, run: GridRun, env_name: str) -> Path | None:
    """:return: the latest run folder that a grid trained with ``run``'s command and that holds its final model, if any"""
    key = run_key(run.command)
    for path in reversed(zoo_runs(log_folder / run.algo, env_name)):
        record = path / RUN_RECORD
        if (path / f"{env_name}.zip").is_file() and record.is_file():
            if (yaml.safe_load(record.read_text()) or {}).get("command") == key:
                return path
    return None


def node_name() -> str:
    """:return: the host name, and the Ray node id where this runs in a Ray worker"""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return f"{socket.gethostname()} (node {ray.get_runtime_context().get_node_id()[:12]})"
    return socket.gethostname()


# Resolved here: between fork and exec, the training process only calls it (see die_with_parent).
LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform == "linux" else None
PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """In the training process (Linux): killed when the Ray worker dies, so that a dead node leaves no run behind."""
    assert LIBC is not None
    LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def run_command(command: list[str], cwd: Path, log_path: Path, header: str) -> tuple[int, str]:
    """
    Run a train command, its output both printed (Ray sends it to the driver) and appended to ``log_path``.

    :return: the exit code and the last lines of the output
    """
    last_lines: deque[str] = deque(maxlen=OUTPUT_LINES_IN_ERRORS)
    with open(log_path, "a") as log:
        log.write(f"=== {header}\n$ {shlex.join(command)}\n")
        process = subprocess.Popen(
            command,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            preexec_fn=die_with_parent if sys.platform == "linux" else None,
        )
        assert process.stdout is not None
        for line in process.stdout:
            log.write(line)
            print(line, end="", flush=True)
            last_lines.append(line)
        return process.wait(), "".join(last_lines)


def latest_checkpoint(runs: list[Path], saves_buffer: bool, budget: int) -> Path | None:
    """
    :return: the checkpoint of the most steps short of ``budget`` among ``runs``, with its replay buffer when the
        command saves it (it is written after the model)
    """
    found = []
    for run in runs:
        for path in run.glob("rl_model_*_steps.zip"):
            step = checkpoint_step(path)
            complete = not saves_buffer or (run / f"rl_model_replay_buffer_{step}_steps.pkl").is_file()
            if 0 < step < budget and complete:
                found.append((step, path))
    return max(found)[1] if found else None


def checkpoint_step(path: str | Path) -> int:
    """:return: the step of a checkpoint ``rl_model_N_steps.zip``, 0 for anything else"""
    match = CHECKPOINT.fullmatch(Path(path).name)
    return int(match.group(1)) if match else 0


def run_budget(run: Path) -> int:
    """:return: the training steps of a zoo run: its ``-n``, or its yml's ``n_timesteps`` (0 before they are saved)"""
    n_timesteps = saved_yaml(run, "args.yml").get("n_timesteps", -1)
    if n_timesteps is None or n_timesteps <= 0:
        n_timesteps = saved_yaml(run, "config.yml").get("n_timesteps") or 0
    return int(n_timesteps)


def trimmed_monitor(path: Path, steps_per_env: int) -> str:
    """:return: a monitor file with the episodes that ended within ``steps_per_env`` steps of its env"""
    lines = path.read_text().splitlines(keepends=True)
    kept, steps = lines[:2], 0
    for line in lines[2:]:
        steps += int(float(line.split(",")[1]))
        if steps > steps_per_env:
            break
        kept.append(line)
    return "".join(kept)


def merge_resumed(chain: list[Path], env_name: str) -> None:
    """
    Make the last run of a chain (each run continued from a checkpoint of the one before, ``train -i``) the run of the
    grid's command: its ``args.yml`` is the first run's (``-n`` the whole budget, no ``-i``); the episodes the earlier
    runs finished before the checkpoint the next one continued from join its monitor files (``interrupted_<k>.<env>
    .monitor.csv``, read with the others by SB3's ``load_results``). Its evaluations hold the earlier ones already.
    """
    final = chain[-1]
    shutil.copy2(chain[0] / env_name / "args.yml", final / env_name / "args.yml")
    start = 0
    for index, (run, successor) in enumerate(itertools.pairwise(chain), start=1):
        step = checkpoint_step(saved_yaml(successor, "args.yml").get("trained_agent") or "")
        monitors = sorted(run.glob("*.monitor.csv"))
        for monitor in monitors:
            steps_per_env = (step - start) // max(len(monitors), 1)
            (final / f"interrupted_{index}.{monitor.name}").write_text(trimmed_monitor(monitor, steps_per_env))
        start = step
    for run in chain[:-1]:
        shutil.rmtree(run)


def load_attempts(staging: Path) -> list[dict[str, Any]]:
    """:return: the attempts recorded in a staging folder"""
    path = staging / "attempts.yml"
    return list(yaml.safe_load(path.read_text()) or []) if path.is_file() else []


def train_attempt(task: RunTask, staging: Path) -> Path:
    """
    Train the run in ``staging`` (its zoo log folder): from the last checkpoint a killed attempt left there, else from
    the start; or nothing, when an earlier attempt finished it.

    :return: the finished run folder, with ``train.log`` and ``ray_run.yml``
    """
    run, env_name = task.run, task.env_name
    algo_folder = staging / run.algo
    runs = zoo_runs(algo_folder, env_name)
    if runs and (runs[-1] / RUN_RECORD).is_file():
        return runs[-1]
    budget = run_budget(runs[0]) if runs else 0  # a continued run's -n is what was left: the first run's is the budget
    checkpoint = latest_checkpoint(runs, "--save-replay-buffer" in run.command, budget)
    for stale in runs:  # the runs after the checkpoint's did not get as far: their steps are trained again
        if checkpoint is None or run_id(stale) > run_id(checkpoint.parent):
            shutil.rmtree(stale)
    command = with_flag([sys.executable, *run.command[1:]], ("-f", "--log-folder"), str(staging))
    attempts = load_attempts(staging)
    attempt = {"node": node_name(), "started": datetime.datetime.now().isoformat(timespec="seconds")}
    header = f"{run.algo} seed {run.seed}, attempt {len(attempts) + 1} on {attempt['node']}"
    if checkpoint is not None:
        step = checkpoint_step(checkpoint)
        command = with_flag(command, ("-n", "--n-timesteps"), str(budget - step))
        command = with_flag(command, ("-i", "--trained-agent"), str(checkpoint))
        attempt["resumed_from_step"] = step
        header += f", continued from the checkpoint at step {step}"
    attempts.append(attempt)
    (staging / "attempts.yml").write_text(yaml.safe_dump(attempts, sort_keys=False))
    cwd = Path(task.cwd) if Path(task.cwd).is_dir() else staging
    exit_code, output = run_command(command, cwd, staging / RUN_LOG, header)
    if exit_code != 0:
        failed = f"Training run failed (exit code {exit_code}) on {attempt['node']}: {shlex.join(command)}"
        raise RuntimeError(f"{failed}\n{output}")
    chain = zoo_runs(algo_folder, env_name)
    final = chain[-1]
    if not (final / "evaluations.npz").is_file():
        raise RuntimeError(f"{run.algo} seed {run.seed} has no evaluations.npz: was --eval-freq larger than the budget?")
    if len(chain) > 1:
        merge_resumed(chain, env_name)
    shutil.move(staging / RUN_LOG, final / RUN_LOG)
    record = {"command": task.key, "algo": run.algo, "seed": run.seed, "attempts": attempts}
    (final / RUN_RECORD).write_text(yaml.safe_dump(record, sort_keys=False))
    return final


def sees_log_folder(task: RunTask) -> bool:
    """:return: whether this node sees the driver's log folder (it finds the driver's token file there)"""
    if task.token is None:
        return False
    token_file = Path(task.log_folder) / STAGING_FOLDER / f"driver-{task.token}"
    try:
        return token_file.read_text() == task.token
    except OSError:
        return False


def staging_folder(log_folder: Path, task: RunTask) -> Path:
    """:return: where a run trains on a node that sees the log folder (one folder per run of the grid)"""
    digest = hashlib.sha1(task.key.encode()).hexdigest()[:10]
    return log_folder / STAGING_FOLDER / task.run.algo / f"{task.env_name}-seed{task.run.seed}-{digest}"


def run_archive(run: Path) -> bytes:
    """:return: a zip archive of a run folder without its checkpoints (``rl_model_*``)"""
    buffer = BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(run.rglob("*")):
            if path.is_file() and not path.name.startswith("rl_model_"):
                archive.write(path, path.relative_to(run).as_posix())
    return buffer.getvalue()


def train_run(task: RunTask) -> dict[str, Any]:
    """
    The Ray task of one run: train it where its results reach the driver (see the module docstring).

    :return: ``{"staged": run folder}`` on a node that sees the log folder, else ``{"archive": zip bytes}``; with the
        ``node`` it trained on
    """
    if sees_log_folder(task):
        staging = staging_folder(Path(task.log_folder), task)
        staging.mkdir(parents=True, exist_ok=True)
        return {"staged": str(train_attempt(task, staging)), "node": node_name()}
    staging = Path(tempfile.mkdtemp(prefix=f"sb3_tdmpc_{task.run.algo}_seed{task.run.seed}_"))
    try:
        return {"archive": run_archive(train_attempt(task, staging)), "node": node_name()}
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def place_run(result: dict[str, Any], log_folder: Path, algo: str, env_name: str) -> Path:
    """
    Put a run that a task finished in the log folder, as the next zoo run folder of its algorithm.

    :return: the run folder
    """
    target = log_folder / algo / f"{env_name}_{get_latest_run_id(str(log_folder / algo), env_name) + 1}"
    target.parent.mkdir(parents=True, exist_ok=True)
    if "staged" in result:
        staged = Path(result["staged"])
        staged.rename(target)
        shutil.rmtree(staged.parents[1], ignore_errors=True)  # the run's staging folder: attempts.yml
    else:
        with zipfile.ZipFile(BytesIO(result["archive"])) as archive:
            archive.extractall(target)
    return target


def remove_empty_folders(folder: Path) -> None:
    """Remove ``folder`` and the folders in it that hold nothing (the staging folders of the runs that are placed)."""
    for path in sorted(folder.glob("**/"), key=lambda path: len(path.parts), reverse=True):
        if not any(path.iterdir()):
            path.rmdir()


def connect(ray: Any, address: str) -> None:
    """Connect to the cluster at ``address`` (``local``: start Ray on this machine, without its dashboard)."""
    if address == "local":
        ray.init(address="local", include_dashboard=False)
    else:
        ray.init(address=address)


def submit(ray: Any, tasks: list[RunTask], options: RayOptions) -> dict[Any, RunTask]:
    """:return: the Ray object of each submitted run"""
    remote = ray.remote(train_run)
    return {
        remote.options(
            name=f"train {task.run.algo} seed {task.run.seed}",
            num_cpus=options.cpus_per_run,
            num_gpus=options.gpus_per_run,
            max_retries=options.max_retries,
            retry_exceptions=False,  # a failing command fails again; only a lost node is retried
        ).remote(task): task
        for task in tasks
    }


def train_grid(grid: list[GridRun], log_folder: str | Path, env_name: str, options: RayOptions) -> dict[tuple[str, int], Path]:
    """
    Train the runs of a grid that the log folder does not hold finished yet, each as a Ray task (see the module
    docstring), and put them into the log folder as they finish.

    :param grid: the runs
    :param log_folder: the driver's log folder
    :param env_name: the env as the zoo names its run folders
    :param options: the cluster and the resources of each run
    :return: the run folder of each (algo, seed), in ``log_folder`` as given
    """
    given_folder, log_folder = Path(log_folder), Path(log_folder).resolve()
    runs: dict[tuple[str, int], Path] = {}
    missing = []
    for run in grid:
        done = finished_run(log_folder, run, env_name)
        if done is not None:
            runs[run.algo, run.seed] = given_folder / run.algo / done.name
            print(f"=== {run.algo} seed {run.seed}: finished in {runs[run.algo, run.seed]}, skipped")
        else:
            missing.append(run)
    if not missing:
        return runs
    ray = import_ray()
    token = None if options.local_runs else uuid.uuid4().hex
    token_file = log_folder / STAGING_FOLDER / f"driver-{token}"
    if token is not None:
        token_file.parent.mkdir(parents=True, exist_ok=True)
        token_file.write_text(token)
    start = time.time()
    failures = []
    try:
        connect(ray, options.address)
        pending = submit(ray, [RunTask(run, env_name, str(log_folder), token, os.getcwd()) for run in missing], options)
        print(f"=== {len(pending)} runs submitted to the Ray cluster ({len(grid) - len(missing)} finished before)")
        while pending:
            (ready,), _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready).run
            elapsed = f"{(time.time() - start) / 60:.1f} min"
            try:
                result = ray.get(ready)
            except ray.exceptions.RayError as error:
                failures.append(f"{run.algo} seed {run.seed}")
                print(f"=== {run.algo} seed {run.seed} failed ({elapsed}):\n{error}")
                continue
            runs[run.algo, run.seed] = given_folder / run.algo / place_run(result, log_folder, run.algo, env_name).name
            print(f"=== {run.algo} seed {run.seed} trained on {result['node']} -> {runs[run.algo, run.seed]} ({elapsed})")
    finally:
        ray.shutdown()
        token_file.unlink(missing_ok=True)
        remove_empty_folders(log_folder / STAGING_FOLDER)
    if failures:
        raise RuntimeError(
            f"{len(failures)} of {len(grid)} runs failed ({', '.join(failures)}); the others are in {log_folder}. "
            "The same command again trains only the missing runs."
        )
    print(f"=== {len(missing)} runs done in {(time.time() - start) / 60:.1f} min")
    return runs
