"""
Few-shot adaptation benchmark: a trained multitask TDMPC2 adapted to a task it has not seen
(:meth:`TDMPC2.adapt_to_task`: its task embedding only, or every network) against a TDMPC2 trained on that task from
scratch with the same settings (size, planner, batch, precision, seed phase) and the same steps. Deterministic
evaluations every ``--eval-freq`` steps on the same eval starts; prints a table and writes JSON (default
``benchmarks/results/adaptation_<task>.json``).

    python benchmarks/adaptation.py --model logs/tdmpc2/mt-dmc-cartpole-v0_1/mt-dmc-cartpole-v0.zip --env Pendulum-v1 \
        --steps 3000 --eval-freq 1000 --eval-episodes 3

The new task must fit in the model's padded spaces (observation and action dimensions at most the model's).
"""

import argparse
import json
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.callbacks import short_task_name
from sb3_tdmpc.envs import make_multitask_vec_env

RESULTS_DIR = Path(__file__).parent / "results"
MODES = ("embedding", "all", "scratch")


def curve_of(log_path: Path) -> dict[int, float]:
    """:return: {step: mean eval return} from an EvalCallback's evaluations.npz"""
    with np.load(log_path / "evaluations.npz") as log:
        return {int(step): float(value) for step, value in zip(log["timesteps"], log["results"].mean(axis=1), strict=True)}


def run_mode(args: argparse.Namespace, mode: str, seed: int) -> tuple[dict[int, float], float]:
    """
    Train one run (an adaptation of the trained model or a model from scratch).

    :return: its evaluation curve and its training time in seconds
    """
    th.set_num_threads(args.threads)
    start = time.perf_counter()
    trained = TDMPC2.load(args.model, device="cpu", verbose=0)
    log_path = args.log_folder / f"{mode}_seed{seed}"
    evaluation = dict(n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(log_path), verbose=0)
    learning_starts = args.learning_starts if args.learning_starts is not None else trained.learning_starts_setting
    if mode == "scratch":
        arguments = trained.constructor_settings()
        arguments.update(policy="MlpPolicy", multitask="auto", episodic="auto", replay_buffer_class=None)
        arguments.update(learning_starts=learning_starts, seed=seed)
        model = TDMPC2(env=make_vec_env(args.env, seed=seed), **arguments)
        model.learn(args.steps, callback=EvalCallback(make_vec_env(args.env, seed=seed + 1000), **evaluation))
    else:
        eval_env = make_multitask_vec_env([args.env], seed=seed + 1000, known_tasks=trained.tasks)
        env = make_multitask_vec_env([args.env], seed=seed, known_tasks=trained.tasks)
        trained.adapt_to_task(
            env,
            args.steps,
            finetune=mode,
            learning_starts=learning_starts,
            seed=seed,
            callback=EvalCallback(eval_env, **evaluation),
        )
    return curve_of(log_path), time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="a saved multitask TDMPC2 (.zip)")
    parser.add_argument("--env", required=True, help="the new task's env id")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--learning-starts", type=int, help="seed phase of every run (default: the model's setting)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    parser.add_argument("--jobs", type=int, default=1, help="runs at the same time (one process each)")
    parser.add_argument("-f", "--log-folder", type=Path, default=Path("logs/adaptation"))
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    trained = TDMPC2.load(args.model, device="cpu")
    if not trained.multitask:
        parser.error(f"{args.model} is a single-task model: adapt_to_task needs a multitask one.")

    runs: dict[str, list[dict[int, float]]] = {mode: [] for mode in args.modes}
    times: dict[str, list[float]] = {mode: [] for mode in args.modes}
    jobs = [(mode, seed) for seed in range(args.seeds) for mode in args.modes]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(run_mode, [args] * len(jobs), *zip(*jobs, strict=True)))
    else:
        results = [run_mode(args, mode, seed) for mode, seed in jobs]
    for (mode, _), (curve, seconds) in zip(jobs, results, strict=True):
        runs[mode].append(curve)
        times[mode].append(seconds)

    print(f"\n{args.env} after training on {[short_task_name(t.name) for t in trained.tasks]} (mean eval return)")
    print(f"{'step':>8}" + "".join(f"{mode:>12}" for mode in args.modes))
    for step in sorted({step for curves in runs.values() for curve in curves for step in curve}):
        cells = []
        for mode in args.modes:
            values = [curve[step] for curve in runs[mode] if step in curve]
            cells.append(f"{np.mean(values):>12.1f}" if values else f"{'-':>12}")
        print(f"{step:>8}" + "".join(cells))
    output = args.output or RESULTS_DIR / f"adaptation_{short_task_name(args.env)}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    settings = {key: value for key, value in vars(args).items() if key not in ("log_folder", "output", "model")}
    settings.update(model=args.model.name, trained_tasks=[task.name for task in trained.tasks])
    machine = f"{platform.processor() or platform.machine()}, {th.get_num_threads()} thread(s), torch {th.__version__}"
    output.write_text(json.dumps({"settings": settings, "machine": machine, "train_seconds": times, "runs": runs}, indent=1))
    print(f"written to {output}")


if __name__ == "__main__":
    main()
