"""
Fault soak of ``python -m sb3_tdmpc.train`` with checkpoints: one uninterrupted run (the reference), then the same
budget as a chain of runs killed at random moments (SIGKILL, SIGINT, SIGTERM) and continued each time with ``-i``
from the newest complete checkpoint (``--save-freq``, ``--save-replay-buffer``), or from the final save that a SIGINT
or SIGTERM stop writes. After every stop each model (``.zip``) and replay buffer (``.pkl``) of the run folders is
loaded and checked: a model's step count against its name, a buffer's transitions against the steps of its model.
Reports the kills by signal, the resumes, the files checked and corrupted, per kill the env steps trained again
(those after the checkpoint the chain continued from) and the updates lost, and the chain's final step count,
replay buffer and updates against the reference's. Prints a markdown table and writes JSON (default
``benchmarks/results/fault_soak_<algo>.json``); exits with 1 if a file is corrupted, a run fails, a kill costs more
steps than the checkpoint interval, or the chain does not reach the reference's step count.

    python benchmarks/fault_soak.py --algo tdmpc2 --steps 3000 --save-freq 250 --kills 24 --signals KILL INT
    python benchmarks/fault_soak.py --algo sac --steps 2000 --save-freq 200 --kills 12 --signals KILL INT TERM

Each run is a small model (``SOAK_PARAMS``, ``--params`` to change) in a temporary folder (``--log-folder`` to keep
the runs). A kill lands at a random env step after the run's start (``--moment``: uniform over ``2 * --mean-steps``
steps, or exponential with that mean), or, for a ``--aim-at-saves`` share of the kills, within
``--save-window-ms`` after the step of a checkpoint, while its files are being written. The runs report their step
and update count through :class:`ProgressFile` (the zoo's ``callback`` hyperparameter).
"""

import argparse
import dataclasses
import datetime
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
from huggingface_sb3 import EnvironmentName
from stable_baselines3.common.callbacks import BaseCallback

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
SIGNALS = {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM}
GRACEFUL = {"INT", "TERM"}
# The variable naming the file where ProgressFile writes a run's step and update count.
PROGRESS_VARIABLE = "SB3_TDMPC_FAULT_SOAK_PROGRESS"
PROGRESS_CALLBACK = "benchmarks.fault_soak.ProgressFile"
# Small models, as the zoo tests train them (the replay buffer gets room for the whole budget, see soak_params).
SOAK_PARAMS = {
    "tdmpc2": [
        "policy_kwargs:dict(model_size=1, mlp_dim=32, latent_dim=16, enc_dim=32, num_q=2)",
        "num_samples:16",
        "num_elites:4",
        "num_pi_trajs:2",
        "iterations:1",
        "learning_starts:50",
        "batch_size:8",
    ],
    "tdmpc": [
        "policy_kwargs:dict(latent_dim=16, mlp_dim=32, enc_dim=32)",
        "num_samples:40",
        "num_elites:4",
        "iterations:1",
        "learning_starts:50",
        "batch_size:8",
    ],
    "sac": ["policy_kwargs:dict(net_arch=[32, 32])", "learning_starts:50", "batch_size:32"],
}
CHECKPOINT = re.compile(r"rl_model_(\d+)_steps\.zip")
CHECKPOINT_BUFFER = re.compile(r"rl_model_replay_buffer_(\d+)_steps\.pkl")
# The temporary files of the package's atomic saves (sb3_tdmpc.common.replay_io).
TEMPORARY = re.compile(r"\..+\.[0-9a-f]{8}\.tmp")
FINAL_BUFFER = "replay_buffer.pkl"


class ProgressFile(BaseCallback):
    """
    Writes the model's step count and update count into the file named by the ``SB3_TDMPC_FAULT_SOAK_PROGRESS``
    variable, at every env step (before the callbacks listed after it, e.g. a checkpoint of that step) and at every
    rollout start (after the updates of the previous rollout), overwriting one line in place.
    """

    def _init_callback(self) -> None:
        self._descriptor = os.open(os.environ[PROGRESS_VARIABLE], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)

    def _write(self) -> None:
        os.pwrite(self._descriptor, f"{self.model.num_timesteps:>12d} {self.model._n_updates:>12d}\n".encode(), 0)

    def _on_rollout_start(self) -> None:
        self._write()

    def _on_step(self) -> bool:
        self._write()
        return True


