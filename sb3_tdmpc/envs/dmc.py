"""DeepMind Control Suite tasks through shimmy, with the TD-MPC2 paper's protocol, from states or from pixels."""

import os
import sys
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_tdmpc.envs.wrappers import ActionRepeat, PixelObservation

INSTALL_HINT = "pip install sb3-tdmpc[envs]"

# Action repeat of the dmc/ ids (the TD-MPC2 paper's protocol, under which its published curves were run).
PAPER_ACTION_REPEAT = 2
# Action repeat of the official TD-MPC code per domain (its cfgs/tasks/*.yaml), and on every other domain.
TDMPC_DOMAIN_ACTION_REPEAT = {"cartpole": 8, "walker": 2, "finger": 2, "humanoid": 2, "dog": 2}
TDMPC_DEFAULT_ACTION_REPEAT = 4
# Pixel protocol of the dmc/<task>-pixels-v0 ids (TD-MPC2: 64x64 RGB, the last 3 frames; TD-MPC renders 84x84).
PAPER_RENDER_SIZE = 64
PAPER_FRAME_STACK = 3
TDMPC_RENDER_SIZE = 84
# Camera of both papers' pixel observations per domain (quadruped: the one that follows the body), 0 elsewhere.
DOMAIN_CAMERA_ID = {"quadruped": 2}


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
    env = ActionRepeat(_load_suite_task(domain, task, render_mode, render_kwargs, task_kwargs), action_repeat)
    env = gym.wrappers.FlattenObservation(env)
    assert isinstance(env.observation_space, spaces.Box) and isinstance(env.action_space, spaces.Box)
    float32_obs_space = spaces.Box(-np.inf, np.inf, shape=env.observation_space.shape, dtype=np.float32)
    env = gym.wrappers.TransformObservation(env, partial(np.asarray, dtype=np.float32), float32_obs_space)
    return _float32_actions(env)


def make_dmc_pixels_env(
    domain: str,
    task: str,
    action_repeat: int = PAPER_ACTION_REPEAT,
    render_size: int = PAPER_RENDER_SIZE,
    frame_stack: int = PAPER_FRAME_STACK,
    camera_id: int | None = None,
    task_kwargs: dict[str, Any] | None = None,
    render_mode: str | None = None,
) -> gym.Env:
    """
    Build a DMControl task observed from pixels, by default at the TD-MPC2 paper's protocol: after every agent step
    (``action_repeat`` simulator steps) a ``render_size`` x ``render_size`` RGB frame is rendered, and the observation
    is the last ``frame_stack`` frames concatenated channel-first, oldest first, as uint8: shape
    ``(3 * frame_stack, render_size, render_size)``. At reset the first frame fills the stack (as both papers do).
    TD-MPC renders 84x84 (``render_size=84``) at its own per-domain action repeat (:func:`tdmpc_action_repeat`).

    Rendering needs an OpenGL backend; headless machines use EGL (``MUJOCO_GL=egl``), which is the default set here on
    Linux when ``MUJOCO_GL`` is unset (it must be set before dm_control is first imported to take effect).

    :param domain: dm_control domain name, e.g. ``"walker"``
    :param task: dm_control task name, e.g. ``"walk"``
    :param action_repeat: Simulator steps per agent step (rewards are summed)
    :param render_size: Height and width of the frames in pixels
    :param frame_stack: Frames per observation
    :param camera_id: Camera rendered; None: both papers' choice (2 on quadruped, which follows the body; else 0)
    :param task_kwargs: Passed to ``dm_control.suite.load`` (e.g. ``{"random": 0}``)
    :param render_mode: None or ``"rgb_array"`` (``render()`` returns the newest frame, ``(render_size, render_size, 3)``)
    :return: the wrapped environment
    """
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"The pixel ids render rgb_array frames; render_mode={render_mode!r} is not supported.")
    if isinstance(render_size, bool) or not isinstance(render_size, int | np.integer) or render_size < 1:
        raise ValueError(f"render_size must be an integer >= 1 (pixels), got {render_size!r}.")
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    camera = DOMAIN_CAMERA_ID.get(domain, 0) if camera_id is None else camera_id
    render_kwargs = {"height": int(render_size), "width": int(render_size), "camera_id": camera}
    env = ActionRepeat(_load_suite_task(domain, task, "rgb_array", render_kwargs, task_kwargs), action_repeat)
    return _float32_actions(PixelObservation(env, frame_stack))


def _load_suite_task(
    domain: str,
    task: str,
    render_mode: str | None,
    render_kwargs: dict[str, Any] | None,
    task_kwargs: dict[str, Any] | None,
) -> gym.Env:
    """:return: shimmy's Gymnasium env of ``dm_control.suite.load(domain, task)``, with a clear error without dm_control"""
    try:
        from dm_control import suite
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as error:
        raise ModuleNotFoundError(
            f"DMControl task {domain}-{task} needs dm_control and shimmy, which are not installed: {INSTALL_HINT}"
        ) from error

    _restore_numpy_in1d()
    dm_env = suite.load(domain_name=domain, task_name=task, task_kwargs=task_kwargs)
    return DmControlCompatibilityV0(dm_env, render_mode=render_mode, render_kwargs=render_kwargs)


def _float32_actions(env: gym.Env) -> gym.Env:
    """A float32 action space (like the Gymnasium MuJoCo tasks; dm_control declares float64)."""
    assert isinstance(env.action_space, spaces.Box)
    low, high = env.action_space.low, env.action_space.high
    float32_action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    return gym.wrappers.TransformAction(env, partial(np.asarray, dtype=np.float64), float32_action_space)
