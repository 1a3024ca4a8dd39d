"""
Learning benchmark: TDMPC2 (default settings) and SB3's SAC (RL-Zoo hyperparameters) on the same env, seeds and
evaluation protocol; prints the mean evaluation return per evaluation step and writes the curves to JSON.

    python benchmarks/learning.py --env Pendulum-v1 --seeds 0 1 2 --steps 3000 --eval-freq 1000 --algos tdmpc2 sac
"""

import argparse
import json
import multiprocessing
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_tdmpc import TDMPC2

# RL-Zoo's tuned SAC hyperparameters (rl_zoo3/hyperparams/sac.yml) for the envs this benchmark is run on.
SAC_ZOO_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "Pendulum-v1": dict(learning_rate=1e-3),
}


def run_one(algo: str, env_id: str, seed: int, steps: int, eval_freq: int, eval_episodes: int, threads: int) -> dict:
    """Train one seed and return its evaluation curve."""
    th.set_num_threads(threads)
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    eval_env = make_vec_env(env_id, n_envs=1, seed=seed + 1000)
    if algo == "tdmpc2":
        model = TDMPC2("MlpPolicy", env, seed=seed)
    elif algo == "sac":
        model = SAC("MlpPolicy", env, seed=seed, **SAC_ZOO_HYPERPARAMS.get(env_id, {}))
    else:
        raise ValueError(f"Unknown algo {algo!r}: use tdmpc2 or sac.")
    evaluation = EvalCallback(eval_env, eval_freq=eval_freq, n_eval_episodes=eval_episodes, deterministic=True, verbose=0)
    start = time.perf_counter()
    model.learn(steps, callback=evaluation)
    return {
        "algo": algo,
        "seed": seed,
        "steps": [int(s) for s in evaluation.evaluations_timesteps],
        "mean_return": [float(np.mean(r)) for r in evaluation.evaluations_results],
        "wall_time_s": time.perf_counter() - start,
    }


def summarise(runs: list[dict]) -> dict[str, dict[int, tuple[float, float]]]:
    """Mean and std over seeds of the evaluation return, per algorithm and evaluation step."""
    table: dict[str, dict[int, list[float]]] = {}
    for run in runs:
        for step, value in zip(run["steps"], run["mean_return"], strict=True):
            table.setdefault(run["algo"], {}).setdefault(step, []).append(value)
    return {algo: {s: (float(np.mean(v)), float(np.std(v))) for s, v in sorted(c.items())} for algo, c in table.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--algos", nargs="+", default=["tdmpc2", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained in parallel processes (1 torch thread each)")
    parser.add_argument("--output", type=Path, default=None, help="JSON file (default benchmarks/results/learning_<env>.json)")
    args = parser.parse_args()

    jobs = [(a, args.env, s, args.steps, args.eval_freq, args.eval_episodes) for a in args.algos for s in args.seeds]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            runs = pool.starmap(run_one, [(*job, 1) for job in jobs])
    else:
        runs = [run_one(*job, th.get_num_threads()) for job in jobs]

    summary = summarise(runs)
    steps = sorted({s for curve in summary.values() for s in curve})
    print(f"{args.env}: mean eval return over seeds {args.seeds} ({args.eval_episodes} episodes, deterministic)")
    print("| step | " + " | ".join(summary) + " |")
    print("|---" * (len(summary) + 1) + "|")
    for step in steps:
        cells = [f"{summary[a][step][0]:.1f} ± {summary[a][step][1]:.1f}" if step in summary[a] else "" for a in summary]
        print(f"| {step} | " + " | ".join(cells) + " |")
    for algo in summary:
        wall = [r["wall_time_s"] for r in runs if r["algo"] == algo]
        print(f"{algo}: {np.mean(wall):.0f} s wall time per seed")

    output = args.output or Path(__file__).parent / "results" / f"learning_{args.env}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.processor() or platform.machine(), "cpus": multiprocessing.cpu_count()}
    meta["torch"] = th.__version__
    output.write_text(json.dumps({"args": vars(args) | {"output": str(output)}, "meta": meta, "runs": runs}, indent=2))
    print(f"results written to {output}")


if __name__ == "__main__":
    main()
