"""
The README runs as written: every Python block and every command of its bash blocks, with the training budgets cut
(fewer steps, seeds and evaluations; nothing else changed, except that a benchmark's bfloat16 runs are left out on a
machine without native bfloat16, which refuses them). Install lines (CI installs the package) and the test command
itself are skipped.

The commands run in independent groups (one test each, so that the test workers share them), each group in order in
its own copy of the repository: the zoo commands of one environment (training runs and the commands that read them:
enjoy, ``compare --plot-only``, the planner and adaptation benchmarks), a benchmark command with the ``--merge``
commands that add seeds to it, and every other command alone.
"""

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from stable_baselines3.common.utils import get_device

from sb3_tdmpc.common.precision import native_bfloat16

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# Python blocks: budget literals -> cut values (each must occur in the README, so the cuts cannot silently go stale).
# (The quick start's evaluation is cut out: 5 episodes of 1000 planned steps of the default model would take minutes.)
PYTHON_CUTS = {
    "1_000_000": "300",
    "range(1000)": "range(5)",
    "eval_freq=10_000": "eval_freq=1_000",
    "learn(20_000)": "learn(300)",
    "learn(4_000)": "learn(60)",
    "learn(3_000)": "learn(60)",
    "total_timesteps=3_000, learning_starts=1000": "total_timesteps=60, learning_starts=30",
}
# Training flags of the zoo-style commands -> cut values (added when missing).
# (One evaluation, at the end: evaluations of 1000-step planned episodes are most of the cut commands' time.)
TRAIN_CUTS = {"-n": "40", "--eval-freq": "40", "--eval-episodes": "1"}
# Added to the end of the -params of tdmpc2 and tdmpc runs (the zoo keeps only the last -params, and in it the last value
# of a setting): a short seed phase, small batches and a small planner, so that evaluations of 500- or 1000-step
# episodes take seconds.
BUDGETS = {
    "tdmpc2": "learning_starts:20 batch_size:32 num_samples:32 num_elites:8 num_pi_trajs:4 iterations:1",
    "tdmpc": "learning_starts:20 batch_size:32 num_samples:32 num_elites:8 iterations:1",
}
# The --algos of compare and benchmarks/learning.py when a command names none.
DEFAULT_ALGOS = ["tdmpc2", "sac"]


def blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S)


def commands() -> list[str]:
    """The commands of the README's bash blocks (continuation lines joined, comments dropped)."""
    lines = []
    for block in blocks("bash"):
        block = block.replace("\\\n", " ")
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def set_flag(tokens: list[str], flag: str, value: str) -> list[str]:
    if flag in tokens:
        index = tokens.index(flag)
        return [*tokens[: index + 1], value, *tokens[index + 2 :]]
    return [*tokens, flag, value]


def with_budget(tokens: list[str], algo: str) -> list[str]:
    """
    Add the algorithm's budget to the end of the command's -params (a zoo train command), so that it overrides the
    command's own values of the same settings (a README command's planner of 256 samples x 3 iterations would
    otherwise make every cut evaluation take seconds per episode).
    """
    if "-params" in tokens:
        start = tokens.index("-params") + 1
        end = next((i for i in range(start, len(tokens)) if tokens[i].startswith("-")), len(tokens))
        return [*tokens[:end], *BUDGETS[algo].split(), *tokens[end:]]
    return [*tokens, "-params", *BUDGETS[algo].split()]


def compared_algos(tokens: list[str]) -> list[str]:
    """The --algos of a compare or learning benchmark command (the --algo of a replication command)."""
    if "--algo" in tokens:
        return [tokens[tokens.index("--algo") + 1]]
    if "--algos" not in tokens:
        return DEFAULT_ALGOS
    following = tokens[tokens.index("--algos") + 1 :]
    return [token for index, token in enumerate(following) if not any(t.startswith("-") for t in following[: index + 1])]


def with_algo_args_budgets(tokens: list[str]) -> list[str]:
    """Add each compared algorithm's budget to its --algo-args (created when missing)."""
    for algo in compared_algos(tokens):
        if algo not in BUDGETS:
            continue
        given = [i for i, token in enumerate(tokens[:-1]) if token == "--algo-args" and tokens[i + 1] == algo]
        if given:
            tokens[given[0] + 2] = shlex.join(with_budget(shlex.split(tokens[given[0] + 2]), algo))
        else:
            tokens += ["--algo-args", algo, f"-params {BUDGETS[algo]}"]
    return tokens


