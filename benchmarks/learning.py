"""
Learning benchmark: TDMPC2 (default settings, the zoo file's entry), SB3's SAC (RL-Zoo hyperparameters) and any
other zoo algorithm (``--algos tdmpc tdmpc2 sac``) through the identical zoo pipeline of ``python -m sb3_tdmpc.compare``
(same seeds, evaluation and wrappers). Prints the mean evaluation return over seeds at every evaluation and writes the
curves to JSON, next to compare's PNG and table.

    python benchmarks/learning.py --env Pendulum-v1 --seeds 3 --steps 3000 --eval-freq 1000 --jobs 2

With ``--precisions float32 bfloat16``, TDMPC2 is trained once per precision (``-params precision:...``, each into
``<log-folder>/<precision>``) and the table has one column per precision; the other algorithms are trained once.

    python benchmarks/learning.py --algos tdmpc2 --precisions float32 bfloat16 --steps 4000 --eval-episodes 10

The precisions train side by side (sharing ``--jobs``). More seeds can be added later, by another invocation with the
same settings: ``--first-seed 1 --seeds 2 --merge <earlier results>.json`` trains seeds 1 and 2 and reports them
together with the earlier file's runs (the settings, evaluation steps and labels must match; seeds must not repeat).
``--merge`` and ``--output`` may name the same file, which then holds every seed. A merged file keeps, beside the
curves of all runs, the record of each invocation that trained some of them (command, date, machine, training times,
run folders) under ``merged_parts``, oldest first, so that runs made on different machines stay told apart.
"""

import argparse
import datetime
import json
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from huggingface_sb3 import EnvironmentName
from rl_zoo3.utils import get_latest_run_id

from sb3_tdmpc import compare
from sb3_tdmpc.common.hardware import machine_summary
from sb3_tdmpc.common.precision import PRECISIONS

RESULTS_DIR = Path(__file__).parent / "results"


def training_time_s(run_dir: Path) -> float:
    """
    Seconds from the start of a zoo run to its last finished training episode (``t`` column of the monitor file);
    NaN when no episode finished (a budget shorter than one episode).
    """
    monitor = next(run_dir.glob("*monitor.csv"))
    times = np.loadtxt(monitor, delimiter=",", skiprows=2, usecols=2, ndmin=1)
    return float(times[-1]) if times.size else float("nan")


def with_precision(train_args: str, precision: str) -> str:
    """
    ``train_args`` with ``precision`` added to its ``-params`` (the zoo keeps only the last ``-params`` of a command).

    :param train_args: extra train flags of tdmpc2, e.g. ``-params policy_kwargs:dict(model_size=1)``
    :param precision: "float32", "bfloat16" or "auto"
    :return: the flags with ``precision:'<precision>'``
    """
    tokens = shlex.split(train_args)
    value = f"precision:{precision!r}"
    if "-params" in tokens:
        tokens.insert(tokens.index("-params") + 1, value)
    else:
        tokens += ["-params", value]
    return shlex.join(tokens)


# Settings that must agree for runs of two invocations to be one experiment (the precisions may differ: each is a label).
MERGE_KEYS = ("env", "algos", "steps", "eval_freq", "eval_episodes", "algo_args")
# What a results file records about the invocation that trained its own runs (the rest is the curves of all runs).
INVOCATION_KEYS = ("command", "command_line", "date", "machine", "wall_time_s", "training_time_s_per_run", "runs")


def invocation_records(result: dict) -> list[dict]:
    """
    :param result: a results file of this benchmark (:func:`load_results`)
    :return: the record of every invocation whose runs it holds (``INVOCATION_KEYS``), oldest first: those of the
        files it merged, then its own
    """
    own = {key: result[key] for key in INVOCATION_KEYS if key in result}
    return [*result.get("merged_parts", []), own]