def read_progress(path: Path) -> tuple[int, int] | None:
    """:return: the step and update count a run wrote last (None: none yet)"""
    try:
        steps, updates = path.read_text().split()
        return int(steps), int(updates)
    except (OSError, ValueError):
        return None


@dataclasses.dataclass
class Resume:
    """Where a run of the chain starts: a saved model and its replay buffer (none for the first run)."""

    model: Path | None = None
    steps: int = 0
    updates: int = 0
    transitions: int = 0
    seed_updates_completed: int | None = None


@dataclasses.dataclass
class FileCheck:
    """What loading one file found."""

    path: str
    kind: str
    problem: str | None = None
    steps: int | None = None
    updates: int | None = None
    transitions: int | None = None
    seed_updates_completed: int | None = None


@dataclasses.dataclass
class Segment:
    """One run of the chain: where it started, where it was stopped, what it wrote."""

    index: int
    start: Resume
    folder: Path | None = None
    signal: str | None = None
    aimed_at_save: bool = False
    target_step: int | None = None
    save_at_target: str | None = None
    reached: tuple[int, int] | None = None
    returncode: int | None = None
    seconds: float = 0.0
    log: str = ""
    problems: list[str] = dataclasses.field(default_factory=list)


def algorithm_class(algo: str) -> Any:
    if algo == "sac":
        return stable_baselines3.SAC
    import sb3_tdmpc

    return getattr(sb3_tdmpc, algo.upper())


def soak_params(args: argparse.Namespace) -> list[str]:
    """The ``-params`` of every run: the model settings, a replay buffer that holds the whole budget, the progress file."""
    params = list(args.params if args.params is not None else SOAK_PARAMS[args.algo])
    if not any(param.startswith("buffer_size:") for param in params):
        params.append(f"buffer_size:{args.steps + 100}")
    return [*params, f"callback:'{PROGRESS_CALLBACK}'"]


def train_command(args: argparse.Namespace, log_folder: str, steps: int, resume: Path | None) -> list[str]:
    """The zoo command of one run (paths relative to the folder it runs in)."""
    command = ["python", "-m", "sb3_tdmpc.train", "--algo", args.algo, "--env", args.env, "-f", log_folder]
    command += ["--seed", str(args.seed), "-n", str(steps), "--eval-freq", "-1", "--save-freq", str(args.save_freq)]
    command += ["--save-replay-buffer", "--verbose", "1"]
    if resume is not None:
        command += ["-i", str(resume)]
    return [*command, "-params", *soak_params(args)]


