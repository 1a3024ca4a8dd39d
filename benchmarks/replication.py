"""
Replication of the published DMControl results of TD-MPC (its own repository's curves) or TD-MPC2 (the TD-MPC2
repository's), with SAC beside it through the identical zoo pipeline: per task one ``python -m sb3_tdmpc.compare``
command (printed before it runs), then a table of our mean against the authors' seeds at every published evaluation
point up to the budget, and the interquartile mean (IQM) over tasks and seeds of the score / 1000 with a 95%
stratified bootstrap confidence interval (seeds resampled within each task), as RL papers now report.

    # TD-MPC at its official protocol (tdmpc.yml: action repeat 4 on both tasks, 5000 seed steps, updates after each
    # episode, 10 eval episodes every 20k environment steps); SAC at the same action repeat and evaluation
    python benchmarks/replication.py --algo tdmpc --tasks reacher-easy cup-catch --seeds 3 --steps 40000 --jobs 2
    # TD-MPC2 at its defaults to 100k steps as its paper counts them (agent steps at action repeat 2)
    python benchmarks/replication.py --algo tdmpc2 --seeds 3 --steps 100000 --jobs 3

``--steps`` counts what the published curves count: simulator steps for TD-MPC (agent steps x action repeat), agent
steps at action repeat 2 for TD-MPC2. TD-MPC trains one episode past it: the official loop evaluates after the updates
of the training episode that begins at the evaluation step. ``--plot-only`` reports the latest ``--seeds`` runs of
each task already in the log folder. Writes ``benchmarks/results/replication_<algo>.json`` (``--output``) with the
machine, the versions and the commands, and the seed of each run.

``--merge FILE`` keeps the runs of an earlier report (a results file this script wrote) whose run folders are not in
the log folder: their evaluations, stored in the file, join the runs found on disk (a recorded run of the same folder
or seed as one on disk is left out), and the report names the date and machine they came from. Seeds trained on
different machines or days are reported together that way:

    python benchmarks/replication.py --algo tdmpc --seeds 3 --plot-only \\
        --merge benchmarks/results/replication_tdmpc.json
"""

import argparse
import datetime
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml
from huggingface_sb3 import EnvironmentName
from scipy import stats

from sb3_tdmpc import compare
from sb3_tdmpc.common.hardware import library_versions, machine_summary
from sb3_tdmpc.envs import dmc_id
from sb3_tdmpc.envs.dmc import PAPER_ACTION_REPEAT
from sb3_tdmpc.run_folders import run_command, saved_yaml
from sb3_tdmpc.zoo import HYPERPARAMS_DIR