def load_results(path: Path) -> dict:
    """
    :param path: a results JSON file written by this benchmark
    :return: its contents
    :raises FileNotFoundError: when it does not exist; ValueError when it is not one of this benchmark's results
    """
    if not path.is_file():
        raise FileNotFoundError(f"--merge {path}: no such results file.")
    result = json.loads(path.read_text())
    if not isinstance(result, dict) or "curves" not in result or "command" not in result:
        raise ValueError(f"--merge {path}: not a results file of benchmarks/learning.py (no 'curves' and 'command').")
    return result


def check_settings(result: dict, args: argparse.Namespace, path: Path, auto_precision: str) -> None:
    """
    Whether the runs of an earlier results file and this invocation's can be one experiment (checked before training,
    and again when merging).

    :param result: the earlier results (:func:`load_results`)
    :param args: this invocation's arguments, which must match the earlier command's (``MERGE_KEYS``)
    :param path: the earlier file, for the error messages
    :param auto_precision: what ``precision="auto"`` computes in on this machine ("float32" or "bfloat16"): runs of
        an "auto" label only join earlier ones that computed in the same precision
    :raises ValueError: for other settings, or "auto" runs of both that computed in different precisions (or an
        earlier file that does not say which)
    """
    command = result["command"]
    for key in MERGE_KEYS:
        ours, theirs = vars(args)[key], command.get(key)
        if key == "algo_args":
            ours, theirs = [list(pair) for pair in ours], [list(pair) for pair in theirs or []]
        if ours != theirs:
            raise ValueError(f"--merge {path}: it was made with {key}={theirs!r}, this run has {key}={ours!r}.")
    trains_auto = "auto" in (args.precisions or []) and "tdmpc2" in args.algos
    theirs_auto = result.get("machine", {}).get("auto_precision")
    if trains_auto and "tdmpc2 auto" in result["curves"] and theirs_auto != auto_precision:
        made = f"computed in {theirs_auto}" if theirs_auto else "do not record what 'auto' computed in"
        raise ValueError(
            f"--merge {path}: its tdmpc2 auto runs {made}, this machine's 'auto' is {auto_precision}; merge runs of "
            "the same kind of machine, or train with an explicit --precisions float32 or bfloat16."
        )


