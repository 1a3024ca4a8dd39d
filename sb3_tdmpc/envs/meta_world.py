"""Meta-World v3 tasks with the TD-MPC2 paper's protocol, from the MT1 benchmark or from one of the multitask ones."""

import functools
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator

from sb3_tdmpc.envs.wrappers import ActionRepeat, MetaWorldAdapter

INSTALL_HINT = "pip install sb3-tdmpc[envs]"
MULTITASK_BENCHMARKS = ("MT10", "MT25", "MT50")


@functools.lru_cache(maxsize=4)
def multitask_benchmark(name: str, seed: int | None) -> Any:
    """
    One of metaworld's multitask benchmarks (``metaworld.MT10`` ...), built once per process: its 50 goals per task
    take seconds to sample, and every env column of a task group shares them.

    :param name: "MT10", "MT25" or "MT50"
    :param seed: seed of the goal sampling (None: random goals, shared within this process)
    """
    import metaworld

    return getattr(metaworld, name)(seed=seed)


def make_metaworld_env(
    task: str,
    action_repeat: int = 2,
    episode_steps: int = 100,
    render_mode: str | None = None,
    benchmark: str = "MT1",
    **mt1_kwargs: Any,
) -> gym.Env:
    """
    Build a Meta-World v3 task: the goal is observable and changes at every reset (one of the
    benchmark's 50 goals of the task), ``action_repeat`` simulator steps per agent step, ``episode_steps`` agent steps
    per episode, float32 observations and ``info["is_success"]`` (see :class:`MetaWorldAdapter`).

    :param task: Meta-World v3 task name, e.g. ``"reach-v3"``.
    :param action_repeat: Simulator steps per agent step (rewards are summed).
    :param episode_steps: Agent steps per episode (the time limit is ``episode_steps * action_repeat`` simulator steps).
    :param render_mode: Gymnasium render mode; use ``MUJOCO_GL=egl`` headless.
    :param benchmark: where the task and its goals come from: "MT1" (``gym.make("Meta-World/MT1", ...)``, the
        single-task ids) or one of metaworld's multitask benchmarks, "MT10", "MT25", "MT50" (``metaworld.MT10(seed)``:
        its env class and its goals of this task, as in ``mt/mw-mt10-v3``)
    :param mt1_kwargs: Other keyword arguments: ``seed`` (of the goal sampling) and those of the env class
        (``camera_name``, ``width``, ...); with "MT1", those of ``gym.make("Meta-World/MT1", ...)``.
    :return: the wrapped environment
    """
    try:
        import metaworld  # (registers "Meta-World/MT1")
    except ImportError as error:
        raise ModuleNotFoundError(f"Meta-World task {task} needs metaworld, which is not installed: {INSTALL_HINT}") from error
    if benchmark != "MT1":
        env = make_benchmark_task(metaworld, benchmark, task, episode_steps * action_repeat, render_mode, **mt1_kwargs)
        return MetaWorldAdapter(ActionRepeat(env, action_repeat))

    # The entry point of "Meta-World/MT1", called directly: a nested gym.make would make the wrappers report the
    # inner spec ("Meta-World/MT1", 200 steps) where SB3 and TDMPC2 must read ours (our id, 100 agent steps).
    entry_point = gym.spec("Meta-World/MT1").entry_point
    make_mt1 = entry_point if callable(entry_point) else load_env_creator(entry_point)
    env = make_mt1(env_name=task, max_episode_steps=episode_steps * action_repeat, render_mode=render_mode, **mt1_kwargs)
    env = ActionRepeat(env, action_repeat)
    return MetaWorldAdapter(env)


def make_benchmark_task(
    metaworld: Any, benchmark: str, task: str, max_episode_steps: int, render_mode: str | None, **kwargs: Any
) -> gym.Env:
    """
    One task of a metaworld multitask benchmark, wrapped as metaworld's own ``make_mt_envs`` wraps it: the benchmark's
    env class, a time limit, a new goal among the benchmark's goals of this task at every reset.

    :param metaworld: the metaworld module
    :param benchmark: "MT10", "MT25" or "MT50"
    :param task: Meta-World v3 task name, one of the benchmark's
    :param max_episode_steps: time limit in simulator steps
    :param render_mode: Gymnasium render mode
    :param kwargs: ``seed`` of the benchmark's goals, and keyword arguments of the env class
    """
    if benchmark not in MULTITASK_BENCHMARKS:
        raise ValueError(
            f"benchmark={benchmark!r}: use 'MT1' or one of metaworld's multitask benchmarks {MULTITASK_BENCHMARKS}."
        )
    tasks_of = multitask_benchmark(benchmark, kwargs.pop("seed", None))
    if task not in tasks_of.train_classes:
        raise ValueError(f"{task} is not a task of Meta-World {benchmark}, whose tasks are {list(tasks_of.train_classes)}.")
    env = tasks_of.train_classes[task](render_mode=render_mode, **kwargs)
    env = gym.wrappers.TimeLimit(env, max_episode_steps)
    goals = [goal for goal in tasks_of.train_tasks if goal.env_name == task]
    return metaworld.RandomTaskSelectWrapper(env, goals)
