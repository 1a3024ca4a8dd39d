"""Meta-World v3 MT1 tasks with the TD-MPC2 paper's protocol."""

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator

from sb3_tdmpc.envs.wrappers import ActionRepeat, MetaWorldAdapter

INSTALL_HINT = "pip install sb3-tdmpc[envs]"


def make_metaworld_env(
    task: str,
    action_repeat: int = 2,
    episode_steps: int = 100,
    render_mode: str | None = None,
    **mt1_kwargs: Any,
) -> gym.Env:
    """
    Build a Meta-World v3 MT1 task: the goal is observable and changes at every reset (one of the
    benchmark's 50 goals), ``action_repeat`` simulator steps per agent step, ``episode_steps`` agent steps
    per episode, float32 observations and ``info["is_success"]`` (see :class:`MetaWorldAdapter`).

    :param task: Meta-World v3 task name, e.g. ``"reach-v3"``.
    :param action_repeat: Simulator steps per agent step (rewards are summed).
    :param episode_steps: Agent steps per episode (the MT1 time limit is ``episode_steps * action_repeat``).
    :param render_mode: Gymnasium render mode; use ``MUJOCO_GL=egl`` headless.
    :param mt1_kwargs: Other keyword arguments of ``gym.make("Meta-World/MT1", ...)`` (``seed``, ``camera_name``, ...).
    :return: the wrapped environment
    """
    try:
        import metaworld  # noqa: F401  (registers "Meta-World/MT1")
    except ImportError as error:
        raise ModuleNotFoundError(f"Meta-World task {task} needs metaworld, which is not installed: {INSTALL_HINT}") from error

    # The entry point of "Meta-World/MT1", called directly: a nested gym.make would make the wrappers report the
    # inner spec ("Meta-World/MT1", 200 steps) where SB3 and TDMPC2 must read ours (our id, 100 agent steps).
    entry_point = gym.spec("Meta-World/MT1").entry_point
    make_mt1 = entry_point if callable(entry_point) else load_env_creator(entry_point)
    env = make_mt1(env_name=task, max_episode_steps=episode_steps * action_repeat, render_mode=render_mode, **mt1_kwargs)
    env = ActionRepeat(env, action_repeat)
    return MetaWorldAdapter(env)
