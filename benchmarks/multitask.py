"""
Multitask benchmark: one TDMPC2 trained on several tasks at once (``make_multitask_vec_env``, one column per task,
TD-MPC2's multitask model) against single-task TDMPC2 runs of each task with the same settings and the same steps per
task. Evaluations every ``--eval-freq`` steps per task (deterministic, ``--eval-episodes`` per task; the multitask
run through ``MultitaskEvalCallback``); prints a table per task and writes JSON (default
``benchmarks/results/multitask_<tasks>.json``).

    python benchmarks/multitask.py --envs Pendulum-v1 Reacher-v5 --steps-per-task 3000 --eval-freq 1000

The multitask run does ``n_tasks`` updates per vectorized step, so every run makes one update per transition.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.callbacks import MultitaskEvalCallback, short_task_name
from sb3_tdmpc.envs import make_multitask_vec_env

RESULTS_DIR = Path(__file__).parent / "results"


def model_settings(args: argparse.Namespace, seed: int) -> dict:
    return dict(policy_kwargs=dict(model_size=args.model_size), precision=args.precision, seed=seed, verbose=0)


def train_multitask(args: argparse.Namespace, seed: int, log_path: Path) -> dict[str, dict[int, float]]:
    """:return: task -> {step per task: mean eval return}"""
    n_tasks = len(args.envs)
    env = make_multitask_vec_env(args.envs, seed=seed)
    eval_env = make_multitask_vec_env(args.envs, seed=seed + 1000)
    model = TDMPC2("MultiInputPolicy", env, gradient_steps=n_tasks, **model_settings(args, seed))
    # one call of the callback = one step of every task
    callback = MultitaskEvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes * n_tasks, eval_freq=args.eval_freq, log_path=str(log_path), verbose=0
    )
    model.learn(args.steps_per_task * n_tasks, callback=callback)
    with np.load(log_path / "evaluations.npz") as log:
        steps = log["timesteps"] // n_tasks
        curves: dict[str, dict[int, float]] = {}
        for index, task in enumerate(log["task_names"]):
            mask = log["episode_tasks"] == index
            means = (log["results"] * mask).sum(axis=1) / mask.sum(axis=1)
            curves[str(task)] = {int(step): float(value) for step, value in zip(steps, means, strict=True)}
    return curves


def train_single_task(args: argparse.Namespace, env_id: str, seed: int, log_path: Path) -> dict[int, float]:
    """:return: {step: mean eval return}"""
    model = TDMPC2("MlpPolicy", make_vec_env(env_id, seed=seed), **model_settings(args, seed))
    callback = EvalCallback(
        make_vec_env(env_id, seed=seed + 1000),
        n_eval_episodes=args.eval_episodes,
        eval_freq=args.eval_freq,
        log_path=str(log_path),
        verbose=0,
    )
    model.learn(args.steps_per_task, callback=callback)
    with np.load(log_path / "evaluations.npz") as log:
        return {int(step): float(value) for step, value in zip(log["timesteps"], log["results"].mean(axis=1), strict=True)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["Pendulum-v1", "Reacher-v5"])
    parser.add_argument("--steps-per-task", type=int, default=3000)
    parser.add_argument("--eval-freq", type=int, default=1000, help="steps per task between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=5, help="per task")
    parser.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1")
    parser.add_argument("--model-size", type=int, default=1)
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--single-task-envs", nargs="*", help="tasks that also get single-task runs (default: all)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs/multitask"))
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    single_envs = args.envs if args.single_task_envs is None else args.single_task_envs

    runs: dict[str, dict[str, list[dict[int, float]]]] = {task: {"multitask": [], "single-task": []} for task in args.envs}
    times: dict[str, list[float]] = {"multitask": [], "single-task": []}
    for seed in range(args.seeds):
        start = time.perf_counter()
        for task, curve in train_multitask(args, seed, args.log_folder / f"multitask_seed{seed}").items():
            runs[task]["multitask"].append(curve)
        times["multitask"].append(time.perf_counter() - start)
        for env_id in single_envs:
            start = time.perf_counter()
            curve = train_single_task(args, env_id, seed, args.log_folder / f"{env_id}_seed{seed}")
            runs[env_id]["single-task"].append(curve)
            times["single-task"].append(time.perf_counter() - start)

    for task, by_kind in runs.items():
        print(f"\n{short_task_name(task)} (mean eval return over {args.seeds} seed(s), {args.eval_episodes} episodes each)")
        print(f"{'steps of the task':>18} {'multitask':>12} {'single-task':>12}")
        steps = sorted({step for curves in by_kind.values() for curve in curves for step in curve})
        for step in steps:
            cells = []
            for kind in ("multitask", "single-task"):
                values = [curve[step] for curve in by_kind[kind] if step in curve]
                cells.append(f"{np.mean(values):>12.1f}" if values else f"{'-':>12}")
            print(f"{step:>18} {cells[0]} {cells[1]}")
    name = "_".join(short_task_name(task) for task in args.envs)
    output = args.output or RESULTS_DIR / f"multitask_{name}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    settings = {key: value for key, value in vars(args).items() if key not in ("log_folder", "output")}
    machine = f"{platform.processor() or platform.machine()}, {th.get_num_threads()} thread(s), torch {th.__version__}"
    result = {"settings": settings, "machine": machine, "train_seconds": times, "runs": runs}
    output.write_text(json.dumps(result, indent=1))
    print(f"written to {output}")


if __name__ == "__main__":
    main()