def restore_default_interrupt() -> None:
    """In the child: Ctrl-C's default, which a background parent (``command &``, nohup) would pass on as ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_folders(log_root: Path, args: argparse.Namespace) -> set[Path]:
    folder = log_root / args.algo
    return {path for path in folder.glob(f"{EnvironmentName(args.env)}_*") if path.is_dir()} if folder.is_dir() else set()


class KillPlan:
    """
    When the running segment gets its signal: a random moment within the env step ``target_step`` (from the moment
    its count is written, a share ``step_fraction`` of the step's duration later), or ``delay_s`` after a checkpoint's
    step, while its files are being saved.
    """

    def __init__(self, name: str, target_step: int, step_fraction: float = 0.0, delay_s: float | None = None):
        self.name, self.target_step, self.step_fraction, self.delay_s = name, target_step, step_fraction, delay_s

    @property
    def aimed_at_save(self) -> bool:
        return self.delay_s is not None

    def delay(self, step_seconds: float) -> float:
        return self.delay_s if self.delay_s is not None else self.step_fraction * step_seconds


def plan_kill(args: argparse.Namespace, rng: np.random.Generator, start: int) -> KillPlan | None:
    """
    :param start: the step count the segment starts from
    :return: the kill of the segment, or None when no env step is left to kill it at
    """
    if start >= args.steps - 1:
        return None
    name = str(rng.choice(args.signals))
    saves = [start + k * args.save_freq for k in (1, 2) if start + k * args.save_freq < args.steps]
    if saves and rng.random() < args.aim_at_saves:
        return KillPlan(name, int(rng.choice(saves)), delay_s=float(rng.uniform(0, args.save_window_ms / 1000)))
    if args.moment == "uniform":
        offset = int(rng.integers(1, 2 * args.mean_steps + 1))
    else:
        offset = max(1, math.ceil(rng.exponential(args.mean_steps)))
    if start + offset >= args.steps:
        offset = int(rng.integers(1, args.steps - start))
    return KillPlan(name, start + offset, step_fraction=float(rng.random()))


def signal_when_due(process: subprocess.Popen, progress: Path, plan: KillPlan) -> None:
    """Watch the run's step count and send the planned signal to its process group (unless it ends first)."""
    last_step, changed = None, [time.perf_counter()] * 2  # when the step count changed, the last two times
    while process.poll() is None:
        reached = read_progress(progress)
        step = None if reached is None else reached[0]
        if step != last_step:
            last_step, changed = step, [changed[1], time.perf_counter()]
        if step is not None and step >= plan.target_step:
            time.sleep(plan.delay(changed[1] - changed[0]))
            os.killpg(process.pid, SIGNALS[plan.name])
            return
        near = step is not None and step >= plan.target_step - 2
        time.sleep(0.001 if near else 0.02)


def run_segment(command: list[str], workdir: Path, progress: Path, log: Path, plan: KillPlan | None, timeout: float) -> int:
    """
    Run one training command in its own process group, send it the planned signal, wait for it to end.

    :return: its exit code (negative: the signal that ended it)
    """
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"), PROGRESS_VARIABLE: str(progress)}
    env["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    with open(log, "w") as output:
        process = subprocess.Popen(
            [sys.executable, *command[1:]],
            cwd=workdir,
            env=env,
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: the signal reaches the run and nothing else
            preexec_fn=restore_default_interrupt,
        )
        try:
            if plan is not None:
                signal_when_due(process, progress, plan)
            return process.wait(timeout=timeout)
        finally:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


class FileChecker:
    """Loads every model and replay buffer of the run folders once per version of the file (size, mtime)."""

    def __init__(self, args: argparse.Namespace, workdir: Path):
        from stable_baselines3.common.save_util import load_from_pkl

        self.algorithm, self.load_buffer, self.workdir = algorithm_class(args.algo), load_from_pkl, workdir
        self.save_freq = args.save_freq
        self.final_model = f"{EnvironmentName(args.env)}.zip"
        self.seen: dict[tuple[str, int, int], FileCheck] = {}
        self.checked = 0
        self.corrupted: list[FileCheck] = []

    def relative(self, path: Path) -> str:
        return path.relative_to(self.workdir).as_posix()

    def check(self, path: Path) -> FileCheck:
        stat = path.stat()
        key = (self.relative(path), stat.st_size, stat.st_mtime_ns)
        if key not in self.seen:
            self.seen[key] = self._load(path)
            self.checked += 1
        return self.seen[key]

    def _load(self, path: Path) -> FileCheck:
        kind = "model" if path.suffix == ".zip" else "replay buffer"
        result = FileCheck(self.relative(path), kind)
        try:
            if kind == "model":
                model = self.algorithm.load(path, device="cpu")
                result.steps, result.updates = model.num_timesteps, model._n_updates
                result.seed_updates_completed = getattr(model, "seed_updates_completed", None)
            else:
                result.transitions = int(self.load_buffer(path).size())
        except Exception as error:  # any failure to load is what the soak looks for
            result.problem = f"does not load: {type(error).__name__}: {str(error)[:200]}"
        return result

    def check_folder(self, folder: Path, segment: Segment) -> dict[str, FileCheck]:
        """Check the models and replay buffers of one run folder against the segment that wrote it."""
        checks = {path.name: self.check(path) for path in sorted(folder.iterdir()) if path.suffix in (".zip", ".pkl")}
        for name, check in checks.items():
            if check.problem is None:
                check.problem = self._inconsistency(name, check, checks, segment)
            if check.problem is not None and check not in self.corrupted:
                self.corrupted.append(check)
        return checks

    def _inconsistency(self, name: str, check: FileCheck, checks: dict[str, FileCheck], segment: Segment) -> str | None:
        """
        A model's step count must be its name's, past the segment's start, on the checkpoint schedule; a buffer must hold
        the transitions of its model's steps: those it started with and one per step since, less the step under way
        when the file was written (SB3 stores a step's transition after that step's callbacks).
        """
        start = segment.start
        checkpoint = CHECKPOINT.fullmatch(name)
        if checkpoint is not None:
            if check.steps != int(checkpoint.group(1)):
                return f"holds step {check.steps}, named {checkpoint.group(1)}"
            if check.steps <= start.steps or (check.steps - start.steps) % self.save_freq:
                return f"step {check.steps} is not on the checkpoint schedule from step {start.steps}"
            return None
        if check.kind == "model":
            return None
        buffer = CHECKPOINT_BUFFER.fullmatch(name)
        model = checks.get(f"rl_model_{buffer.group(1)}_steps.zip" if buffer else self.final_model)
        steps = int(buffer.group(1)) if buffer else model.steps if model is not None else None
        if steps is None:
            return None
        collected = start.transitions + steps - start.steps
        if not collected - 1 <= check.transitions <= collected:
            return f"{check.transitions} transitions for step {steps} (expected {collected - 1} or {collected})"
        return None


def temporaries(folder: Path) -> list[Path]:
    return sorted(path for path in folder.iterdir() if TEMPORARY.fullmatch(path.name))


def resume_points(folder: Path, checks: dict[str, FileCheck], final_model: str) -> list[Resume]:
    """The complete saves of a run folder (a model and its replay buffer, both loaded fine), as resume points."""
    pairs = [(final_model, FINAL_BUFFER)]
    pairs += [
        (name, f"rl_model_replay_buffer_{match.group(1)}_steps.pkl")
        for name in checks
        if (match := CHECKPOINT.fullmatch(name))
    ]
    points = []
    for model_name, buffer_name in pairs:
        model, buffer = checks.get(model_name), checks.get(buffer_name)
        if model is None or buffer is None or model.problem or buffer.problem:
            continue
        assert model.steps is not None and model.updates is not None and buffer.transitions is not None
        points.append(
            Resume(folder / model_name, model.steps, model.updates, buffer.transitions, model.seed_updates_completed)
        )
    return points


def newest(points: list[Resume], final_model: str) -> Resume:
    """The resume point with the most steps; at equal steps a final save (its buffer holds the step under way)."""
    return max(
        points, key=lambda point: (point.steps, point.transitions, point.model is not None and point.model.name == final_model)
    )


def segment_problems(segment: Segment, plan: KillPlan | None, learning_starts: int | None) -> list[str]:
    """What went wrong with a run, beyond its files: a failure, a graceful stop that did not stop, a repeated seed phase."""
    problems = []
    expected = -signal.SIGKILL if plan is not None and plan.name == "KILL" else 0
    if segment.returncode != expected:
        problems.append(f"exit code {segment.returncode} (expected {expected}): {segment.log[-1500:]}")
    resumed = segment.start.model is not None
    if resumed and segment.reached is not None and segment.reached[0] > segment.start.steps:
        if "Loading replay buffer" not in segment.log:
            problems.append("continued without its replay buffer")
        seeded = learning_starts is not None and segment.start.seed_updates_completed == learning_starts
        if seeded and "pretraining the world model" in segment.log:
            problems.append("repeated the seed phase")
    return problems


def learning_starts_of(params: list[str]) -> int | None:
    found = [int(param.split(":", 1)[1]) for param in params if param.startswith("learning_starts:")]
    return found[-1] if found else None


class Soak:
    """The reference run and the interrupted chain, in one working folder."""

    def __init__(self, args: argparse.Namespace, workdir: Path):
        self.args, self.workdir = args, workdir
        self.checker = FileChecker(args, workdir)
        self.rng = np.random.default_rng(args.seed)
        self.learning_starts = learning_starts_of(soak_params(args)) if args.algo != "sac" else None
        self.segments: list[Segment] = []
        self.kills: list[dict[str, Any]] = []
        self.leftover_temporaries: list[str] = []

    def run(self, log_folder: str, start: Resume, plan: KillPlan | None) -> Segment:
        index = len(self.segments)
        segment = Segment(index, start, signal=plan.name if plan else None)
        if plan is not None:
            segment.aimed_at_save, segment.target_step = plan.aimed_at_save, plan.target_step
        resume = None if start.model is None else start.model.relative_to(self.workdir)
        command = train_command(self.args, log_folder, self.args.steps - start.steps, resume)
        before = run_folders(self.workdir / log_folder, self.args)
        progress, log = self.workdir / f"progress_{index}.txt", self.workdir / f"segment_{index}.log"
        began = time.perf_counter()
        try:
            segment.returncode = run_segment(command, self.workdir, progress, log, plan, self.args.stop_timeout)
        except subprocess.TimeoutExpired:
            segment.problems.append(f"still running {self.args.stop_timeout:.0f} s after its SIG{plan.name if plan else '-'}")
        segment.seconds = time.perf_counter() - began
        segment.reached = read_progress(progress)
        segment.log = log.read_text(errors="replace")
        new = sorted(run_folders(self.workdir / log_folder, self.args) - before)
        segment.folder = new[-1] if new else None
        segment.problems += segment_problems(segment, plan, self.learning_starts)
        self.segments.append(segment)
        return segment

    def check(self, segment: Segment) -> list[Resume]:
        """Check the files of the segment's folder; :return: its complete saves"""
        if segment.folder is None:
            return []
        checks = self.checker.check_folder(segment.folder, segment)
        left = temporaries(segment.folder)
        if left and segment.signal != "KILL":
            segment.problems.append(f"left temporary files after a {segment.signal or 'normal'} end: {[p.name for p in left]}")
        self.leftover_temporaries += [self.checker.relative(path) for path in left]
        points = resume_points(segment.folder, checks, self.checker.final_model)
        trained = segment.reached is not None and segment.reached[0] > segment.start.steps
        final = [point for point in points if point.model is not None and point.model.name == self.checker.final_model]
        if segment.signal in GRACEFUL and trained and not final:
            segment.problems.append(f"no final model and replay buffer after SIG{segment.signal}")
        if segment.aimed_at_save:
            segment.save_at_target = self.save_state(segment.folder, segment.target_step)
        return points

    def save_state(self, folder: Path, step: int | None) -> str:
        """What a kill timed to hit the checkpoint of ``step`` left of it: both files, the model only, or neither."""
        model, buffer = folder / f"rl_model_{step}_steps.zip", folder / f"rl_model_replay_buffer_{step}_steps.pkl"
        return "complete" if model.is_file() and buffer.is_file() else "model only" if model.is_file() else "none"

    def reference(self) -> dict[str, Any]:
        segment = self.run("reference", Resume(), None)
        points = self.check(segment)
        final = [point for point in points if point.model is not None and point.model.name == self.checker.final_model]
        if not final:
            segment.problems.append("the reference run left no final model and replay buffer")
            return {"problems": segment.problems, "seconds": segment.seconds}
        checkpoint_updates = sorted(point.updates for point in points if CHECKPOINT.fullmatch(point.model.name))
        return {
            "steps": final[0].steps,
            "transitions": final[0].transitions,
            "updates": final[0].updates,
            "most_updates_between_checkpoints": int(np.diff([0, *checkpoint_updates]).max()),
            "seconds": round(segment.seconds, 1),
            "problems": segment.problems,
        }

    def chain(self) -> Resume:
        """Kill and continue until the budget is trained; :return: where the last run ended"""
        start, points = Resume(), [Resume()]
        while True:
            plan = plan_kill(self.args, self.rng, start.steps) if len(self.kills) < self.args.kills else None
            segment = self.run("chain", start, plan)
            points += self.check(segment)
            if segment.problems and plan is None:
                return start
            following = newest(points, self.checker.final_model)
            if plan is None:
                return following
            self.kills.append(self.kill_record(segment, following))
            start = following

    def kill_record(self, segment: Segment, following: Resume) -> dict[str, Any]:
        reached = segment.reached or (segment.start.steps, segment.start.updates)
        record = {
            "signal": f"SIG{segment.signal}",
            "aimed_at_save": segment.aimed_at_save,
            "target_step": segment.target_step,
            "checkpoint_at_target": segment.save_at_target,
            "started_at_step": segment.start.steps,
            "reached_step": reached[0],
            "reached_updates": reached[1],
            "exit_code": segment.returncode,
            "continued_from": following.model.relative_to(self.workdir).as_posix() if following.model else None,
            "continued_at_step": following.steps,
            "steps_trained_again": reached[0] - following.steps,
            "updates_lost": reached[1] - following.updates,
            "seconds": round(segment.seconds, 1),
            "problems": segment.problems,
        }
        return record


def summarize(
    args: argparse.Namespace, soak: Soak, reference: dict[str, Any], final: Resume, seconds: float
) -> dict[str, Any]:
    """The report's numbers and whether the soak passed."""
    repeated = [kill["steps_trained_again"] for kill in soak.kills]
    lost_updates = [kill["updates_lost"] for kill in soak.kills]
    by_signal = {
        f"SIG{name}": sum(kill["signal"] == f"SIG{name}" for kill in soak.kills) for name in dict.fromkeys(args.signals)
    }
    problems = [f"segment {s.index}: {problem}" for s in soak.segments for problem in s.problems]
    over = [kill for kill in soak.kills if kill["steps_trained_again"] > args.save_freq]
    failures = [*problems, *(f"{c.path}: {c.problem}" for c in soak.checker.corrupted)]
    failures += [f"kill {i}: {k['steps_trained_again']} steps trained again" for i, k in enumerate(soak.kills) if k in over]
    if final.steps != reference.get("steps"):
        failures.append(f"the chain ended at step {final.steps}, the reference at {reference.get('steps')}")
    chain = {
        "kills": len(soak.kills),
        "kills_by_signal": by_signal,
        "kills_aimed_at_saves": sum(kill["aimed_at_save"] for kill in soak.kills),
        "saves_cut_by_a_kill": sum(kill["checkpoint_at_target"] in ("model only", "none") for kill in soak.kills),
        "resumes": sum(segment.start.model is not None for segment in soak.segments),
        "files_checked": soak.checker.checked,
        "files_corrupted": len(soak.checker.corrupted),
        "temporary_files_left_by_sigkill": len(soak.leftover_temporaries),
        "steps_trained_again_max": max(repeated, default=0),
        "steps_trained_again_mean": round(float(np.mean(repeated)), 1) if repeated else 0.0,
        "steps_trained_again_total": int(sum(repeated)),
        "updates_lost_max": max(lost_updates, default=0),
        "updates_lost_mean": round(float(np.mean(lost_updates)), 1) if lost_updates else 0.0,
        "final_steps": final.steps,
        "final_transitions": final.transitions,
        "final_updates": final.updates,
        "seconds": round(seconds, 1),
    }
    return {"chain": chain, "failures": failures, "passed": not failures}


def markdown(args: argparse.Namespace, reference: dict[str, Any], chain: dict[str, Any]) -> str:
    kills = ", ".join(f"{name} {count}" for name, count in chain["kills_by_signal"].items())
    rows = [
        ("kills", "0", f"{chain['kills']} ({kills})"),
        (
            "kills timed to hit a checkpoint's save / saves cut short",
            "",
            f"{chain['kills_aimed_at_saves']} / {chain['saves_cut_by_a_kill']}",
        ),
        ("resumes", "0", str(chain["resumes"])),
        ("files checked / corrupted", "", f"{chain['files_checked']} / {chain['files_corrupted']}"),
        ("temporary files left by SIGKILL", "", str(chain["temporary_files_left_by_sigkill"])),
        (
            f"steps trained again per kill, max / mean (checkpoint interval {args.save_freq})",
            "",
            f"{chain['steps_trained_again_max']} / {chain['steps_trained_again_mean']}",
        ),
        ("updates lost per kill, max / mean", "", f"{chain['updates_lost_max']} / {chain['updates_lost_mean']}"),
        ("final step count", str(reference.get("steps")), str(chain["final_steps"])),
        ("final replay buffer (transitions)", str(reference.get("transitions")), str(chain["final_transitions"])),
        ("final updates", str(reference.get("updates")), str(chain["final_updates"])),
        ("wall time (s)", str(reference.get("seconds")), str(chain["seconds"])),
    ]
    lines = ["| | uninterrupted | killed and continued |", "|---|---|---|"]
    return "\n".join([*lines, *(f"| {name} | {ref} | {chained} |" for name, ref, chained in rows)])


def portable(path: Path) -> str:
    """A path for the results file: relative to the repository (or to the current folder) where it is inside one."""
    path = path.resolve()
    for base in (ROOT, Path.cwd()):
        if path.is_relative_to(base):
            return path.relative_to(base).as_posix()
    return path.name


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=list(SOAK_PARAMS), default="tdmpc2")
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--steps", type=int, default=3000, help="env steps of the reference run and of the chain")
    parser.add_argument("--save-freq", type=int, default=250, help="env steps between checkpoints")
    parser.add_argument("--kills", type=int, default=20, help="kills of the chain (fewer if the budget is trained first)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the runs and of the kill moments")
    parser.add_argument(
        "--signals", nargs="+", choices=list(SIGNALS), default=["KILL", "INT"], help="drawn uniformly per kill"
    )
    parser.add_argument("--moment", choices=["uniform", "exponential"], default="uniform")
    parser.add_argument("--mean-steps", type=int, default=None, help="mean env steps from a run's start to its kill")
    parser.add_argument("--aim-at-saves", type=float, default=0.25, help="share of the kills sent as a checkpoint is saved")
    parser.add_argument("--save-window-ms", type=float, default=30.0, help="kills at a save land this soon after its step")
    parser.add_argument("--params", nargs="+", default=None, help="the runs' -params (default: SOAK_PARAMS of the algo)")
    parser.add_argument("--stop-timeout", type=float, default=600.0, help="seconds a run may take to end after its signal")
    parser.add_argument("--log-folder", type=Path, default=None, help="keep the runs there (default: a temporary folder)")
    parser.add_argument("--output", type=Path, default=None, help="default benchmarks/results/fault_soak_<algo>.json")
    args = parser.parse_args(argv)
    if args.mean_steps is None:
        args.mean_steps = args.save_freq
    return args


def soak(args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    """Run the reference and the chain in ``workdir``; :return: the report (without machine and command)"""
    runs = Soak(args, workdir)
    reference = runs.reference()
    began = time.perf_counter()
    final = runs.chain()
    summary = summarize(args, runs, reference, final, time.perf_counter() - began)
    if reference.get("problems"):
        summary["failures"] = [f"reference: {problem}" for problem in reference["problems"]] + summary["failures"]
        summary["passed"] = False
    train = shlex.join(train_command(args, "chain", args.steps, None))
    resume = shlex.join(["python", "-m", "sb3_tdmpc.train", "...", "-n", "<steps left>", "-i", "<newest complete save>"])
    return {
        "settings": {
            key: value for key, value in vars(args).items() if key not in ("log_folder", "output", "params", "stop_timeout")
        }
        | {"params": soak_params(args)},
        "train_command": train,
        "resume_command": resume,
        "reference": reference,
        **summary,
        "kills": runs.kills,
        "corrupted_files": [dataclasses.asdict(check) for check in runs.checker.corrupted],
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from sb3_tdmpc.common.hardware import library_versions, machine_summary

    if args.log_folder is not None:
        args.log_folder.mkdir(parents=True, exist_ok=True)
        report = soak(args, args.log_folder.resolve())
    else:
        with tempfile.TemporaryDirectory(prefix="fault_soak_") as folder:
            report = soak(args, Path(folder))
    output = args.output or RESULTS_DIR / f"fault_soak_{args.algo}.json"
    given = sys.argv[1:] if argv is None else argv
    command = [portable(Path(token)) if Path(token).is_absolute() else token for token in given]
    result = {
        "command": shlex.join(["python", "benchmarks/fault_soak.py", *command]),
        "date": datetime.date.today().isoformat(),
        "machine": machine_summary("cpu"),
        "versions": library_versions(),
        **report,
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2) + "\n")
    print(markdown(args, report["reference"], report["chain"]))
    for failure in report["failures"]:
        print(f"FAILED: {failure}", file=sys.stderr)
    print(f"{'passed' if report['passed'] else 'FAILED'}; results written to {portable(output)}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
