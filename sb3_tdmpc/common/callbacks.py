"""
Callbacks of the zoo commands: evaluation after the updates of the episode under way at the evaluation step where the
model updates after episodes (the official TD-MPC protocol), and per task on a multitask env
(:func:`~sb3_tdmpc.envs.make_multitask_vec_env`); checkpoints whose files a Ctrl-C never separates.
"""

import warnings
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from sb3_tdmpc.common.interrupts import interrupts_deferred
from sb3_tdmpc.envs import paper_task_name


# the model's attribute (saved with it) that holds the evaluations due but not run yet: (vec env steps, num_timesteps,
# updates) at the step each was due
OWED_EVALUATIONS = "owed_evaluations"


def short_task_name(task: str) -> str:
    """:return: the paper's name of a task id (``dmc/walker-walk-v0`` -> ``walker-walk``), else the id itself"""
    return paper_task_name(task) or task


class WholeCheckpointCallback(CheckpointCallback):
    """
    SB3's ``CheckpointCallback``, whose files of one checkpoint (the model, its replay buffer, the VecNormalize
    statistics) are all written before a Ctrl-C (or SIGTERM, see :func:`~sb3_tdmpc.common.interrupts.termination_as_interrupt`)
    that arrives during the save is raised. Each save is atomic on its own; SB3's callback would stop after the model's
    file and leave the checkpoint without its replay buffer. Same arguments as ``CheckpointCallback``.
    """

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq:
            return True
        with interrupts_deferred():
            return super()._on_step()