def without_emulated_bfloat16(tokens: list[str]) -> list[str]:
    """
    On a machine without native bfloat16 (where ``precision="bfloat16"`` is refused), a benchmark's ``--precisions``
    without bfloat16 (float32 where it was the only one): the rest of the command (groups, merges) still runs.
    """
    if "--precisions" not in tokens or native_bfloat16(get_device("auto")):
        return tokens
    start = tokens.index("--precisions") + 1
    end = next((i for i in range(start, len(tokens)) if tokens[i].startswith("-")), len(tokens))
    kept = [precision for precision in tokens[start:end] if precision != "bfloat16"] or ["float32"]
    return [*tokens[:start], *kept, *tokens[end:]]


def cut_learning(tokens: list[str], module: str, output: Path) -> list[str]:
    """A compare or learning-benchmark command with a cut budget."""
    tokens = without_emulated_bfloat16(tokens)
    steps_flag = "-n" if module == "sb3_tdmpc.compare" else "--steps"
    for flag, value in {steps_flag: "40", "--seeds": "1", "--eval-freq": "40", "--eval-episodes": "1"}.items():
        tokens = set_flag(tokens, flag, value)
    tokens = with_algo_args_budgets(tokens)
    if module == "sb3_tdmpc.compare":
        return tokens
    if "--merge" in tokens:  # more seeds of the README command before it: merged with its cut results
        tokens = set_flag(tokens, "--merge", str(output / "learning.json"))
        return set_flag(tokens, "--output", str(output / "learning_merged.json"))
    return set_flag(tokens, "--output", str(output / "learning.json"))


def cut_replication(tokens: list[str], output: Path) -> list[str]:
    """A replication command with a cut budget, on one of its tasks."""
    # --steps counts simulator steps for TD-MPC (action repeat 4 on its default tasks): 40 agent steps either way
    algo = compared_algos(tokens)[0] if "--algo" in tokens else "tdmpc"
    cuts = {"--steps": "160" if algo == "tdmpc" else "40", "--seeds": "1", "--eval-freq": "40", "--eval-episodes": "1"}
    for flag, value in cuts.items():
        tokens = set_flag(tokens, flag, value)
    tokens = with_algo_args_budgets(tokens) if "--algo" in tokens else [*tokens, "--algo", algo]
    if "--tasks" in tokens:  # the first task of the command's
        start = tokens.index("--tasks") + 1
        end = next((i for i in range(start, len(tokens)) if tokens[i].startswith("-")), len(tokens))
        tokens = [*tokens[: start + 1], *tokens[end:]]
    else:
        tokens += ["--tasks", "reacher-easy"]
    return set_flag(tokens, "--output", str(output / "replication.json"))


def runs_here(command: str) -> bool:
    """False for the README's install lines, exports and its test command."""
    tokens = shlex.split(command)
    return not (tokens[0] == "export" or tokens[:2] == ["pip", "install"] or tokens[:3] == ["python", "-m", "pytest"])


def module_of(tokens: list[str]) -> str:
    """The module or script a ``python`` command runs."""
    return tokens[2] if tokens[1] == "-m" else tokens[1]


def zoo_env(tokens: list[str]) -> str | None:
    """
    The environment (as the zoo names its run folders) whose zoo runs a command trains or reads, or None for a command
    that writes only its own outputs.
    """
    if tokens[0] != "python":
        return None
    module = module_of(tokens)
    if module == "benchmarks/replication.py" and "--plot-only" in tokens:
        # reads the runs of several tasks: the README's train commands into its log folder (see below)
        return "replication"
    if module == "sb3_tdmpc.train" and tokens[tokens.index("-f") + 1 if "-f" in tokens else 0] == "logs/replication":
        return "replication"
    if module in ("sb3_tdmpc.train", "sb3_tdmpc.enjoy") or (module == "sb3_tdmpc.compare" and "--plot-only" in tokens):
        return tokens[tokens.index("--env") + 1].replace("/", "-")
    if module == "benchmarks/planner_vs_prior.py":
        return Path(tokens[2]).name.rsplit("_", 1)[0]
    if module == "benchmarks/adaptation.py":
        return Path(tokens[tokens.index("--model") + 1]).parent.name.rsplit("_", 1)[0]
    return None


