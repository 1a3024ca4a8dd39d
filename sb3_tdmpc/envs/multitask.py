"""
Several tasks in one SB3 ``VecEnv``, as TD-MPC2's multitask setting needs them: every env column runs one task, the
observations are zero-padded to the largest observation dimension and the actions to the largest action dimension.

Every column observes ``{"observation": <padded Box>, "task": <task index, Discrete(n_tasks)>}``, so the task travels
with the observation through ``Monitor``, ``VecNormalize`` (give it ``norm_obs_keys=["observation"]``: it only
normalizes Box keys), the replay buffer, ``predict`` and ``evaluate_policy``. Actions are in ``[-1, 1]``; the first
``action_dim`` entries of a task are rescaled to its own Box bounds and the padded entries are ignored.
``info["task"]`` names the column's task.
"""

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

OBSERVATION_KEY = "observation"
TASK_KEY = "task"

# Registered task groups (``mt/<group>-v0``): the tasks of each, one env column (or n_envs columns) per task.
MULTITASK_GROUPS: dict[str, tuple[str, ...]] = {
    "mt/dmc-cartpole-v0": (
        "dmc/cartpole-balance-v0",
        "dmc/cartpole-balance-sparse-v0",
        "dmc/cartpole-swingup-v0",
        "dmc/cartpole-swingup-sparse-v0",
    ),
    "mt/dmc-walker-v0": ("dmc/walker-stand-v0", "dmc/walker-walk-v0", "dmc/walker-run-v0"),
    # four embodiments: observations 5, 3, 6 and 17 dimensions, actions 1, 1, 2 and 6
    "mt/dmc-mixed-v0": ("dmc/cartpole-swingup-v0", "dmc/pendulum-swingup-v0", "dmc/reacher-easy-v0", "dmc/cheetah-run-v0"),
    # Meta-World MT10 (metaworld.MT10's tasks and goals, the mw/ protocol: action repeat 2, 100 agent steps)
    "mt/mw-mt10-v3": tuple(
        f"mw/{task}-v3"
        for task in (
            "reach",
            "push",
            "pick-place",
            "door-open",
            "drawer-open",
            "drawer-close",
            "button-press-topdown",
            "peg-insert-side",
            "window-open",
            "window-close",
        )
    ),
}
# Keyword arguments of every task's gym.make in a group (the user's env_kwargs are added to them).
MULTITASK_GROUP_ENV_KWARGS: dict[str, dict[str, Any]] = {"mt/mw-mt10-v3": {"benchmark": "MT10"}}


def group_env_kwargs(group: str, env_kwargs: dict[str, Any] | None = None) -> dict[str, dict[str, Any]] | None:
    """
    :param group: an ``mt/`` group id
    :param env_kwargs: keyword arguments for every task of the group (the zoo's ``env_kwargs``)
    :return: ``make_multitask_vec_env``'s ``env_kwargs`` of the group (per task), None when there are none
    """
    kwargs = {**MULTITASK_GROUP_ENV_KWARGS.get(group, {}), **(env_kwargs or {})}
    return {task: dict(kwargs) for task in MULTITASK_GROUPS[group]} if kwargs else None


def refuse_single_env(group: str, **_: Any) -> gym.Env:
    """Entry point of the ``mt/`` ids: a group of tasks is a VecEnv, not one env."""
    raise ValueError(
        f"{group} is a group of tasks {MULTITASK_GROUPS[group]}, which runs as one VecEnv with a column per task: "
        f"build it with sb3_tdmpc.envs.make_multitask_vec_env(MULTITASK_GROUPS[{group!r}], "
        f"env_kwargs=group_env_kwargs({group!r})) (from sb3_tdmpc.envs.multitask), or train it with "
        f"python -m sb3_tdmpc.train --env {group} (n_envs is per task there)."
    )


@dataclass(frozen=True)
class TaskSpec:
    """
    One task of a multitask env.

    :param name: the env id it is built from
    :param obs_dim: its own observation dimension (before padding)
    :param action_dim: its own action dimension (before padding)
    :param episode_length: its time limit in agent steps (``spec.max_episode_steps``), None when it has none
    """

    name: str
    obs_dim: int
    action_dim: int
    episode_length: int | None