def merged(
    curves: dict[str, compare.Curves],
    seeds: dict[str, list[int]],
    result: dict,
    args: argparse.Namespace,
    path: Path,
    auto_precision: str,
) -> tuple[dict[str, compare.Curves], dict[str, list[int]]]:
    """
    This invocation's curves with the runs of an earlier results file added (its seeds first); a label (algorithm,
    precision) only the earlier file has is kept as it is.

    :param curves: the curves so far, per label
    :param seeds: the seed of each of their runs, per label
    :param result: the earlier results (:func:`load_results`)
    :param args: this invocation's arguments, which must match the earlier command's (``MERGE_KEYS``)
    :param path: the earlier file, for the error messages
    :param auto_precision: what ``precision="auto"`` computes in on this machine (see :func:`check_settings`)
    :return: the merged curves and seeds
    :raises ValueError: for other settings (:func:`check_settings`) or evaluation steps, or a seed of a label present
        in both
    """
    check_settings(result, args, path, auto_precision)
    command = result["command"]
    steps = next(iter(curves.values())).timesteps.tolist()
    for label, earlier in result["curves"].items():
        if earlier["steps"] != steps:
            raise ValueError(f"--merge {path}: {label} was evaluated at {earlier['steps']}, this run at {steps}.")
    out_curves, out_seeds = dict(curves), dict(seeds)
    for label, earlier in result["curves"].items():
        first = command.get("first_seed", 0)
        earlier_seeds = earlier.get("seeds") or list(range(first, first + len(earlier["per_seed"])))
        if label not in curves:  # e.g. a precision this invocation did not train
            out_curves[label] = compare.Curves(label, np.asarray(earlier["steps"]), np.asarray(earlier["per_seed"], float))
            out_seeds[label] = earlier_seeds
            continue
        if set(earlier_seeds) & set(seeds[label]):
            raise ValueError(
                f"--merge {path}: {label} seeds {sorted(set(earlier_seeds) & set(seeds[label]))} are in both; "
                "train other seeds with --first-seed."
            )
        scores = np.concatenate([np.asarray(earlier["per_seed"], dtype=float), curves[label].scores])
        out_curves[label] = compare.Curves(label, curves[label].timesteps, scores)
        out_seeds[label] = [*earlier_seeds, *seeds[label]]
    return out_curves, out_seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--algos", nargs="+", default=["tdmpc2", "sac"])
    parser.add_argument("--seeds", type=int, default=3, help="seeds FIRST..FIRST+N-1 (see --first-seed)")
    parser.add_argument("--first-seed", type=int, default=0, help="first seed (0)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--jobs", type=int, default=2, help="runs trained in parallel on this machine (not with --ray-address)"
    )
    parser.add_argument("-f", "--log-folder", default="logs/benchmarks")
    compare.add_algo_args_argument(parser)
    compare.add_ray_arguments(parser)
    parser.add_argument("--precisions", nargs="+", choices=list(PRECISIONS), help="train tdmpc2 once per precision")
    parser.add_argument("--plot-only", action="store_true", help="do not train: report the latest --seeds runs in -f")
    parser.add_argument("--output", type=Path, help="JSON file (default benchmarks/results/learning_<env>.json)")
    parser.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        default=[],
        help="earlier results JSON files of the same benchmark (other seeds): their runs join this one's in the table",
    )
    args = parser.parse_args()
    compare.check_ray_settings(parser, args)
    if args.ray_address is not None and args.plot_only:
        parser.error("--ray-address trains the runs; --plot-only trains nothing")
    if args.seeds < 1 or args.first_seed < 0:
        parser.error(f"--seeds {args.seeds} --first-seed {args.first_seed}: need at least 1 seed, from seed 0 or later.")
    earlier = [load_results(path) for path in args.merge]
    machine = machine_summary()  # the zoo trains on its default device
    for path, result in zip(args.merge, earlier, strict=True):
        check_settings(result, args, path, machine["auto_precision"])

    # (label, algos, log folder, extra flags per algo) of each group of runs
    groups = [("", args.algos, args.log_folder, dict(args.algo_args))]
    if args.precisions and "tdmpc2" in args.algos:
        others = [algo for algo in args.algos if algo != "tdmpc2"]
        groups = [("", others, args.log_folder, dict(args.algo_args))] if others else []
        tdmpc2_args = dict(args.algo_args).get("tdmpc2", "")
        for precision in args.precisions:
            extra = dict(args.algo_args) | {"tdmpc2": with_precision(tdmpc2_args, precision)}
            groups.append((f" {precision}", ["tdmpc2"], f"{args.log_folder}/{precision}", extra))

    env_name = EnvironmentName(args.env)
    start = time.time()
    # The groups (one per precision) train side by side, sharing the --jobs parallel runs (each in its own folder, so
    # the zoo's run ids cannot race); on a Ray cluster one after another, each group's runs spread over the cluster.
    jobs_per_group = max(1, args.jobs // len(groups))
    parallel = compare.ray_argv(args) or ["--jobs", str(jobs_per_group)]

    def group_args(log_folder: str, algos: list[str], algo_args: dict[str, str]) -> argparse.Namespace:
        compare_argv = ["--algos", *algos, "--env", args.env, "--seeds", str(args.seeds), "-n", str(args.steps)]
        compare_argv += ["--first-seed", str(args.first_seed)]
        compare_argv += ["--eval-freq", str(args.eval_freq), "--eval-episodes", str(args.eval_episodes)]
        compare_argv += [*parallel, "-f", log_folder, "--verbose", "0"]
        for algo, extra in algo_args.items():
            compare_argv += ["--algo-args", algo, extra]
        return compare.parse_args(compare_argv)

    group_namespaces = [group_args(log_folder, algos, algo_args) for _, algos, log_folder, algo_args in groups]
    find_runs = compare.latest_runs if args.plot_only else compare.train_all
    with ThreadPoolExecutor(max_workers=1 if args.ray_address is not None else len(groups)) as pool:
        group_runs = list(pool.map(lambda namespace: find_runs(namespace, env_name), group_namespaces))
    runs: dict[str, list[Path]] = {}
    for (label, *_), paths_per_algo in zip(groups, group_runs, strict=True):
        runs |= {f"{algo}{label}": paths for algo, paths in paths_per_algo.items()}
    compare_args = group_namespaces[-1]
    wall_time_s = time.time() - start
    compare_folder = f"{args.log_folder}/compare"
    report_dir = Path(compare_folder) / f"{env_name}_{get_latest_run_id(compare_folder, env_name) + 1}"
    # the report names the runs of every group from the common log folder (the precisions' runs are in subfolders)
    compare_args.log_folder = args.log_folder
    png_path, table_path = compare.write_report(compare_args, runs, env_name, report_dir)

    curves = {label: compare.load_curves(label, run_dirs, "reward") for label, run_dirs in runs.items()}
    seeds = {label: list(range(args.first_seed, args.first_seed + len(run_dirs))) for label, run_dirs in runs.items()}
    for path, result in zip(args.merge, earlier, strict=True):
        curves, seeds = merged(curves, seeds, result, args, path, machine["auto_precision"])
    runs_per_algo = ", ".join(f"{algo}: {len(c.scores)} runs" for algo, c in curves.items())
    print(f"\n{args.env}: mean ± std over seeds ({runs_per_algo}) of the eval return", end=" ")
    print(f"({args.eval_episodes} episodes, deterministic)")
    print("| step | " + " | ".join(curves) + " |")
    print("|---" * (len(curves) + 1) + "|")
    steps = next(iter(curves.values())).timesteps
    for index, step in enumerate(steps):
        cells = [f"{c.scores[:, index].mean():.1f} ± {c.scores[:, index].std():.1f}" for c in curves.values()]
        print(f"| {int(step)} | " + " | ".join(cells) + " |")
    run_times = {algo: [training_time_s(path) for path in paths] for algo, paths in runs.items()}
    for algo, times in run_times.items():
        print(f"{algo}: {np.mean(times) / 60:.1f} min of training per run (monitor.csv)")
    if not args.plot_only:
        parallel_runs = "on a Ray cluster" if args.ray_address is not None else f"{args.jobs} parallel runs"
        print(f"total wall time {wall_time_s / 60:.1f} min ({parallel_runs})")
    print(f"curves {png_path}, table {table_path}" + (" (this invocation's runs only)" if args.merge else ""))

    output = args.output or RESULTS_DIR / f"learning_{env_name}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "command": vars(args) | {"output": str(output), "merge": [str(path) for path in args.merge]},
        "command_line": shlex.join(["python", "benchmarks/learning.py", *sys.argv[1:]]),
        "date": datetime.date.today().isoformat(),
        "machine": machine,
        "wall_time_s": wall_time_s,
        "training_time_s_per_run": run_times,
        "curves": {
            algo: {
                "steps": c.timesteps.tolist(),
                "seeds": seeds[algo],
                "per_seed": c.scores.tolist(),
                "mean": np.mean(c.scores, 0).tolist(),
            }
            for algo, c in curves.items()
        },
        "merged": [str(path) for path in args.merge],
        "merged_parts": [record for earlier_result in earlier for record in invocation_records(earlier_result)],
        "runs": {algo: [str(path) for path in paths] for algo, paths in runs.items()},
    }
    output.write_text(json.dumps(result, indent=2))
    print(f"results written to {output}")


if __name__ == "__main__":
    main()