def command_groups() -> dict[str, list[str]]:
    """The README's commands that run here, in independent groups (named for the test ids), each in README order."""
    groups: dict[str, list[str]] = {}
    merged_into = None  # the group of the last benchmark command: a --merge command adds its seeds to that one's results
    for command in filter(runs_here, commands()):
        tokens = shlex.split(command)
        env = zoo_env(tokens)
        if env is not None:
            name = f"zoo-{env}"
        elif "--merge" in tokens:
            assert merged_into is not None, f"README command merges with no benchmark command before it: {command}"
            name = merged_into
        else:
            script = module_of(tokens).split(".")[-1] if tokens[:2] == ["python", "-m"] else Path(tokens[1]).stem
            env_name = tokens[tokens.index("--env") + 1].replace("/", "-") if "--env" in tokens else ""
            name = "-".join(filter(None, [f"{len(groups):02d}", script, env_name]))
            merged_into = name
        groups.setdefault(name, []).append(command)
    return groups


def cut(command: str, output: Path) -> list[str] | None:
    """The command with a cut budget, or None when it is not run here."""
    if not runs_here(command):
        return None
    tokens = shlex.split(command)
    if tokens[0] == "bash" and tokens[1].endswith("device_check.sh"):
        return [*tokens, "--device", "cpu", "--quick"]
    if tokens[0] != "python":
        raise AssertionError(f"README command not covered by the README test: {command}")
    module = module_of(tokens)
    tokens[0] = sys.executable
    if module == "sb3_tdmpc.train":
        for flag, value in TRAIN_CUTS.items():
            tokens = set_flag(tokens, flag, value)
        algo = tokens[tokens.index("--algo") + 1] if "--algo" in tokens else "tdmpc2"
        return with_budget(tokens, algo) if algo in BUDGETS else tokens
    if module == "sb3_tdmpc.enjoy":
        return set_flag(tokens, "-n", "20")
    if module in ("sb3_tdmpc.compare", "benchmarks/learning.py"):
        return cut_learning(tokens, module, output)
    if module == "benchmarks/planner_vs_prior.py":  # on a run of a README command before it
        tokens = set_flag(tokens, "--episodes", "1")
        return set_flag(tokens, "--output", str(output / "planner_vs_prior.json"))
    if module == "benchmarks/adaptation.py":  # on the model of a README zoo command before it
        cuts = {"--steps": "40", "--eval-freq": "20", "--eval-episodes": "1", "--seeds": "1", "--learning-starts": "20"}
        for flag, value in cuts.items():
            tokens = set_flag(tokens, flag, value)
        return set_flag(tokens, "--output", str(output / "adaptation.json"))
    if module == "benchmarks/replication.py":
        return cut_replication(tokens, output)
    if module == "benchmarks/speed.py":
        for flag, value in {"--sizes": "1", "--repeats": "1", "--learn-steps": "1"}.items():
            tokens = set_flag(tokens, flag, value)
        return set_flag(tokens, "--output", str(output / "speed_{device}.json"))
    raise AssertionError(f"README command not covered by the README test: {command}")


@pytest.fixture
def workdir(tmp_path_factory) -> Path:
    """A copy of the repository's tracked files, so that the README's relative paths work and nothing lands in it."""
    copy = tmp_path_factory.mktemp("readme") / "repo"
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in tracked:
        if (ROOT / name).is_file():
            (copy / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, copy / name)
    return copy


def run(args: list[str], cwd: Path, timeout: int = 600) -> None:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(cwd)}
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False)
    assert result.returncode == 0, f"{shlex.join(args)}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"


def test_python_blocks_run(workdir):
    python = blocks("python")
    assert python, "the README has no Python block"
    source = "\n".join(python)
    for literal in PYTHON_CUTS:
        assert literal in source, f"cut {literal!r} no longer in the README: update PYTHON_CUTS"
    for index, block in enumerate(python):
        for literal, replacement in PYTHON_CUTS.items():
            block = block.replace(literal, replacement)
        script = workdir / f"readme_block_{index}.py"
        script.write_text(block)
        run([sys.executable, str(script)], workdir)


def test_every_command_runs_in_one_group():
    listed = commands()
    assert any("sb3_tdmpc.train" in command for command in listed) and "python -m pytest tests -n auto" in listed
    grouped = [command for group in command_groups().values() for command in group]
    assert sorted(grouped) == sorted(filter(runs_here, listed))
    # the zoo commands that read runs are grouped with the commands that trained them
    zoo_groups = {name: group for name, group in command_groups().items() if name.startswith("zoo-")}
    assert "zoo-Pendulum-v1" in zoo_groups and "zoo-mt-dmc-cartpole-v0" in zoo_groups
    for name, group in zoo_groups.items():
        assert "sb3_tdmpc.train" in group[0], f"{name} starts with a command that reads a run: {group[0]}"


@pytest.mark.parametrize("group", list(command_groups()))
def test_commands_run(group, workdir, tmp_path):
    for command in command_groups()[group]:
        run(cut(command, tmp_path), workdir)