RESULTS_DIR = Path(__file__).parent / "results"
# The published curves of each algorithm, and the tasks and budget of the replication by default.
PAPER_CURVES = {"tdmpc": "tdmpc_official", "tdmpc2": "tdmpc2"}
DEFAULT_TASKS = {"tdmpc": ["reacher-easy", "cup-catch"], "tdmpc2": ["reacher-easy", "cup-catch", "walker-walk"]}
DEFAULT_STEPS = {"tdmpc": 40_000, "tdmpc2": 100_000}
# Evaluation (agent steps between evaluations, episodes) where the algo's yml entry sets none: the official TD-MPC2
# code's eval_freq and eval_episodes (tdmpc2/config.yaml).
OFFICIAL_EVALUATION = {"tdmpc2": (50_000, 10)}
# Simulator steps of a DMControl episode (the suite's time limit).
DMC_SIMULATOR_STEPS = 1000
# DMControl returns are in [0, 1000]: the aggregate is over score / 1000.
MAX_RETURN = 1000.0
CONFIDENCE = 0.95
BOOTSTRAP_SAMPLES = 2000


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=list(PAPER_CURVES), default="tdmpc")
    parser.add_argument(
        "--tasks", nargs="+", help="paper task names (default: tdmpc reacher-easy cup-catch; tdmpc2 + walker-walk)"
    )
    parser.add_argument("--baselines", nargs="*", default=["sac"], help="zoo algorithms trained beside it (default: sac)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument(
        "--steps", type=int, help="budget in the published curves' steps (default: tdmpc 40000, tdmpc2 100000)"
    )
    parser.add_argument("--eval-freq", type=int, help="agent steps between evaluations (default: the algo's yml entry)")
    parser.add_argument("--eval-episodes", type=int, help="episodes per evaluation (default: the algo's yml entry)")
    parser.add_argument(
        "--jobs", type=int, default=2, help="runs trained in parallel on this machine (not with --ray-address)"
    )
    parser.add_argument("-f", "--log-folder", default="logs/replication")
    parser.add_argument("--train-args", default="", help='extra train flags of every run, e.g. "--device cuda"')
    compare.add_algo_args_argument(parser)
    compare.add_ray_arguments(parser)
    parser.add_argument("--plot-only", action="store_true", help="do not train: report the latest --seeds runs in -f")
    parser.add_argument("--output", type=Path, help="JSON file (default benchmarks/results/replication_<algo>.json)")
    parser.add_argument(
        "--merge",
        type=Path,
        metavar="FILE",
        help="an earlier report of this script: its runs that are not in -f are kept (their stored evaluations)",
    )
    args = parser.parse_args(argv)
    compare.check_ray_settings(parser, args)
    if args.ray_address is not None and args.plot_only:
        parser.error("--ray-address trains the runs; --plot-only trains nothing")
    args.tasks = args.tasks or DEFAULT_TASKS[args.algo]
    args.steps = args.steps or DEFAULT_STEPS[args.algo]
    if args.merge is not None:
        if not args.merge.is_file():
            parser.error(f"--merge {args.merge}: no such file (a results file written by benchmarks/replication.py)")
        recorded = json.loads(args.merge.read_text())
        if recorded.get("algo") != args.algo or "tasks" not in recorded:
            parser.error(
                f"--merge {args.merge}: not a replication report of --algo {args.algo} (its algo is {recorded.get('algo')!r})"
            )
        args.recorded = recorded
    return args


def task_protocol(algo: str, task: str) -> dict[str, int]:
    """
    :param algo: ``"tdmpc"`` or ``"tdmpc2"``
    :param task: paper task name
    :return: the action repeat, eval_freq and eval_episodes of the task's entry in the algo's yml (the official
        code's evaluation where the entry sets none, ``OFFICIAL_EVALUATION``)
    """
    entry = yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text())[dmc_id(task)]
    action_repeat = (entry.get("env_kwargs") or {}).get("action_repeat", PAPER_ACTION_REPEAT)
    eval_freq, eval_episodes = OFFICIAL_EVALUATION.get(algo, (None, None))
    return {
        "action_repeat": int(action_repeat),
        "eval_freq": int(entry.get("eval_freq", eval_freq)),
        "eval_episodes": int(entry.get("eval_episodes", eval_episodes)),
    }


def compare_argv(args: argparse.Namespace, task: str) -> list[str]:
    """
    :return: the ``python -m sb3_tdmpc.compare`` arguments of one task: the algorithm and its baselines, at the algo's
        action repeat and evaluation, for the budget in agent steps
    """
    protocol = task_protocol(args.algo, task)
    repeat = protocol["action_repeat"]
    agent_steps = args.steps
    if args.algo == "tdmpc":
        # The official loop evaluates after the updates of the training episode that begins at the evaluation step (as
        # EvalAfterUpdatesCallback does): the evaluation at the budget needs that episode, one more than the budget.
        agent_steps = args.steps // repeat + DMC_SIMULATOR_STEPS // repeat
    argv = ["--algos", args.algo, *args.baselines, "--env", dmc_id(task), "--seeds", str(args.seeds)]
    argv += ["--first-seed", str(args.first_seed), "-n", str(agent_steps), "-f", args.log_folder]
    argv += compare.ray_argv(args) or ["--jobs", str(args.jobs)]
    argv += ["--eval-freq", str(args.eval_freq or protocol["eval_freq"])]
    argv += ["--eval-episodes", str(args.eval_episodes or protocol["eval_episodes"]), "--verbose", "0"]
    argv += ["--paper-algos", PAPER_CURVES[args.algo], *args.baselines]
    argv += ["--steps", "env" if args.algo == "tdmpc" else "agent"]
    if args.train_args:
        argv += ["--train-args", args.train_args]
    algo_args = dict(args.algo_args)
    for baseline in args.baselines:
        if repeat != PAPER_ACTION_REPEAT:  # the baselines' yml entries use the dmc/ ids' action repeat 2
            algo_args[baseline] = f"--env-kwargs action_repeat:{repeat} {algo_args.get(baseline, '')}".strip()
    for algo, extra in algo_args.items():
        argv += ["--algo-args", algo, extra]
    argv += ["-o", str(Path(args.log_folder) / "compare" / task)]
    if args.plot_only:
        argv.append("--plot-only")
    return argv