class EvalAfterUpdatesCallback(EvalCallback):
    """
    SB3's ``EvalCallback``, with the official TD-MPC protocol where the model updates after each episode
    (``train_freq=(n, "episode")``): an evaluation due at step ``S`` (a multiple of ``eval_freq``) then runs after the
    updates of the episode under way at ``S``, i.e. at the start of the first rollout after an update past ``S`` (or at
    the end of training); where no update follows that episode (it ends in the seed phase: SB3 trains once
    ``num_timesteps > learning_starts``), at its end, with the model as it is. The official TD-MPC loop evaluates this
    way, after the training episode that begins at the evaluation step and its updates, if any (so an evaluation due
    in the seed phase measures the untrained model); SB3's ``EvalCallback`` would evaluate before that episode's
    updates, so at the end of the seed phase a model that has not been updated at all. Where the model updates every
    ``n`` steps, the evaluation runs at its step, as SB3's.

    Either way an evaluation is recorded (``evaluations.npz``, the log, the printout) at the step at which it was due,
    as the official code labels its evaluations, and a model that goes on learning (``learn(reset_num_timesteps=False)``)
    keeps its schedule. An evaluation that is due but waits for its updates, or that a stop cuts short, is also kept in
    the model (``model.owed_evaluations``, saved with it), so a run stopped in between (a Ctrl-C, SIGTERM, a checkpoint
    it continues from) still runs it when it continues: after the next updates (at once where the continued model
    finishes an interrupted seed-phase burst first), or, where the model updates every step, before it acts again. When
    a late evaluation asks to stop training (``callback_after_eval``, ``callback_on_new_best``), training stops at the
    next env step. Same arguments as ``EvalCallback``.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        # (vec env steps of the model, num_timesteps, model updates) of each evaluation due but not run yet
        self._pending: list[tuple[int, int, int]] = []
        self._continue_training = True
        # the model's vec env steps before this callback's first call
        self._calls_offset = 0

    def continue_record(self, path: str | Path) -> None:
        """
        Start from the evaluations of an earlier run of the model (its ``evaluations.npz``): they are kept in this
        callback's ``evaluations.npz``, up to the model's step when training starts.

        :param path: the earlier run's ``evaluations.npz``
        """
        with np.load(path) as log:
            self.evaluations_timesteps = log["timesteps"].tolist()
            self.evaluations_results = log["results"].tolist()
            self.evaluations_length = log["ep_lengths"].tolist()
            self.evaluations_successes = log["successes"].tolist() if "successes" in log else []
            self._continue_extra_record(log)

    def _continue_extra_record(self, log: Any) -> None:
        """Subclasses: take what they add to ``evaluations.npz`` from an earlier run's (see :meth:`continue_record`)."""

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self._calls_offset = self.model.num_timesteps // self.model.n_envs - self.n_calls
        kept = sum(step <= self.model.num_timesteps for step in self.evaluations_timesteps)
        for record in self._records():
            del record[kept:]
        # The evaluations an earlier run of the model owed when it stopped, not recorded since and not past its step: each
        # waits for an update after the stop (the updates of the episode under way at its step were not all made), one
        # that finished an interrupted seed-phase burst before this call's first step included.
        last = self.evaluations_timesteps[-1] if self.evaluations_timesteps else -1
        stopped_at = getattr(self.model, "updates_before_learn", self.model._n_updates)
        owed = set()
        for entry in getattr(self.model, OWED_EVALUATIONS, None) or []:
            model_calls, num_timesteps, updates = (int(value) for value in entry)
            if last < num_timesteps <= self.model.num_timesteps:
                owed.add((model_calls, num_timesteps, max(updates, stopped_at)))
        self._pending = sorted(owed | set(self._pending))
        self._store_pending()

    def _store_pending(self) -> None:
        """Keep the evaluations due but not run yet in the model, which saves them (see the class)."""
        setattr(self.model, OWED_EVALUATIONS, [list(entry) for entry in self._pending])

    def _records(self) -> list[list]:
        """:return: the lists that hold one entry per evaluation"""
        records = [self.evaluations_timesteps, self.evaluations_results, self.evaluations_length]
        return records + ([self.evaluations_successes] if self.evaluations_successes else [])

    def _updates_after_episodes(self) -> bool:
        """:return: whether the model updates after episodes (an off-policy ``train_freq`` in episodes)"""
        train_freq = getattr(self.model, "train_freq", None)
        return isinstance(train_freq, TrainFreq) and train_freq.unit == TrainFrequencyUnit.EPISODE

    def _on_step(self) -> bool:
        continue_training, self._continue_training = self._continue_training, True
        model_calls = self.n_calls + self._calls_offset
        if self.eval_freq > 0 and model_calls % self.eval_freq == 0:
            self._pending.append((model_calls, self.num_timesteps, self.model._n_updates))
            self._store_pending()
            if not self._updates_after_episodes():
                return self._run_pending() and continue_training
        return continue_training

    def _run_pending(self, updated_only: bool = False) -> bool:
        """
        Run the evaluations waiting in ``_pending``, first due first, each kept owed until it has run (a stop during an
        evaluation leaves it owed).

        :param updated_only: run only those whose episode has been updated on (the model trained after their step)
        :return: whether training should continue (no evaluation runs after one that stops training)
        """
        continue_training = True
        while self._pending and continue_training:
            model_calls, num_timesteps, updates = self._pending[0]
            if updated_only and not (
                self.num_timesteps > num_timesteps and (self.model._n_updates > updates or self._in_seed_phase())
            ):
                break
            continue_training = self._evaluate_as_due((model_calls, num_timesteps))
            self._pending.pop(0)
            if not continue_training:
                self._pending.clear()
            self._store_pending()
        return continue_training

    def _in_seed_phase(self) -> bool:
        """:return: whether no update followed the episode just ended (SB3 trains once ``num_timesteps > learning_starts``)"""
        return self.model.num_timesteps <= self.model.learning_starts

    def _on_rollout_start(self) -> None:
        # Updates after episodes: the evaluations whose episode has been updated on. Updates every step: an evaluation
        # that a stop cut short, at once (the model continues from that stop, as it was when the evaluation was due).
        if self._pending and not self._run_pending(updated_only=self._updates_after_episodes()):
            self._continue_training = False

    def _on_training_end(self) -> None:
        self._run_pending()

    def _evaluate_as_due(self, due_at: tuple[int, int]) -> bool:
        """
        Run an evaluation, recorded at the step it was due at.

        :param due_at: the model's vec env steps and ``num_timesteps`` at that step
        :return: whether training should continue
        """
        current = (self.n_calls, self.num_timesteps)
        self.n_calls, self.num_timesteps = due_at
        try:
            return self._evaluate()
        finally:
            self.n_calls, self.num_timesteps = current

    def _evaluate(self) -> bool:
        """
        Run the evaluation that is due (``EvalCallback``'s step, whose check ``n_calls % eval_freq == 0`` holds here).

        :return: whether training should continue
        """
        return super()._on_step()


