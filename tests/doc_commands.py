"""
The code of the README and of the manual as the tests run it: the Python blocks and the commands of the bash blocks of
``README.md`` (Markdown) and of the manual's pages (``docs/**/*.rst``, in the order of their toctrees), and each
command with its training budget cut (fewer steps, seeds and evaluations, a small planner; nothing else changed,
except that a benchmark's bfloat16 runs are left out on a machine without native bfloat16, which refuses them).
Install lines, exports, the test command itself and the manual's build command (which ``tests/test_docs.py`` runs)
are not run here.

The commands of all documents run in independent groups, each group in order in its own copy of the repository: the
zoo commands of one environment (training runs and the commands that read them: enjoy, export, ``compare
--plot-only``, the planner and adaptation benchmarks), a benchmark command with the ``--merge`` commands that add
seeds to it, and every other command alone. A command that several documents show runs once.
"""

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from stable_baselines3.common.utils import get_device

from sb3_tdmpc.common.precision import native_bfloat16

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"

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


def markdown_blocks(text: str, language: str) -> list[str]:
    """The fenced blocks of a language in Markdown text."""
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.S)


def rst_blocks(text: str, language: str) -> list[str]:
    """The ``.. code-block:: <language>`` blocks of reStructuredText, dedented."""
    found = []
    lines = text.splitlines()
    for index, line in enumerate(lines):
        match = re.fullmatch(rf"(\s*)\.\. code-block:: {language}\s*", line)
        if match is None:
            continue
        indent = len(match.group(1))
        body = []
        for following in lines[index + 1 :]:
            if following.strip() and len(following) - len(following.lstrip()) <= indent:
                break
            body.append(following)
        content = [line for line in body if not re.fullmatch(r"\s*:[\w-]+:.*", line)]  # the directive's options
        width = min(len(line) - len(line.lstrip()) for line in content if line.strip())
        found.append("\n".join(line[width:] for line in content).strip("\n") + "\n")
    return found


def manual_pages() -> list[Path]:
    """The manual's pages in the order of its toctrees, from ``docs/index.rst`` on."""
    pages: list[Path] = []

    def visit(page: Path) -> None:
        pages.append(page)
        lines = page.read_text().splitlines()
        for index, line in enumerate(lines):
            if line.strip() != ".. toctree::":
                continue
            for entry in lines[index + 1 :]:
                if entry.strip() and not entry.startswith("   "):
                    break
                name = entry.strip()
                if name and not name.startswith(":"):
                    visit(page.parent / f"{name}.rst")

    visit(DOCS / "index.rst")
    return pages


def blocks(path: Path, language: str) -> list[str]:
    """The blocks of a language in the README or a page of the manual."""
    text = path.read_text()
    return markdown_blocks(text, language) if path.suffix == ".md" else rst_blocks(text, language)


def commands(path: Path) -> list[str]:
    """The commands of a document's bash blocks (continuation lines joined, comments dropped)."""
    lines = []
    for block in blocks(path, "bash"):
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
    command's own values of the same settings (a planner of 256 samples x 3 iterations would otherwise make every cut
    evaluation take seconds per episode).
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
    if "--merge" in tokens:  # more seeds of the benchmark command before it: merged with its cut results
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
    """False for install lines, exports, the test command and the manual's build command (tests/test_docs.py runs it)."""
    tokens = shlex.split(command)
    return not (
        tokens[0] in ("export", "sphinx-build") or tokens[:2] == ["pip", "install"] or tokens[:3] == ["python", "-m", "pytest"]
    )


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
        # reads the runs of several tasks: the train commands into its log folder (see below)
        return "replication"
    if module == "sb3_tdmpc.train" and tokens[tokens.index("-f") + 1 if "-f" in tokens else 0] == "logs/replication":
        return "replication"
    zoo_commands = ("sb3_tdmpc.train", "sb3_tdmpc.enjoy", "sb3_tdmpc.export")
    if module in zoo_commands or (module == "sb3_tdmpc.compare" and "--plot-only" in tokens):
        return tokens[tokens.index("--env") + 1].replace("/", "-")
    if module == "benchmarks/planner_vs_prior.py":
        return Path(tokens[2]).name.rsplit("_", 1)[0]
    if module == "benchmarks/adaptation.py":
        return Path(tokens[tokens.index("--model") + 1]).parent.name.rsplit("_", 1)[0]
    return None


def documents() -> list[Path]:
    """The README, then the manual's pages."""
    return [README, *manual_pages()]


