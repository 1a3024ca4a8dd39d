"""
Pixel runs of several algorithms on one pixel env id, beside each other: the evaluations of each algorithm's latest
zoo run in a log folder (the run of the highest id; a run continued with ``train -i`` is reported with the runs it
continues), the returns of
random actions on the task (the seed-phase episodes of the runs), TD-MPC2's published pixel curve at its first
evaluation, and the throughput each run had, read from its ``Monitor`` files: environment steps per second in the
seed phase (random actions: simulation and rendering), in training (one update and one action per agent step) and
seconds per evaluation episode. Prints the tables and writes ``benchmarks/results/pixels_<task>.json``.

The runs are trained with the zoo, one ``train`` command per algorithm (or ``python -m sb3_tdmpc.compare``), and
may be continued any number of times from their last save (``-i <run>/<env>.zip`` with the rest of the steps):

    python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/finger-spin-pixels-v0 --seed 0 -f logs/pixels \\
        --eval-freq 2500 --eval-episodes 3 --n-eval-envs 1 -n 10000 --save-replay-buffer --num-threads 1
    python benchmarks/pixels.py --env dmc/finger-spin-pixels-v0 --algos tdmpc2 sac -f logs/pixels

``--conditions`` records what else ran on the machine beside the runs (their throughput depends on it).
"""

import argparse
import datetime
import json
import shlex
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from huggingface_sb3 import EnvironmentName

from sb3_tdmpc import compare
from sb3_tdmpc.common.hardware import library_versions, machine_summary
from sb3_tdmpc.envs import paper_task_name
from sb3_tdmpc.run_folders import run_chain, run_command, saved_model_timesteps, saved_yaml, zoo_runs

RESULTS_DIR = Path(__file__).parent / "results"
PUBLISHED_ALGO = "tdmpc2"  # the published pixel curves are TD-MPC2's (tdmpc2/<task>-pixels.csv)


@dataclass
class Episode:
    """
    One training episode of a run, as its ``Monitor`` recorded it.

    :param start: agent steps done before it (of the whole chain of runs)
    :param end: agent steps done after it
    :param seconds: wall-clock seconds from the end of the previous episode (or from the start of its run) to its end
    :param episode_return: its return
    :param first_of_run: whether it is the first episode of a run (its time holds the start: loading, and the rest of
        a continued run's seed-phase updates)
    :param run: the index of its run in the chain (0: the first run)
    """

    start: int
    end: int
    seconds: float
    episode_return: float
    first_of_run: bool
    run: int = 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="dmc/finger-spin-pixels-v0", help="the pixel env id the runs trained on")
    parser.add_argument("--algos", nargs="+", default=["tdmpc2", "sac"])
    parser.add_argument("-f", "--log-folder", default="logs/pixels", help="the zoo log folder of the runs")
    parser.add_argument("--conditions", default="", help="what else ran on the machine beside the runs")
    parser.add_argument("--output", type=Path, help="results file (default: benchmarks/results/pixels_<task>.json)")
    return parser.parse_args(argv)


def model_data(path: Path) -> dict:
    """:return: the ``data`` entry of a model file saved by SB3 (its attributes, JSON), {} if it cannot be read"""
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return {}


def run_start_step(run: Path) -> int:
    """:return: the agent steps a run started from: those of the model it continued (``train -i``), else 0"""
    trained_agent = saved_yaml(run, "args.yml").get("trained_agent") or ""
    if not trained_agent:
        return 0
    steps = saved_model_timesteps(Path(trained_agent))
    if steps is None:
        raise FileNotFoundError(f"{run} continues {trained_agent}, whose step count cannot be read")
    return steps


def chain_episodes(chain: list[Path]) -> list[Episode]:
    """
    :param chain: runs, oldest first, each continuing the one before (:func:`~sb3_tdmpc.run_folders.run_chain`)
    :return: the finished episodes of all of them (an episode cut by the end of a run is not in its ``Monitor``)
    """
    episodes = []
    for run_index, run in enumerate(chain):
        monitors = sorted(run.glob("*.monitor.csv"))
        if len(monitors) != 1:
            raise ValueError(f"{run}: {len(monitors)} monitor files; the throughput is read from runs with one env")
        frame = pd.read_csv(monitors[0], skiprows=1)
        step, previous_time = run_start_step(run), 0.0
        for index, row in enumerate(frame.itertuples()):
            seconds, first = float(row.t) - previous_time, index == 0
            episodes.append(Episode(step, step + int(row.l), seconds, float(row.r), first, run_index))
            step, previous_time = step + int(row.l), float(row.t)
    return episodes