class MultitaskEvalCallback(EvalAfterUpdatesCallback):
    """
    SB3's ``EvalCallback`` that also reports every task of a multitask eval env (its columns say their task in
    ``info["task"]``): ``eval/<task>/mean_reward`` (and ``eval/<task>/success_rate`` where the env reports
    ``is_success``), ``eval/task_mean_reward`` (the mean over tasks), and in ``evaluations.npz`` the task of each
    evaluation episode (``episode_tasks``, indices into ``task_names``). On any other env it is
    :class:`EvalAfterUpdatesCallback`. Same arguments as ``EvalCallback``.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.task_names: list[str] = list(getattr(self.eval_env, "task_names", []))
        if self.task_names and self.n_eval_episodes % self.eval_env.num_envs != 0:
            warnings.warn(
                f"n_eval_episodes={self.n_eval_episodes} is not a multiple of the {self.eval_env.num_envs} columns of "
                "the multitask eval env, so the tasks get different numbers of episodes (evaluate_policy splits the "
                "episodes over the columns); use a multiple for an even evaluation."
            )
        self.evaluations_tasks: list[list[int]] = []
        self._episode_tasks: list[int] = []
        self._task_returns: dict[str, list[float]] = {}
        self._task_successes: dict[str, list[float]] = {}

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        info = locals_["info"]
        if not (self.task_names and locals_["done"] and "task" in info):
            return
        # the episodes evaluate_policy counts, in its order: with a Monitor, those that report "episode"
        if locals_["is_monitor_wrapped"]:
            if "episode" not in info:
                return
            episode_return = float(info["episode"]["r"])
        else:
            episode_return = float(locals_["current_rewards"][locals_["i"]])
        task = info["task"]
        self._episode_tasks.append(self.task_names.index(task))
        name = short_task_name(task)
        self._task_returns.setdefault(name, []).append(episode_return)
        # recorded as the episodes finish, so the values are in the logger when EvalCallback dumps it
        self.logger.record(f"eval/{name}/mean_reward", float(np.mean(self._task_returns[name])))
        means = [np.mean(returns) for returns in self._task_returns.values()]
        self.logger.record("eval/task_mean_reward", float(np.mean(means)))
        if info.get("is_success") is not None:
            self._task_successes.setdefault(name, []).append(float(info["is_success"]))
            self.logger.record(f"eval/{name}/success_rate", float(np.mean(self._task_successes[name])))

    def _continue_extra_record(self, log: Any) -> None:
        if "episode_tasks" in log:
            self.evaluations_tasks = log["episode_tasks"].tolist()

    def _records(self) -> list[list]:
        return super()._records() + ([self.evaluations_tasks] if self.evaluations_tasks else [])

    def _evaluate(self) -> bool:
        self._episode_tasks, self._task_returns, self._task_successes = [], {}, {}
        continue_training = super()._evaluate()
        if self.task_names and self.log_path is not None:
            self.evaluations_tasks.append(self._episode_tasks)
            with np.load(f"{self.log_path}.npz") as saved:
                arrays = dict(saved)
            np.savez(self.log_path, **arrays, episode_tasks=self.evaluations_tasks, task_names=self.task_names)
        return continue_training
