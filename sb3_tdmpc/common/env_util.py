"""Quantities TD-MPC2 derives from the environment: episode length, discount, whether episodes terminate."""

import warnings

import gymnasium as gym
from stable_baselines3.common.vec_env import VecEnv

from sb3_tdmpc.envs.multitask import TaskSpec

DEFAULT_EPISODE_LENGTH = 1000

# Environment id prefixes whose episodes only end by time limit (the paper's DMControl / Meta-World protocol,
# and Gymnasium tasks without a termination condition). Everything else gets a termination head by default.
NON_TERMINATING_ID_PREFIXES = (
    "dm_control/",
    "dmc/",
    "Meta-World/",
    "mw/",
    "sb3_tdmpc/",
    "Pendulum-",
    "HalfCheetah-",
    "Swimmer-",
    "Reacher-",
    "Pusher-",
)


def _first_spec(env: VecEnv):
    try:
        return env.get_attr("spec", indices=[0])[0]
    except AttributeError:
        return None


def episode_length(env: VecEnv | None) -> int:
    """
    Time limit of the environment's episodes (``spec.max_episode_steps``), or 1000 with a warning when unknown.

    :param env: the vectorized environment
    :return: episode length in agent steps
    """
    spec = _first_spec(env) if env is not None else None
    if spec is not None and spec.max_episode_steps:
        return int(spec.max_episode_steps)
    warnings.warn(
        f"TDMPC2 could not read the episode length from the environment (no spec.max_episode_steps); using "
        f"{DEFAULT_EPISODE_LENGTH} for the discount and the seed phase. Pass gamma=<float> and learning_starts=<int> "
        "to set them explicitly."
    )
    return DEFAULT_EPISODE_LENGTH


def is_gymnasium_mujoco(env: VecEnv | None) -> bool:
    """
    Whether the environment is one of Gymnasium's MuJoCo tasks (HalfCheetah, Hopper, InvertedPendulum...), on which
    the official TD-MPC2 code caps the discount at 0.99 and uses ``rho`` 0.7.

    :param env: the vectorized environment
    """
    return _is_mujoco_spec(_first_spec(env) if env is not None else None)


def _is_mujoco_spec(spec: gym.envs.registration.EnvSpec | None) -> bool:
    entry_point = getattr(spec, "entry_point", None)
    return isinstance(entry_point, str) and entry_point.startswith("gymnasium.envs.mujoco")


def task_discount(task: TaskSpec) -> float:
    """
    The "auto" discount of one task of a multitask env, as for a single-task env: the heuristic of
    :func:`discount_from_episode_length` from the task's time limit (1000 with a warning when it has none), capped at
    0.99 on Gymnasium's MuJoCo tasks.

    :param task: the task (its env id and time limit)
    """
    length = task.episode_length
    if not length:
        warnings.warn(
            f"TDMPC2: task {task.name} has no time limit (spec.max_episode_steps); using {DEFAULT_EPISODE_LENGTH} for "
            "its discount. Pass gamma=<float> to set the discount of every task explicitly."
        )
        length = DEFAULT_EPISODE_LENGTH
    spec = gym.registry.get(task.name)  # None for a task that is not a registered id
    return discount_from_episode_length(length, high=0.99 if _is_mujoco_spec(spec) else 0.995)


def env_id(env: VecEnv | None) -> str | None:
    """Registered id of the environment, if any."""
    spec = _first_spec(env) if env is not None else None
    return None if spec is None else spec.id


def can_terminate(env: VecEnv | None) -> bool:
    """
    Default of ``episodic="auto"``: True unless the environment id is known to end episodes only by time limit.

    :param env: the vectorized environment
    """
    return id_can_terminate(env_id(env))


def id_can_terminate(name: str | None) -> bool:
    """
    :param name: an environment id (None: unknown)
    :return: False when the id is known to end episodes only by time limit (``NON_TERMINATING_ID_PREFIXES``)
    """
    return name is None or not name.startswith(NON_TERMINATING_ID_PREFIXES)


def discount_from_episode_length(length: int, denominator: float = 5.0, low: float = 0.95, high: float = 0.995) -> float:
    """
    TD-MPC2's discount heuristic: ``clip((T / 5 - 1) / (T / 5), 0.95, 0.995)``.

    :param length: episode length T
    :param denominator: the 5 of the formula
    :param low: lowest discount
    :param high: highest discount
    """
    frac = length / denominator
    return float(min(max((frac - 1) / frac, low), high))