def iqm(scores: np.ndarray) -> float:
    """:return: the interquartile mean (the mean of the middle 50 %) of the scores"""
    return float(stats.trim_mean(np.ravel(scores), 0.25))


def stratified_bootstrap_ci(per_task: list[np.ndarray], seed: int = 0) -> tuple[float, float]:
    """
    :param per_task: each task's scores over seeds
    :param seed: seed of the resampling
    :return: the 95% percentile interval of the IQM when each task's seeds are resampled with replacement
    """
    rng = np.random.default_rng(seed)
    samples = [
        iqm(np.concatenate([scores[rng.integers(len(scores), size=len(scores))] for scores in per_task]))
        for _ in range(BOOTSTRAP_SAMPLES)
    ]
    lower, upper = np.quantile(samples, [(1 - CONFIDENCE) / 2, (1 + CONFIDENCE) / 2])
    return float(lower), float(upper)


def values_at_published_steps(curves: compare.Curves, steps: list[int], episode_steps: float) -> np.ndarray:
    """
    Each run's score at the published evaluation points: the evaluation at the point or within one episode after it
    (the official code evaluates after the training episode that begins at the point, so an evaluation run after
    that episode's updates matches it), else linearly interpolated between evaluations (NaN outside them).

    :param curves: our runs
    :param steps: the published evaluation points
    :param episode_steps: the length of an episode on the axis of ``steps``
    :return: shape (n_runs, len(steps))
    """
    values = compare.values_at(curves, np.array(steps, dtype=float)) if steps else np.empty((len(curves.scores), 0))
    for index, step in enumerate(steps):
        near = np.flatnonzero((curves.timesteps >= step) & (curves.timesteps <= step + episode_steps))
        if near.size:
            values[:, index] = curves.scores[:, near[0]]
    return values


def json_values(values: np.ndarray) -> list:
    """:return: ``values`` as nested lists, None where NaN (a point a run has not reached), as strict JSON holds it"""
    return [json_values(row) for row in values] if values.ndim > 1 else [None if np.isnan(v) else float(v) for v in values]


def published_steps(paper: compare.Curves, budget: int) -> list[int]:
    """:return: the published evaluation points after step 0 and up to ``budget``"""
    return [int(step) for step in paper.timesteps if 0 < step <= budget]


def run_seed(path: Path) -> int | None:
    """:return: the seed a zoo run trained with (its ``args.yml``), None if it recorded none"""
    seed = saved_yaml(path, "args.yml").get("seed")
    return seed if isinstance(seed, int) else None


