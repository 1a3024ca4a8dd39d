"""
Learning benchmark: TDMPC2 (default settings, the zoo file's entry) and SB3's SAC (RL-Zoo hyperparameters) through
the identical zoo pipeline of ``python -m sb3_tdmpc.compare`` (same seeds, evaluation and wrappers). Prints the mean
evaluation return over seeds at every evaluation and writes the curves to JSON, next to compare's PNG and table.

    python benchmarks/learning.py --env Pendulum-v1 --seeds 3 --steps 3000 --eval-freq 1000 --jobs 2
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch as th
from huggingface_sb3 import EnvironmentName
from rl_zoo3.utils import get_latest_run_id

from sb3_tdmpc import compare

RESULTS_DIR = Path(__file__).parent / "results"


def training_time_s(run_dir: Path) -> float:
    """Seconds from the start of a zoo run to its last finished training episode (``t`` column of the monitor file)."""
    monitor = next(run_dir.glob("*monitor.csv"))
    return float(np.loadtxt(monitor, delimiter=",", skiprows=2, usecols=2, ndmin=1)[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--algos", nargs="+", default=["tdmpc2", "sac"])
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=2, help="runs trained in parallel")
    parser.add_argument("-f", "--log-folder", default="logs/benchmarks")
    parser.add_argument(
        "--algo-args",
        nargs=2,
        action="append",
        default=[],
        metavar=("ALGO", "ARGS"),
        help='extra train flags of one algorithm, e.g. tdmpc2 "-params policy_kwargs:dict(model_size=1)"',
    )
    parser.add_argument("--plot-only", action="store_true", help="do not train: report the latest --seeds runs in -f")
    parser.add_argument("--output", type=Path, help="JSON file (default benchmarks/results/learning_<env>.json)")
    args = parser.parse_args()

    compare_argv = ["--algos", *args.algos, "--env", args.env, "--seeds", str(args.seeds), "-n", str(args.steps)]
    compare_argv += ["--eval-freq", str(args.eval_freq), "--eval-episodes", str(args.eval_episodes)]
    compare_argv += ["--jobs", str(args.jobs), "-f", args.log_folder, "--verbose", "0"]
    for algo, extra in args.algo_args:
        compare_argv += ["--algo-args", algo, extra]
    compare_args = compare.parse_args(compare_argv)
    env_name = EnvironmentName(args.env)
    start = time.time()
    runs = compare.latest_runs(compare_args, env_name) if args.plot_only else compare.train_all(compare_args, env_name)
    wall_time_s = time.time() - start
    compare_folder = f"{args.log_folder}/compare"
    report_dir = Path(compare_folder) / f"{env_name}_{get_latest_run_id(compare_folder, env_name) + 1}"
    png_path, table_path = compare.write_report(compare_args, runs, env_name, report_dir)

    curves = {algo: compare.load_curves(algo, run_dirs, "reward") for algo, run_dirs in runs.items()}
    runs_per_algo = ", ".join(f"{algo}: {len(c.scores)} runs" for algo, c in curves.items())
    print(f"\n{args.env}: mean ± std over seeds ({runs_per_algo}) of the eval return", end=" ")
    print(f"({args.eval_episodes} episodes, deterministic)")
    print("| step | " + " | ".join(curves) + " |")
    print("|---" * (len(curves) + 1) + "|")
    steps = curves[args.algos[0]].timesteps
    for index, step in enumerate(steps):
        cells = [f"{c.scores[:, index].mean():.1f} ± {c.scores[:, index].std():.1f}" for c in curves.values()]
        print(f"| {int(step)} | " + " | ".join(cells) + " |")
    run_times = {algo: [training_time_s(path) for path in paths] for algo, paths in runs.items()}
    for algo, times in run_times.items():
        print(f"{algo}: {np.mean(times) / 60:.1f} min of training per run (monitor.csv)")
    if not args.plot_only:
        print(f"total wall time {wall_time_s / 60:.1f} min ({args.jobs} parallel runs)")
    print(f"curves {png_path}, table {table_path}")

    output = args.output or RESULTS_DIR / f"learning_{env_name}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "command": vars(args) | {"output": str(output)},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": th.__version__},
        "wall_time_s": wall_time_s,
        "training_time_s_per_run": run_times,
        "curves": {
            algo: {"steps": c.timesteps.tolist(), "per_seed": c.scores.tolist(), "mean": np.mean(c.scores, 0).tolist()}
            for algo, c in curves.items()
        },
        "runs": {algo: [str(path) for path in paths] for algo, paths in runs.items()},
    }
    output.write_text(json.dumps(result, indent=2))
    print(f"results written to {output}")


if __name__ == "__main__":
    main()
