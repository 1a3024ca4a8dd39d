"""Meta-World v3 MT1 tasks with the TD-MPC2 paper's protocol."""

from typing import Any

import gymnasium as gym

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

    env = gym.make(
        "Meta-World/MT1",
        env_name=task,
        max_episode_steps=episode_steps * action_repeat,
        render_mode=render_mode,
        # Our registered id gets the env checker; checking the raw env only warns about its goal bounds.
        disable_env_checker=True,
        **mt1_kwargs,
    )
    env = ActionRepeat(env, action_repeat)
    return MetaWorldAdapter(env)