def recorded_runs(recorded: dict | None, task: str, algo: str, names: list[str], seeds: list[int | None]) -> dict:
    """
    :param recorded: an earlier report of this script (``--merge``), or None
    :param names: the portable names of the runs of ``algo`` found on disk
    :param seeds: their seeds
    :return: the runs of ``algo`` on ``task`` in ``recorded`` that are not on disk (neither the same folder nor the
        same seed): ``runs``, ``seeds``, ``action_repeats``, ``origins`` (each run's date, machine, versions and
        report command, and the command that trained it where the run saved one) and their ``curves`` (empty lists
        if there are none)
    """
    kept: dict = {"runs": [], "seeds": [], "action_repeats": [], "origins": [], "rows": []}
    report = (recorded or {}).get("tasks", {}).get(task)
    if not report or algo not in report.get("ours", {}):
        return {**kept, "curves": None}
    ours = report["ours"][algo]
    count = len(ours["per_seed"])
    run_names = report["runs"][algo]
    run_seeds = report.get("seeds", {}).get(algo, [None] * count)
    origins = report.get("origins", {}).get(algo, [origin(recorded)] * count)
    for index in range(count):
        if run_names[index] in names or (run_seeds[index] is not None and run_seeds[index] in seeds):
            continue
        kept["runs"].append(run_names[index])
        kept["seeds"].append(run_seeds[index])
        kept["action_repeats"].append(report["action_repeats"][algo][index])
        kept["origins"].append(origins[index])
        kept["rows"].append([np.nan if value is None else value for value in ours["per_seed"][index]])
    rows = kept.pop("rows")
    scores = np.array(rows, dtype=float).reshape(len(rows), len(ours["steps"]))
    curves = compare.Curves(algo, np.array(ours["steps"], dtype=np.int64), scores) if rows else None
    return {**kept, "curves": curves}


def merge_curves(label: str, parts: list[compare.Curves]) -> compare.Curves:
    """:return: the runs of every part on the union of their evaluation steps (NaN where a run has no evaluation)"""
    steps = np.unique(np.concatenate([part.timesteps for part in parts]))
    table = np.full((sum(len(part.scores) for part in parts), len(steps)), np.nan)
    row = 0
    for part in parts:
        table[row : row + len(part.scores), np.searchsorted(steps, part.timesteps)] = part.scores
        row += len(part.scores)
    return compare.Curves(label, steps, table)


def origin(record: dict) -> dict:
    """:return: where a report's runs were read: its date, machine, versions and command"""
    return {key: record.get(key) for key in ("date", "machine", "versions", "command")}


def task_report(
    args: argparse.Namespace, task: str, runs: dict[str, list[Path]], here: dict, recorded: dict | None = None
) -> dict:
    """
    :param runs: per algorithm the run folders found on disk (possibly none where ``recorded`` has runs)
    :param here: the ``origin`` of the runs found on disk (this report)
    :param recorded: an earlier report whose runs not on disk are kept (``--merge``)
    :return: per algorithm the per-seed scores at the published evaluation points (interpolated between our
        evaluations, which fall on them when eval_freq divides them), the authors' per-seed scores, and whether our
        mean lies within the authors' seeds at each point
    """
    namespace = compare.parse_args(compare_argv(args, task))
    paper_dir = compare.paper_results_dir(namespace)
    assert paper_dir is not None, "the published curves are shipped with the package"
    log_folder = Path(args.log_folder)
    report: dict = {"paper": {}, "ours": {}, "runs": {}, "seeds": {}, "origins": {}}
    action_repeats, kept = {}, {}
    for algo, paths in runs.items():
        names = [compare.portable_path(path, log_folder) for path in paths]
        seeds = [run_seed(path) for path in paths]
        kept[algo] = recorded_runs(recorded, task, algo, names, seeds)
        action_repeats[algo] = [compare.run_action_repeat(path, namespace.env) for path in paths] + kept[algo][
            "action_repeats"
        ]
        report["runs"][algo] = names + kept[algo]["runs"]
        report["seeds"][algo] = seeds + kept[algo]["seeds"]
        trained_by = [run_command(path) for path in paths]
        report["origins"][algo] = [{**here, "train_command": command} for command in trained_by] + kept[algo]["origins"]
        if not report["runs"][algo]:
            raise FileNotFoundError(f"No {algo} run for {task}: none in {log_folder / algo}, none recorded")
    axis = compare.step_axis(namespace, task, action_repeats, [PAPER_CURVES[args.algo]])
    if recorded is not None and recorded["tasks"].get(task, {}).get("step_unit", axis.unit) != axis.unit:
        raise ValueError(
            f"--merge: the recorded {task} steps count {recorded['tasks'][task]['step_unit']} steps, ours {axis.unit}"
        )
    for algo, paths in runs.items():
        parts = []
        if paths:
            scales = [axis.run_scale(repeat) for repeat in action_repeats[algo][: len(paths)]]
            parts.append(compare.load_curves(algo, paths, "reward", scales, pad=True))
        if kept[algo]["curves"] is not None:
            parts.append(kept[algo]["curves"])
        curves = merge_curves(algo, parts)
        report["ours"][algo] = {"steps": curves.timesteps.tolist(), "per_seed": json_values(curves.scores)}
    for paper_algo in dict.fromkeys([PAPER_CURVES[args.algo], *args.baselines]):
        paper = compare.load_paper_curves(paper_dir, paper_algo, task, "reward", axis.paper_scale(paper_algo))
        if paper is not None:
            report["paper"][paper_algo] = {"steps": paper.timesteps.tolist(), "per_seed": paper.scores.T.tolist()}
    main_paper = compare.load_paper_curves(
        paper_dir, PAPER_CURVES[args.algo], task, "reward", axis.paper_scale(PAPER_CURVES[args.algo])
    )
    assert main_paper is not None, f"no published {args.algo} curve for {task}"
    steps = published_steps(main_paper, args.steps)
    report["steps"], report["step_unit"] = steps, axis.unit
    report["action_repeats"] = action_repeats
    within = {}
    authors = compare.values_at(main_paper, np.array(steps, dtype=float)) if steps else np.empty((0, 0))
    report["authors_at_published_steps"] = authors.tolist()
    for algo in runs:
        per_seed = np.array(report["ours"][algo]["per_seed"], dtype=float)
        curves = compare.Curves(algo, np.array(report["ours"][algo]["steps"]), per_seed)
        repeat = max(action_repeats[algo])
        episode_steps = DMC_SIMULATOR_STEPS / repeat * axis.run_scale(repeat)
        ours = values_at_published_steps(curves, steps, episode_steps)
        report["ours"][algo]["at_published_steps"] = json_values(ours)
        if algo == args.algo:
            # the mean over the runs that reached the point; None where none has
            within[algo] = [
                None if np.isnan(column).all() else bool(authors[:, i].min() <= np.nanmean(column) <= authors[:, i].max())
                for i, column in enumerate(ours.T)
            ]
    report["mean_within_authors_seeds"] = within
    return report


