"""
Planner vs prior: the same trained TD-MPC2 / TD-MPC models evaluated twice, planning (``mpc=True``) and acting with
the policy prior alone (``mpc=False``), on the env the zoo trained them on (its wrappers and ``VecNormalize``
statistics, through rl-zoo's ``create_test_env``). Every checkpoint of a run is evaluated: the zoo's
``rl_model_<steps>_steps.zip`` (``--save-freq``) and the final ``<env>.zip``. Prints a table (the mean deterministic
return of each model, and per step the mean over runs) and writes JSON (default
``benchmarks/results/planner_vs_prior_<env>.json``).

    python benchmarks/planner_vs_prior.py logs/tdmpc2/Pendulum-v1_1 logs/tdmpc2/Pendulum-v1_2 --episodes 5
"""

import argparse
import json
import re
from pathlib import Path

import numpy as np
import yaml
from huggingface_sb3 import EnvironmentName
from rl_zoo3.utils import ALGOS, get_saved_hyperparams
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_tdmpc.compare import portable_path
from sb3_tdmpc.zoo import create_test_env, import_env_package_for, register_zoo


def checkpoints(run: Path, env_name: EnvironmentName) -> list[Path]:
    """:return: the run's saved models, in the order they were trained: the checkpoints, then the final model"""
    saved = sorted(run.glob("rl_model_*_steps.zip"), key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))
    final = run / f"{env_name}.zip"
    return [*saved, final] if final.is_file() else saved


def evaluate_run(run: Path, episodes: int, seed: int, steps: set[int] | None = None) -> list[dict[str, float]]:
    """
    :param run: a zoo run folder ``<log-folder>/<algo>/<env>_<id>``
    :param episodes: evaluation episodes per model and way of acting
    :param seed: seed of the evaluation env
    :param steps: evaluate only the models saved at these env steps (None: all); a final model saved at the step of
        the last checkpoint is the same model and is evaluated once
    :return: per saved model: its env step, the planner's and the prior's mean and std return
    """
    algo, folder_env = run.parent.name, run.name.rsplit("_", 1)[0]
    # the env id as given to train (the folder name has "/" replaced); args.yml is the zoo's OrderedDict dump
    env_id = yaml.load((run / folder_env / "args.yml").read_text(), Loader=yaml.UnsafeLoader)["env"]
    import_env_package_for(env_id)
    env_name = EnvironmentName(env_id)
    hyperparams, stats_path = get_saved_hyperparams(str(run / env_name), norm_reward=False, test_mode=True)
    rows = []
    for path in checkpoints(run, env_name):
        env = create_test_env(
            env_name.gym_id, n_envs=1, stats_path=stats_path, seed=seed, should_render=False, hyperparams=hyperparams
        )
        model = ALGOS[algo].load(path, env=env)
        step = int(model.num_timesteps)
        if step in {row["step"] for row in rows} or (steps is not None and step not in steps):
            env.close()
            continue
        row: dict[str, float] = {"step": step}
        for label, mpc in (("planner", True), ("prior", False)):
            model.mpc = mpc
            env.seed(seed)
            returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)
            row[f"{label}_mean"], row[f"{label}_std"] = float(np.mean(returns)), float(np.std(returns))
        rows.append(row)
        env.close()
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="zoo run folders of one env")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, nargs="+", help="only the models saved at these env steps (default: all)")
    parser.add_argument("--output", type=Path)
    args = parser.parse_args(argv)
    register_zoo()
    steps = set(args.steps) if args.steps else None
    results = {str(run): evaluate_run(run, args.episodes, args.seed, steps) for run in args.runs}
    print(f"{'run':<48} {'step':>6} {'planner':>16} {'prior':>16}")
    by_step: dict[int, list[dict[str, float]]] = {}
    for run, rows in results.items():
        for row in rows:
            by_step.setdefault(row["step"], []).append(row)
            cells = [f"{row[f'{label}_mean']:>8.1f} ± {row[f'{label}_std']:<5.1f}" for label in ("planner", "prior")]
            print(f"{run:<48} {row['step']:>6} {cells[0]} {cells[1]}")
    for step in sorted(by_step):
        rows = by_step[step]
        means = [np.array([r[f"{label}_mean"] for r in rows]) for label in ("planner", "prior")]
        cells = [f"{values.mean():>8.1f} ± {values.std():<5.1f}" for values in means]
        print(f"{f'mean over {len(rows)} runs':<48} {step:>6} {cells[0]} {cells[1]}")
    env_name = args.runs[0].name.rsplit("_", 1)[0]
    output = args.output or Path(__file__).parent / "results" / f"planner_vs_prior_{env_name}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    # the runs named from their log folder on (logs/tdmpc2/Pendulum-v1_1), never as absolute paths of this machine
    portable = {portable_path(Path(run), Path(run).parents[1]): rows for run, rows in results.items()}
    output.write_text(json.dumps({"episodes": args.episodes, "seed": args.seed, "runs": portable}, indent=1))
    print(f"written to {output}")


if __name__ == "__main__":
    main()
