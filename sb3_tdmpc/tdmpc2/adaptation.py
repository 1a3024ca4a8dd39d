"""
Adapting a trained multitask TDMPC2 to tasks it has not seen (the TD-MPC2 paper's few-shot fine-tuning): a new model
with one more task-embedding row per new task, every other weight (and the running Q scale) copied, fine-tuned online
on the new tasks, by default the new embedding rows only.
"""

import re
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_tdmpc.common.env_util import id_can_terminate
from sb3_tdmpc.envs.multitask import TaskSpec, make_multitask_vec_env

if TYPE_CHECKING:
    from sb3_tdmpc.tdmpc2.tdmpc2 import TDMPC2

EMBEDDING_KEY = "world_model.task_embedding.weight"
MASKS_KEY = "world_model.action_masks"
FINETUNE_MODES = ("embedding", "all")


def check_adaptation_env(env: VecEnv, tasks: Sequence[TaskSpec]) -> None:
    """The env must number the model's tasks first, as they were, and add at least one task."""
    env_tasks = list(getattr(env, "tasks", []) or [])
    if not hasattr(env, "action_masks") or env_tasks[: len(tasks)] != list(tasks) or len(env_tasks) <= len(tasks):
        raise ValueError(
            f"adapt_to_task needs a multitask VecEnv whose first tasks are the model's {[t.name for t in tasks]} and "
            f"which adds at least one new task; got the tasks {[t.name for t in env_tasks]}. Build it with "
            "sb3_tdmpc.envs.make_multitask_vec_env(new_env_ids, known_tasks=model.tasks), or pass the new env ids."
        )


def new_task_episodic(model: "TDMPC2", tasks: Sequence[TaskSpec]) -> bool | list[bool]:
    """
    The ``episodic`` setting of the adapted model: the trained tasks keep their flags and the new ones get theirs from
    their ids when the model has a termination head; without one (it cannot be added to a trained model) no task is
    episodic, with a warning when a new task can terminate.

    :param model: the trained multitask model
    :param tasks: the adapted env's tasks, the trained ones first
    """
    n_known = len(model.action_masks or [])
    new_flags = [id_can_terminate(task.name) for task in tasks[n_known:]]
    if not model.episodic:
        if any(new_flags):
            warnings.warn(
                f"adapt_to_task: the model has no termination head (episodic=False), so the plans of the new tasks "
                f"{[task.name for task in tasks[n_known:]]} never stop at a termination, even where a task can end.",
                stacklevel=3,
            )
        return False
    return [*(model.task_episodic or [True] * n_known), *new_flags]


def initial_embedding(embedding: th.Tensor, init: str, names: Sequence[str], max_norm: float) -> th.Tensor | None:
    """
    Starting value of a new task's embedding row.

    :param embedding: the trained rows (n_tasks, task_dim)
    :param init: "mean" (of the trained rows, each at its used norm), "random" (a fresh row, as an untrained model's)
        or the name of a trained task (its row)
    :param names: the trained tasks' names
    :param max_norm: the embedding's max norm
    :return: the row (task_dim,), None for "random"
    """
    rows = embedding.detach().clone()
    th.embedding_renorm_(rows, th.arange(rows.shape[0]), max_norm, 2.0)  # the rows as every lookup returns them
    if init == "mean":
        return rows.mean(dim=0)
    if init == "random":
        return None
    if init in names:
        return rows[list(names).index(init)]
    raise ValueError(f"init_embedding={init!r}: use 'mean', 'random' or the name of a trained task, one of {list(names)}.")


def adapted_model(
    model: "TDMPC2",
    env: str | Sequence[str] | VecEnv,
    finetune: str = "embedding",
    init_embedding: str = "mean",
    learning_starts: int | str | None = None,
    seed: int | None = None,
) -> "TDMPC2":
    """
    A copy of the multitask ``model`` for ``env``'s tasks: the same settings and weights, the running Q scale, one more
    embedding row per new task (see :meth:`TDMPC2.adapt_to_task`), fresh optimizers and an empty replay buffer.

    :param model: a trained multitask TDMPC2
    :param env: the new task's env id (or several), or a multitask VecEnv that numbers the model's tasks first
    :param finetune: "embedding" (train the new embedding rows only) or "all" (every network)
    :param init_embedding: start of the new rows: "mean", "random" or a trained task's name (see
        :func:`initial_embedding`)
    :param learning_starts: seed phase on the new tasks (None: the model's setting)
    :param seed: seed of the new model and of the env built from ids (None: the model's)
    :return: the new model, not trained yet
    """
    if not model.multitask:
        raise ValueError(
            "adapt_to_task needs a multitask model (trained on sb3_tdmpc.envs.make_multitask_vec_env): a single-task "
            "model has no task embedding to extend."
        )
    if finetune not in FINETUNE_MODES:
        raise ValueError(f"finetune={finetune!r}: use 'embedding' (the new task embeddings only) or 'all'.")
    tasks = list(model.tasks or [])
    seed = model.seed if seed is None else seed
    if isinstance(env, str) or (isinstance(env, Sequence) and all(isinstance(e, str) for e in env)):
        env = make_multitask_vec_env([env] if isinstance(env, str) else list(env), seed=seed, known_tasks=tasks)
    if not isinstance(env, VecEnv):
        raise ValueError(f"adapt_to_task takes env ids or a multitask VecEnv, got {type(env).__name__}.")
    check_adaptation_env(env, tasks)

    arguments = model.constructor_settings()
    # The trained model's resolved settings that shape its networks and losses hold for the new tasks as well; the
    # discount and the seed phase are resolved for the new tasks.
    arguments.update(episodic=new_task_episodic(model, env.tasks), rho=model.rho, iterations=model.iterations)
    arguments.update(multitask=True, seed=seed)
    if learning_starts is not None:
        arguments["learning_starts"] = learning_starts
    with warnings.catch_warnings():
        # the trained tasks keep the discounts they were trained with (below), whatever their stored time limits say
        for task in tasks:
            warnings.filterwarnings("ignore", message=f".*task {re.escape(task.name)} has no time limit", category=UserWarning)
        new = type(model)(env=env, **arguments)
    if model.task_gammas is not None and new.task_gammas is not None:
        new.task_gammas[: len(tasks)] = model.task_gammas  # the trained tasks keep the discount they were trained with
        new.policy.planner_config = new.planner_config()

    state = model.policy.state_dict()
    new_state = new.policy.state_dict()
    embedding = new_state[EMBEDDING_KEY].clone()
    embedding[: len(tasks)] = state[EMBEDDING_KEY]
    max_norm = new.policy.world_model.task_embedding.max_norm  # type: ignore[union-attr]
    start = initial_embedding(state[EMBEDDING_KEY], init_embedding, [t.name for t in tasks], float(max_norm))
    if start is not None:
        embedding[len(tasks) :] = start
    state[EMBEDDING_KEY] = embedding
    state[MASKS_KEY] = new_state[MASKS_KEY]  # the new tasks' action masks come from the env
    new.policy.load_state_dict(state)
    new.set_trainable("task_embedding" if finetune == "embedding" else "all")
    return new