def aggregate(reports: dict[str, dict], sources: list[str]) -> dict:
    """
    :param reports: the task reports
    :param sources: ``"ours:<algo>"`` or ``"paper"`` (the authors' curves of the replicated algorithm)
    :return: per published step (those of every task), per source: the IQM of score / 1000 over tasks and seeds and
        its stratified bootstrap interval
    """
    common = sorted(set.intersection(*(set(report["steps"]) for report in reports.values()))) if reports else []
    result: dict = {}
    for step in common:
        result[str(step)] = {}
        for source in sources:
            per_task = []
            for report in reports.values():
                index = report["steps"].index(step)
                if source == "paper":
                    values = np.array(report["authors_at_published_steps"])[:, index]
                else:
                    values = np.array(report["ours"][source.split(":", 1)[1]]["at_published_steps"], dtype=float)[:, index]
                per_task.append(values[~np.isnan(values)] / MAX_RETURN)
            if any(values.size == 0 for values in per_task):
                result[str(step)][source] = None  # a task where no run reached the step
                continue
            lower, upper = stratified_bootstrap_ci(per_task)
            result[str(step)][source] = {"iqm": iqm(np.concatenate(per_task)), "ci": [lower, upper]}
    return result


def print_tables(args: argparse.Namespace, reports: dict[str, dict], aggregated: dict) -> None:
    """Print, per task and published step, our mean [min, max] over seeds beside the authors', then the aggregate."""
    unit = "simulator steps" if args.algo == "tdmpc" else "agent steps (action repeat 2)"
    algos = [args.algo, *args.baselines]
    print(f"\nEval return at the published evaluation points ({unit}): mean [min, max] over seeds")
    print("| task | step | " + " | ".join(algos) + f" | {PAPER_CURVES[args.algo]} (paper) | within the authors' seeds |")
    print("|---" * (len(algos) + 4) + "|")
    for task, report in reports.items():
        authors = np.array(report["authors_at_published_steps"])
        for index, step in enumerate(report["steps"]):
            cells = []
            for algo in algos:
                values = np.array(report["ours"][algo]["at_published_steps"], dtype=float)[:, index]
                values = values[~np.isnan(values)]
                cells.append(
                    f"{values.mean():.0f} [{values.min():.0f}, {values.max():.0f}] (n={len(values)})"
                    if values.size
                    else "not reached"
                )
            paper = authors[:, index]
            within = {True: "yes", False: "no", None: "not reached"}[report["mean_within_authors_seeds"][args.algo][index]]
            paper_cell = f"{paper.mean():.0f} [{paper.min():.0f}, {paper.max():.0f}] (n={len(paper)})"
            print(f"| {task} | {step:,} | " + " | ".join(cells) + f" | {paper_cell} | {within} |")
        if not report["steps"]:
            print(f"| {task} | (no published evaluation point within {args.steps:,} steps) |")
    if aggregated:
        print(f"\nIQM of score / 1000 over {len(reports)} tasks x seeds [{CONFIDENCE:.0%} stratified bootstrap interval]")
        sources = list(next(iter(aggregated.values())))
        print("| step | " + " | ".join(sources) + " |")
        print("|---" * (len(sources) + 1) + "|")
        for step, values in aggregated.items():
            print(f"| {int(step):,} | " + " | ".join(iqm_cell(value) for value in values.values()) + " |")