class PaddedTaskEnv(gym.Wrapper):
    """
    One task of a multitask env: its observation zero-padded to ``obs_dim`` and tagged with the task index, its
    action taken from the first entries of a ``[-1, 1]^action_dim`` action (rescaled to the task's bounds).

    :param env: the task's env (1-D Box observations, bounded Box actions)
    :param task_index: index of the task in its multitask env
    :param n_tasks: number of tasks
    :param obs_dim: padded observation dimension (at least the task's)
    :param action_dim: padded action dimension (at least the task's)
    :param task_name: the task's name in ``info["task"]`` (default: its env id)
    """

    def __init__(
        self, env: gym.Env, task_index: int, n_tasks: int, obs_dim: int, action_dim: int, task_name: str | None = None
    ):
        super().__init__(env)
        self.task_index = task_index
        self.task_name = task_name or str(env.spec.id if env.spec is not None else task_index)
        check_task_spaces(env, self.task_name)
        if env.observation_space.shape[0] > obs_dim or env.action_space.shape[0] > action_dim:
            raise ValueError(
                f"task {self.task_name}: its observation ({env.observation_space.shape[0]}) or action "
                f"({env.action_space.shape[0]}) dimension exceeds the padded one ({obs_dim}, {action_dim})."
            )
        self.task_obs_dim = int(env.observation_space.shape[0])
        self.task_action_dim = int(env.action_space.shape[0])
        self._low, self._high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        self.observation_space = spaces.Dict(
            {
                OBSERVATION_KEY: spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32),
                TASK_KEY: spaces.Discrete(n_tasks),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(action_dim,), dtype=np.float32)

    def _padded(self, observation: np.ndarray) -> dict[str, Any]:
        padded = np.zeros(self.observation_space[OBSERVATION_KEY].shape, dtype=np.float32)
        padded[: self.task_obs_dim] = observation
        return {OBSERVATION_KEY: padded, TASK_KEY: self.task_index}

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        return self._padded(observation), {**info, "task": self.task_name}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        own = np.clip(np.asarray(action, dtype=np.float64)[: self.task_action_dim], -1.0, 1.0)
        scaled = self._low + (own + 1.0) * 0.5 * (self._high - self._low)
        observation, reward, terminated, truncated, info = self.env.step(scaled.astype(self.env.action_space.dtype))
        return self._padded(observation), reward, terminated, truncated, {**info, "task": self.task_name}


def is_multitask_space(observation_space: spaces.Space | None) -> bool:
    """
    Whether the observations are those of :func:`make_multitask_vec_env`: a Dict of exactly a 1-D ``"observation"`` Box
    and a ``"task"`` Discrete.
    """
    return (
        isinstance(observation_space, spaces.Dict)
        and set(observation_space.spaces) == {OBSERVATION_KEY, TASK_KEY}
        and isinstance(observation_space[OBSERVATION_KEY], spaces.Box)
        and len(observation_space[OBSERVATION_KEY].shape) == 1
        and isinstance(observation_space[TASK_KEY], spaces.Discrete)
    )


def check_task_spaces(env: gym.Env, name: str) -> None:
    """A task of a multitask env needs a 1-D Box observation and a bounded 1-D Box action space."""
    obs_space, action_space = env.observation_space, env.action_space
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
        raise ValueError(
            f"multitask task {name}: observations must be a 1-D Box, got {obs_space}; wrap it in "
            "gymnasium.wrappers.FlattenObservation (e.g. wrapper_class=...) or use the dmc/ and mw/ ids, which are flat."
        )
    if not (isinstance(action_space, spaces.Box) and len(action_space.shape) == 1):
        raise ValueError(f"multitask task {name}: actions must be a 1-D Box, got {action_space}.")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise ValueError(f"multitask task {name}: the action bounds must be finite to rescale [-1, 1] to them.")


class MultitaskVecEnv(VecEnvWrapper):
    """
    A VecEnv of several tasks, one per env column (see the module docstring); it steps the VecEnv it wraps
    unchanged and adds what a multitask learner needs to know about the tasks.

    :param venv: VecEnv of :class:`PaddedTaskEnv` columns
    :param tasks: the tasks, in task-index order
    :param column_tasks: task index of every env column, shape ``(num_envs,)``
    """

    def __init__(self, venv: VecEnv, tasks: Sequence[TaskSpec], column_tasks: np.ndarray):
        super().__init__(venv)
        self.tasks = list(tasks)
        self.column_tasks = np.asarray(column_tasks, dtype=np.int64)

    @property
    def task_names(self) -> list[str]:
        return [task.name for task in self.tasks]

    def action_masks(self) -> np.ndarray:
        """:return: ``(n_tasks, action_dim)``, 1.0 on each task's own action entries, 0.0 on its padding"""
        masks = np.zeros((len(self.tasks), self.action_space.shape[0]), dtype=np.float32)
        for index, task in enumerate(self.tasks):
            masks[index, : task.action_dim] = 1.0
        return masks

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        return self.venv.step_wait()