def throughput(
    episodes: list[Episode],
    learning_starts: int,
    eval_steps: list[int],
    eval_episodes: int,
    repeat: int,
    after_episodes: bool = False,
) -> dict:
    """
    Environment steps per second of a run's episodes, by phase. An evaluation at step ``E`` runs inside the episode
    that holds agent step ``E + 1`` (the callback runs after step ``E``, after the ``Monitor`` has recorded an
    episode ending there), as do the seed-phase updates of the TD-MPC family after step ``learning_starts``; where the
    model updates after episodes (``after_episodes``), both run after that episode, inside the next one's time.

    :param episodes: the run's episodes (:func:`chain_episodes`)
    :param learning_starts: agent steps of random actions before the first update
    :param eval_steps: agent steps at which the run was evaluated
    :param eval_episodes: episodes per evaluation
    :param repeat: simulator steps per agent step (the env's action repeat)
    :param after_episodes: whether the run's model updates after episodes (``train_freq`` in episodes)
    :return: per phase the env steps per second and the episodes measured, the training rate also per run of the
        chain (None for a run without a training episode); seconds per evaluation episode (the time of an episode
        holding an evaluation beyond that of a training episode of its length)
    """

    def holds(episode: Episode, step: int) -> bool:
        if after_episodes:  # the episode after the one holding step + 1, i.e. the one holding its end
            holding = next((other for other in episodes if other.start <= step < other.end), None)
            step = holding.end if holding is not None else step
        return episode.start <= step < episode.end

    seed = [episode for episode in episodes if episode.end <= learning_starts and not episode.first_of_run]
    training, with_eval = [], []
    for episode in episodes:
        # the episode holding learning_starts + 1 has no updates before it where they follow episodes: not a training one
        seed_end = episode.start <= learning_starts < episode.end
        if episode.first_of_run or episode.end <= learning_starts or seed_end or holds(episode, learning_starts):
            continue
        evaluations = sum(holds(episode, step) for step in eval_steps)
        (training if evaluations == 0 else with_eval if evaluations == 1 else []).append(episode)

    def rate(selected: list[Episode]) -> float | None:
        seconds = sum(episode.seconds for episode in selected)
        return repeat * sum(episode.end - episode.start for episode in selected) / seconds if seconds > 0 else None

    training_rate = rate(training)
    eval_seconds = None
    if training_rate is not None and with_eval:
        extra = [episode.seconds - repeat * (episode.end - episode.start) / training_rate for episode in with_eval]
        # an evaluation cheaper than the spread of the training episodes' times cannot be told from it: not reported
        eval_seconds = float(np.mean(extra)) / eval_episodes if np.mean(extra) > 0 else None
    return {
        "seed_phase_env_steps_per_s": rate(seed),
        "seed_phase_episodes": len(seed),
        "training_env_steps_per_s": training_rate,
        "training_episodes": len(training),
        "training_env_steps_per_s_by_run": [
            rate([episode for episode in training if episode.run == run])
            for run in range(max((episode.run for episode in episodes), default=-1) + 1)
        ],
        "eval_seconds_per_episode": eval_seconds,
        "evaluations_timed": len(with_eval) if eval_seconds is not None else 0,
    }