def iqm_cell(value: dict | None) -> str:
    """:return: the IQM [interval] of one source at one step, "not reached" where a task has no run that reached it"""
    return "not reached" if value is None else f"{value['iqm']:.3f} [{value['ci'][0]:.3f}, {value['ci'][1]:.3f}]"


def disk_runs(namespace: argparse.Namespace, allow_none: bool) -> dict[str, list[Path]]:
    """
    :param namespace: the task's ``compare`` arguments
    :param allow_none: an algorithm may have no run on disk (its runs come from ``--merge``)
    :return: per algorithm its latest ``--seeds`` runs with evaluations in the log folder
    """
    runs = {}
    for algo in namespace.algos:
        try:
            runs.update(
                compare.latest_runs(argparse.Namespace(**{**vars(namespace), "algos": [algo]}), EnvironmentName(namespace.env))
            )
        except FileNotFoundError:
            if not allow_none:
                raise
            runs[algo] = []
    return runs


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    recorded = getattr(args, "recorded", None)
    command_line = shlex.join(["python", "benchmarks/replication.py", *(sys.argv[1:] if argv is None else argv)])
    here = {
        "date": datetime.date.today().isoformat(),
        "machine": machine_summary(),
        "versions": library_versions(),
        "command": command_line,
    }
    commands, reports = {}, {}
    for task in args.tasks:
        task_argv = compare_argv(args, task)
        command = [sys.executable, "-m", "sb3_tdmpc.compare", *task_argv]
        commands[task] = shlex.join(["python", "-m", "sb3_tdmpc.compare", *task_argv])
        print(f"=== {task}: {commands[task]}", flush=True)
        if not (args.plot_only and recorded is not None):  # compare's own plot would leave the recorded runs out
            subprocess.run(command, check=True)
        namespace = compare.parse_args(task_argv)
        reports[task] = task_report(args, task, disk_runs(namespace, allow_none=recorded is not None), here, recorded)
    sources = [f"ours:{algo}" for algo in [args.algo, *args.baselines]] + ["paper"]
    aggregated = aggregate(reports, sources)
    print_tables(args, reports, aggregated)

    output = args.output or RESULTS_DIR / f"replication_{args.algo}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "command": command_line,
        "compare_commands": commands,
        "date": here["date"],
        "machine": here["machine"],
        "versions": here["versions"],
        "algo": args.algo,
        "baselines": args.baselines,
        "budget_steps": args.steps,
        "tasks": reports,
        "aggregate": aggregated,
    }
    output.write_text(json.dumps(result, indent=2))
    print(f"results written to {output}")


if __name__ == "__main__":
    main()
