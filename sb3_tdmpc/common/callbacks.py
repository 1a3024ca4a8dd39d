"""
Evaluation callbacks of the zoo commands: evaluated after the updates of the step at which an evaluation is due (the
TD-MPC papers' protocol), and per task on a multitask env (:func:`~sb3_tdmpc.envs.make_multitask_vec_env`).
"""

import warnings
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback

from sb3_tdmpc.envs import paper_task_name


def short_task_name(task: str) -> str:
    """:return: the paper's name of a task id (``dmc/walker-walk-v0`` -> ``walker-walk``), else the id itself"""
    return paper_task_name(task) or task


class EvalAfterUpdatesCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that evaluates after the model's updates of the step at which an evaluation is due: at the
    start of the next rollout (SB3 calls the updates between two rollouts), or at the end of training. The official
    TD-MPC and TD-MPC2 code evaluate this way; SB3's ``EvalCallback`` evaluates inside the rollout, before its updates.
    With one update per env step the two differ by one update; with updates after each episode
    (``train_freq=(1, "episode")``, as the official TD-MPC schedule) or a burst of updates at the end of the seed phase,
    SB3's would evaluate a model that has not yet learnt from the episodes collected so far.

    An evaluation is recorded (``evaluations.npz``, the log, the printout) at the step at which it was due, a multiple
    of ``eval_freq`` as with ``EvalCallback``, as the official code labels its evaluations. When the updates come late,
    the evaluation sees them: with ``learning_starts`` a multiple of the episode length and updates after each episode,
    the burst of seed-phase updates follows the first planned episode (SB3 trains once ``num_timesteps >
    learning_starts``), and the evaluation due at ``learning_starts`` runs after it, as in the official TD-MPC code.
    When an evaluation asks to stop training (``callback_after_eval``, ``callback_on_new_best``), training stops at
    the next env step. Same arguments as ``EvalCallback``.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._due_at: tuple[int, int] | None = None  # (n_calls, num_timesteps) of the step the evaluation is due at
        self._continue_training = True

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self._due_at = (self.n_calls, self.num_timesteps)
        continue_training, self._continue_training = self._continue_training, True
        return continue_training

    def _on_rollout_start(self) -> None:
        self._evaluate_if_due()

    def _on_training_end(self) -> None:
        self._evaluate_if_due()

    def _evaluate_if_due(self) -> None:
        if self._due_at is None:
            return
        current = (self.n_calls, self.num_timesteps)
        self.n_calls, self.num_timesteps = self._due_at
        try:
            self._continue_training = self._evaluate()
        finally:
            (self.n_calls, self.num_timesteps), self._due_at = current, None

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

    def _evaluate(self) -> bool:
        self._episode_tasks, self._task_returns, self._task_successes = [], {}, {}
        continue_training = super()._evaluate()
        if self.task_names and self.log_path is not None:
            self.evaluations_tasks.append(self._episode_tasks)
            with np.load(f"{self.log_path}.npz") as saved:
                arrays = dict(saved)
            np.savez(self.log_path, **arrays, episode_tasks=self.evaluations_tasks, task_names=self.task_names)
        return continue_training