def training_returns(episodes: list[Episode], learning_starts: int, block: int) -> list[dict]:
    """
    The returns of the training episodes (those after the seed phase, acting with training's exploration), by block
    of agent steps.

    :param episodes: the run's episodes (:func:`chain_episodes`)
    :param learning_starts: agent steps of random actions before the first update
    :param block: agent steps per block; an episode counts in the block its last step is in
    :return: per block with episodes, its bounds (agent steps), the mean return, the episodes and their returns
    """
    by_block: dict[int, list[float]] = {}
    for episode in episodes:
        if episode.start >= learning_starts:
            by_block.setdefault((episode.end - 1) // block, []).append(episode.episode_return)
    return [
        {
            "from": index * block,
            "to": (index + 1) * block,
            "mean": round(float(np.mean(values)), 1),
            "episodes": len(values),
            "returns": values,
        }
        for index, values in sorted(by_block.items())
    ]


def updates_after_episodes(run: Path) -> bool:
    """:return: whether a run's model updated after episodes (its saved ``train_freq`` in episodes)"""
    train_freq = saved_yaml(run, "config.yml").get("train_freq")
    return isinstance(train_freq, list | tuple) and len(train_freq) == 2 and train_freq[1] == "episode"


def run_report(run: Path, env_id: str) -> dict:
    """:return: a run's chain, commands, evaluations, seed-phase and training returns, and throughput"""
    chain = run_chain(run)
    eval_episodes = int(saved_yaml(run, "args.yml").get("eval_episodes") or 1)
    # a continued run writes the evaluations of the run it continues with its own (none where that run has no
    # evaluations.npz): the evaluations of the whole chain, a later run's where two hold the same step
    by_step: dict[int, float] = {}
    for path in chain:
        if (path / "evaluations.npz").is_file():
            with np.load(path / "evaluations.npz") as log:
                by_step.update(zip(map(int, log["timesteps"]), log["results"].mean(axis=1).tolist(), strict=True))
                eval_episodes = int(log["results"].shape[1]) if len(log["timesteps"]) else eval_episodes
    eval_steps = sorted(by_step)
    returns = np.array([by_step[step] for step in eval_steps])
    # the final models of the chain, newest first (a run still training has saved none yet)
    models = [path / f"{EnvironmentName(env_id)}.zip" for path in reversed(chain)]
    data = [model_data(model) for model in models if model.is_file()]
    learning_starts = int(data[0].get("learning_starts", 0)) if data else 0
    episodes = chain_episodes(chain)
    finished = episodes[-1].end if episodes else 0
    steps = int(model_data(models[0]).get("num_timesteps", finished)) if models[0].is_file() else finished
    repeat = compare.run_action_repeat(run, env_id)
    seed_returns = [episode.episode_return for episode in episodes if episode.end <= learning_starts]
    block = int(saved_yaml(run, "args.yml").get("eval_freq") or 0) or 2500
    return {
        "runs": [compare.portable_path(path, path.parents[1]) for path in chain],
        "commands": [command for command in map(run_command, chain) if command],
        "seed": saved_yaml(run, "args.yml").get("seed"),
        "action_repeat": repeat,
        "agent_steps": steps,
        "learning_starts": learning_starts,
        "eval_steps": eval_steps,
        "eval_returns": [round(float(value), 1) for value in returns],
        "eval_episodes": eval_episodes,
        "seed_phase_returns": seed_returns,
        "training_returns": training_returns(episodes, learning_starts, block),
        "throughput": throughput(episodes, learning_starts, eval_steps, eval_episodes, repeat, updates_after_episodes(run)),
    }


def published(env_id: str) -> dict | None:
    """:return: TD-MPC2's published pixel curve at its first evaluation after step 0 (mean, lowest and highest seed)"""
    task = paper_task_name(env_id)
    curves = None if task is None else compare.load_paper_curves(compare.PAPER_RESULTS_DEFAULT, PUBLISHED_ALGO, task, "reward")
    if curves is None:
        return None
    index = int(np.argmax(curves.timesteps > 0))
    scores = curves.scores[:, index]
    return {
        "algo": PUBLISHED_ALGO,
        "file": f"{compare.portable_path(compare.PAPER_RESULTS_DEFAULT, compare.PACKAGE_DIR)}/{PUBLISHED_ALGO}/{task}.csv",
        "agent_steps": int(curves.timesteps[index]),
        "mean": round(float(np.nanmean(scores)), 1),
        "min": round(float(np.nanmin(scores)), 1),
        "max": round(float(np.nanmax(scores)), 1),
        "seeds": int(np.isfinite(scores).sum()),
    }


def print_tables(result: dict) -> None:
    steps = sorted({step for report in result["runs"].values() for step in report["eval_steps"]})
    print(f"{result['env']}: mean return of each evaluation, by agent step")
    print("algo".ljust(10) + "".join(f"{step:>10,}" for step in steps))
    for algo, report in result["runs"].items():
        values = dict(zip(report["eval_steps"], report["eval_returns"], strict=True))
        print(algo.ljust(10) + "".join(f"{values[step]:>10.1f}" if step in values else f"{'':>10}" for step in steps))
    random = result["random_actions"]
    if random["episodes"]:
        print(f"random actions: {random['mean']:.1f} over {random['episodes']} episodes")
    if result["published"]:
        paper = result["published"]
        print(f"published {paper['algo']}: {paper['mean']} [{paper['min']}, {paper['max']}] at {paper['agent_steps']:,}")
    print("\nthroughput (env steps/s): seed phase, training; seconds per evaluation episode")
    for algo, report in result["runs"].items():
        speed = report["throughput"]
        cells = [speed["seed_phase_env_steps_per_s"], speed["training_env_steps_per_s"], speed["eval_seconds_per_episode"]]
        print(algo.ljust(10) + "".join(f"{'n/a' if cell is None else f'{cell:.3g}':>12}" for cell in cells))


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    env_name = EnvironmentName(args.env)
    runs = {}
    for algo in args.algos:
        found = zoo_runs(Path(args.log_folder) / algo, str(env_name))
        if not found:
            raise FileNotFoundError(f"No {algo} run of {args.env} in {args.log_folder}/{algo}")
        runs[algo] = found[-1]
    reports = {algo: run_report(run, args.env) for algo, run in runs.items()}
    seed_returns = [value for report in reports.values() for value in report["seed_phase_returns"]]
    task = paper_task_name(args.env) or str(env_name)
    command_line = shlex.join(["python", "benchmarks/pixels.py", *(sys.argv[1:] if argv is None else argv)])
    result = {
        "env": args.env,
        "date": datetime.date.today().isoformat(),
        "machine": machine_summary("cpu"),
        "versions": library_versions(),
        "conditions": args.conditions,
        "training_commands": [command for report in reports.values() for command in report["commands"]],
        "command": command_line,
        "runs": reports,
        "random_actions": {
            "episodes": len(seed_returns),
            "mean": round(float(np.mean(seed_returns)), 1) if seed_returns else None,
            "max": max(seed_returns) if seed_returns else None,
        },
        "published": published(args.env),
    }
    print_tables(result)
    output = args.output or RESULTS_DIR / f"pixels_{task}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    print(f"results written to {output}")


if __name__ == "__main__":
    main()