def command_groups() -> dict[str, list[tuple[Path, str]]]:
    """
    The commands of all documents that run here, each once, in independent groups (named for the test ids), each in
    document order, with the first document that shows each command.
    """
    groups: dict[str, list[tuple[Path, str]]] = {}
    seen = set()
    merged_into = None  # the group of the last benchmark command: a --merge command adds its seeds to that one's results
    for path in documents():
        for command in filter(runs_here, commands(path)):
            if command in seen:
                continue
            seen.add(command)
            tokens = shlex.split(command)
            env = zoo_env(tokens)
            if env is not None:
                name = f"zoo-{env}"
            elif "--merge" in tokens:
                assert merged_into is not None, f"{path.name}: a command merges with no benchmark command before it: {command}"
                name = merged_into
            else:
                script = module_of(tokens).split(".")[-1] if tokens[:2] == ["python", "-m"] else Path(tokens[1]).stem
                env_name = tokens[tokens.index("--env") + 1].replace("/", "-") if "--env" in tokens else ""
                name = "-".join(filter(None, [f"{len(groups):02d}", script, env_name]))
                merged_into = name
            groups.setdefault(name, []).append((path, command))
    return groups


def cut(command: str, output: Path) -> list[str] | None:
    """The command with a cut budget, or None when it is not run here."""
    if not runs_here(command):
        return None
    tokens = shlex.split(command)
    if tokens[0] == "bash" and tokens[1].endswith("device_check.sh"):
        return [*tokens, "--device", "cpu", "--quick"]
    if tokens[0] != "python":
        raise AssertionError(f"command not covered by the cuts of tests/doc_commands.py: {command}")
    module = module_of(tokens)
    tokens[0] = sys.executable
    if module == "sb3_tdmpc.train":
        for flag, value in TRAIN_CUTS.items():
            tokens = set_flag(tokens, flag, value)
        algo = tokens[tokens.index("--algo") + 1] if "--algo" in tokens else "tdmpc2"
        return with_budget(tokens, algo) if algo in BUDGETS else tokens
    if module == "sb3_tdmpc.enjoy":
        return set_flag(tokens, "-n", "20")
    if module in ("sb3_tdmpc.export", "benchmarks/results_pages.py"):  # cheap: as written
        return tokens
    if module in ("sb3_tdmpc.compare", "benchmarks/learning.py"):
        return cut_learning(tokens, module, output)
    if module == "benchmarks/planner_vs_prior.py":  # on a run of a zoo command before it
        tokens = set_flag(tokens, "--episodes", "1")
        return set_flag(tokens, "--output", str(output / "planner_vs_prior.json"))
    if module == "benchmarks/adaptation.py":  # on the model of a zoo command before it
        cuts = {"--steps": "40", "--eval-freq": "20", "--eval-episodes": "1", "--seeds": "1", "--learning-starts": "20"}
        for flag, value in cuts.items():
            tokens = set_flag(tokens, flag, value)
        return set_flag(tokens, "--output", str(output / "adaptation.json"))
    if module in ("benchmarks/replication.py", "benchmarks/mutation.py"):
        return (cut_replication if module == "benchmarks/replication.py" else cut_mutation)(tokens, output)
    if module == "benchmarks/speed.py":
        for flag, value in {"--sizes": "1", "--repeats": "1", "--learn-steps": "1"}.items():
            tokens = set_flag(tokens, flag, value)
        return set_flag(tokens, "--output", str(output / "speed_{device}.json"))
    raise AssertionError(f"command not covered by the cuts of tests/doc_commands.py: {command}")


def cut_mutation(tokens: list[str], output: Path) -> list[str]:
    """benchmarks/mutation.py: one mutant of symlog, against one test."""
    cuts = {
        "--modules": "sb3_tdmpc.common.distributional",
        "--only-lines": "14",
        "--test-files": "tests/test_math.py::test_symlog_symexp_inverse",
    }
    if "--add-tests" in tokens:  # the tests written since: the same one, traced again
        cuts["--add-tests"] = cuts["--test-files"]
    for flag, value in cuts.items():
        tokens = set_flag(tokens, flag, value)
    return set_flag(tokens, "--output", str(output / "mutation.json"))


def cut_python(block: str, cuts: dict[str, str]) -> str:
    """A Python block with its budget literals replaced."""
    for literal, replacement in cuts.items():
        block = block.replace(literal, replacement)
    return block


def repository_copy(folder: Path) -> Path:
    """
    A copy of the repository's files (tracked, and new ones that git does not ignore; links as links), so that
    relative paths work and nothing lands in the repository.
    """
    copy = folder / "repo"
    listing = ["git", "ls-files", "--cached", "--others", "--exclude-standard"]
    for name in subprocess.run(listing, cwd=ROOT, capture_output=True, text=True, check=True).stdout.split():
        source, target = ROOT / name, copy / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if source.is_symlink():
            target.symlink_to(os.readlink(source))
        elif source.is_file():
            shutil.copy2(source, target)
    return copy


def run(args: list[str], cwd: Path, timeout: int = 600) -> None:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(cwd)}
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False)
    assert result.returncode == 0, f"{shlex.join(args)}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"


def run_group(name: str, folder: Path, output: Path) -> None:
    """Run a group of commands in order, in a copy of the repository."""
    workdir = repository_copy(folder)
    for _, command in command_groups()[name]:
        run(cut(command, output), workdir)
