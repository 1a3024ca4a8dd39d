"""DeepMind Control Suite tasks through shimmy, with the TD-MPC2 paper's protocol."""

from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_tdmpc.envs.wrappers import ActionRepeat

INSTALL_HINT = "pip install sb3-tdmpc[envs]"

# Action repeat of the dmc/ ids (the TD-MPC2 paper's protocol, under which its published curves were run).
PAPER_ACTION_REPEAT = 2
# Action repeat of the official TD-MPC code per domain (its cfgs/tasks/*.yaml), and on every other domain.
TDMPC_DOMAIN_ACTION_REPEAT = {"cartpole": 8, "walker": 2, "finger": 2, "humanoid": 2, "dog": 2}
TDMPC_DEFAULT_ACTION_REPEAT = 4


def tdmpc_action_repeat(task: str) -> int:
    """
    :param task: paper task name, e.g. ``"cup-catch"``
    :return: the action repeat of the official TD-MPC code on that task's domain (``"cup-catch"``: 4)
    """
    return TDMPC_DOMAIN_ACTION_REPEAT.get(task.split("-")[0], TDMPC_DEFAULT_ACTION_REPEAT)


def _restore_numpy_in1d() -> None:
    """
    dm_control 1.0.28 (the release that matches metaworld's mujoco 3.3.0 pin) calls ``np.in1d`` in the quadruped
    domain; NumPy 2.4 removed that alias of ``np.isin``. Put it back so quadruped tasks build on any NumPy.
    """
    if not hasattr(np, "in1d"):
        np.in1d = np.isin  # type: ignore[attr-defined]


def make_dmc_env(
    domain: str,
    task: str,
    action_repeat: int = PAPER_ACTION_REPEAT,
    render_mode: str | None = None,
    render_kwargs: dict[str, Any] | None = None,
    task_kwargs: dict[str, Any] | None = None,
) -> gym.Env:
    """
    Build a DMControl task: shimmy's Gymnasium env, ``action_repeat`` simulator steps per agent step,
    the Dict observation flattened into one float32 vector (keys in the Dict space's order) and a float32
    action space (like the Gymnasium MuJoCo tasks; dm_control declares float64).

    The suite's own time limit (1000 simulator steps for the registered tasks) ends the episodes;
    with action repeat 2 that is 500 agent steps, the ``max_episode_steps`` of the registered ids.

    :param domain: dm_control domain name, e.g. ``"walker"`` or ``"ball_in_cup"``.
    :param task: dm_control task name, e.g. ``"walk"`` or ``"swingup_sparse"``.
    :param action_repeat: Simulator steps per agent step (rewards are summed).
    :param render_mode: Gymnasium render mode (``"rgb_array"``, ``"human"``, ...); use ``MUJOCO_GL=egl`` headless.
    :param render_kwargs: Passed to dm_control's ``physics.render`` (``width``, ``height``, ``camera_id``).
    :param task_kwargs: Passed to ``dm_control.suite.load`` (e.g. ``{"random": 0}``).
    :return: the wrapped environment
    """
    try:
        from dm_control import suite
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as error:
        raise ModuleNotFoundError(
            f"DMControl task {domain}-{task} needs dm_control and shimmy, which are not installed: {INSTALL_HINT}"
        ) from error

    _restore_numpy_in1d()
    dm_env = suite.load(domain_name=domain, task_name=task, task_kwargs=task_kwargs)
    env: gym.Env = DmControlCompatibilityV0(dm_env, render_mode=render_mode, render_kwargs=render_kwargs)
    env = ActionRepeat(env, action_repeat)
    env = gym.wrappers.FlattenObservation(env)
    assert isinstance(env.observation_space, spaces.Box) and isinstance(env.action_space, spaces.Box)
    float32_obs_space = spaces.Box(-np.inf, np.inf, shape=env.observation_space.shape, dtype=np.float32)
    env = gym.wrappers.TransformObservation(env, partial(np.asarray, dtype=np.float32), float32_obs_space)
    low, high = env.action_space.low, env.action_space.high
    float32_action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    return gym.wrappers.TransformAction(env, partial(np.asarray, dtype=np.float64), float32_action_space)