def make_multitask_vec_env(
    env_ids: Sequence[str],
    n_envs_per_task: int = 1,
    seed: int | None = None,
    env_kwargs: dict[str, dict[str, Any]] | None = None,
    monitor_dir: str | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    wrapper_class: Callable[[gym.Env], gym.Env] | None = None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    known_tasks: Sequence[TaskSpec] = (),
) -> MultitaskVecEnv:
    """
    Build one VecEnv over several tasks, ``n_envs_per_task`` columns each (task ``i`` in columns
    ``i * n_envs_per_task .. (i + 1) * n_envs_per_task - 1``), as SB3's ``make_vec_env`` builds one over a single
    task: every column is ``gym.make(env_id, **env_kwargs[env_id])``, wrapped in ``Monitor`` (the task's own return
    and length), then ``wrapper_class``, then padded (:class:`PaddedTaskEnv`).

    :param env_ids: the tasks, at least 2 distinct gymnasium ids
    :param n_envs_per_task: env columns per task
    :param seed: seed of the first column (column ``k`` gets ``seed + k``), as in ``make_vec_env``
    :param env_kwargs: keyword arguments of ``gym.make`` per env id
    :param monitor_dir: folder of the Monitor files (``<column>.monitor.csv``), None for none
    :param monitor_kwargs: keyword arguments of ``Monitor`` (e.g. ``info_keywords=("is_success",)``)
    :param wrapper_class: applied to each task's env after Monitor, before padding
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``
    :param vec_env_kwargs: keyword arguments of ``vec_env_cls``
    :param known_tasks: tasks a multitask model was trained on (``model.tasks``), given to adapt it to the tasks of
        ``env_ids`` (:meth:`~sb3_tdmpc.TDMPC2.adapt_to_task`): they keep the first task indices and the padded
        dimensions, get no env column, and ``env_ids`` are numbered after them
    :return: the multitask VecEnv
    """
    env_ids = list(env_ids)
    known_tasks = list(known_tasks)
    known_names = [task.name for task in known_tasks]
    if len(env_ids) + len(known_tasks) < 2 or len(set(env_ids + known_names)) != len(env_ids) + len(known_tasks):
        raise ValueError(
            f"make_multitask_vec_env needs at least 2 distinct tasks, got {env_ids}"
            + (f" after the known tasks {known_names}." if known_tasks else ".")
        )
    if not env_ids:
        raise ValueError("make_multitask_vec_env needs at least one env id to build env columns for.")
    if isinstance(n_envs_per_task, bool) or not isinstance(n_envs_per_task, int) or n_envs_per_task < 1:
        raise ValueError(f"n_envs_per_task must be an integer >= 1, got {n_envs_per_task!r}.")
    env_kwargs = env_kwargs or {}
    unknown = set(env_kwargs) - set(env_ids)
    if unknown:
        raise ValueError(f"env_kwargs has entries for {sorted(unknown)}, which are not among the tasks {env_ids}.")

    def build(env_id: str) -> gym.Env:
        env = gym.make(env_id, **env_kwargs.get(env_id, {}))
        return wrapper_class(env) if wrapper_class is not None else env

    tasks = list(known_tasks)
    for env_id in env_ids:
        probe = build(env_id)  # the task's own spaces and time limit, before any column is built
        check_task_spaces(probe, env_id)
        length = probe.spec.max_episode_steps if probe.spec is not None else None
        tasks.append(TaskSpec(env_id, int(probe.observation_space.shape[0]), int(probe.action_space.shape[0]), length))
        probe.close()
    obs_dim = max(task.obs_dim for task in tasks)
    action_dim = max(task.action_dim for task in tasks)
    if known_tasks:
        known_obs_dim, known_action_dim = max(t.obs_dim for t in known_tasks), max(t.action_dim for t in known_tasks)
        if (obs_dim, action_dim) != (known_obs_dim, known_action_dim):
            raise ValueError(
                f"tasks {env_ids} have observations of up to {obs_dim} or actions of up to {action_dim} dimensions, "
                f"more than the known tasks' padded {known_obs_dim} and {known_action_dim}: a trained model's input and "
                "output sizes are fixed, so a new task must fit in them."
            )
    column_tasks = np.repeat(np.arange(len(known_tasks), len(tasks)), n_envs_per_task)

    def make_column(column: int, task_index: int) -> Callable[[], gym.Env]:
        def thunk() -> gym.Env:
            env_id = tasks[task_index].name
            env = gym.make(env_id, **env_kwargs.get(env_id, {}))
            path = None if monitor_dir is None else f"{monitor_dir}/{column}"
            env = Monitor(env, filename=path, **(monitor_kwargs or {}))
            if wrapper_class is not None:
                env = wrapper_class(env)
            padded = PaddedTaskEnv(env, task_index, len(tasks), obs_dim, action_dim, task_name=env_id)
            if seed is not None:
                padded.action_space.seed(seed + column)
            return padded

        return thunk

    if monitor_dir is not None:
        os.makedirs(monitor_dir, exist_ok=True)
    vec_env_cls = vec_env_cls or DummyVecEnv
    venv = vec_env_cls([make_column(column, int(task)) for column, task in enumerate(column_tasks)], **(vec_env_kwargs or {}))
    venv.seed(seed)
    return MultitaskVecEnv(venv, tasks, column_tasks)
