"""
Plumbing shared by ``python -m sb3_tdmpc.train``, ``enjoy`` and ``compare``: this package's algorithms
registered into RL Baselines3 Zoo next to the zoo's own, our env ids registered, and the default
``-conf`` pointed at the yml files shipped in ``sb3_tdmpc/zoo_hyperparams/``.

Hyperparameter search (``-optimize``) uses :func:`sample_tdmpc2_params`. To spread one search over several
machines, give every worker the same Optuna storage and study name; each worker runs its own trials and
the sampler sees all of them::

    # once: a database every machine can reach (PostgreSQL needs `pip install psycopg2-binary`)
    createdb tdmpc2_optuna
    # on each machine (or several times per machine, e.g. one per GPU):
    python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/walker-walk-v0 -optimize \\
        --storage postgresql://user:password@db-host:5432/tdmpc2_optuna --study-name tdmpc2-walker-walk \\
        --n-trials 10 -n 200000 --n-evaluations 4 --sampler tpe --pruner median
    # optional global cap over all workers: --max-total-trials 40

``--storage`` also accepts any SQLAlchemy URL (``mysql://...``, ``sqlite:///optuna.db`` for one machine) and a
``*.log`` path, which the zoo opens as an Optuna journal file (works on a shared NFS folder without a
database server). Train with any finished trial of a study (the search prints the best one's number)::

    python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/walker-walk-v0 \\
        --storage postgresql://user:password@db-host:5432/tdmpc2_optuna --study-name tdmpc2-walker-walk --trial-id 7
"""

import argparse
import os
import re
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import optuna
import rl_zoo3.enjoy
import rl_zoo3.record_video
import rl_zoo3.train
import yaml
from rl_zoo3.callbacks import SaveVecNormalizeCallback
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS, get_wrapper_class
from rl_zoo3.utils import create_test_env as zoo_create_test_env
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import ProgressBarCallback
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_tdmpc import common
from sb3_tdmpc.common.callbacks import MultitaskEvalCallback, WholeCheckpointCallback
from sb3_tdmpc.envs import MULTITASK_GROUPS, make_multitask_vec_env, register_envs
from sb3_tdmpc.envs.multitask import group_env_kwargs
from sb3_tdmpc.run_folders import run_chain

HYPERPARAMS_DIR = Path(__file__).parent / "zoo_hyperparams"
DEFAULT_ALGO = "tdmpc2"

# Keys of a yml entry that set the train command's evaluation (agent steps between evaluations, episodes per
# evaluation) where --eval-freq / --eval-episodes are not given: the papers' protocol of that task.
EVALUATION_KEYS = {"eval_freq": "--eval-freq", "eval_episodes": "--eval-episodes"}

# Packages whose import registers env ids the yml files use (e.g. FetchReach-v4), imported on demand.
OPTIONAL_ENV_PACKAGES = ("gymnasium_robotics",)


def convert_tdmpc2_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn the values an Optuna trial sampled into TDMPC2 keyword arguments (the zoo's ``HYPERPARAMS_CONVERTER``,
    also used by ``--trial-id``).

    :param sampled_params: ``trial.params``
    :return: keyword arguments for ``TDMPC2``
    """
    hyperparams = dict(sampled_params)
    model_size = hyperparams.pop("model_size", None)
    if model_size is not None:
        hyperparams["policy_kwargs"] = dict(model_size=model_size)
    return hyperparams


def sample_tdmpc2_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for TDMPC2, around the published defaults (which are meant to work on every task).

    Samples the learning rate, batch size, planning horizon, number of MPPI samples, model size (1M/5M/19M
    parameters), entropy bonus and the temporal weight ``rho``. See the module docstring for distributed search.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused, part of the zoo's sampler signature)
    :param n_envs: number of training envs (unused)
    :param additional_args: the zoo's extra arguments (unused)
    :return: keyword arguments for ``TDMPC2``
    """
    trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True)
    trial.suggest_categorical("batch_size", [128, 256, 512])
    trial.suggest_int("horizon", 2, 5)
    trial.suggest_categorical("num_samples", [256, 512, 1024])
    trial.suggest_categorical("model_size", [1, 5, 19])
    trial.suggest_float("entropy_coef", 1e-5, 1e-3, log=True)
    trial.suggest_float("rho", 0.4, 0.9)
    return convert_tdmpc2_params(trial.params)


def sample_tdmpc_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for TDMPC, around the official defaults: the learning rate, batch size, longest planning horizon,
    number of MPPI samples and of elites.

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused, part of the zoo's sampler signature)
    :param n_envs: number of training envs (unused)
    :param additional_args: the zoo's extra arguments (unused)
    :return: keyword arguments for ``TDMPC``
    """
    trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True)
    trial.suggest_categorical("batch_size", [256, 512, 1024])
    trial.suggest_int("horizon", 3, 7)
    trial.suggest_categorical("num_samples", [256, 512, 1024])
    trial.suggest_categorical("num_elites", [16, 32, 64])
    return dict(trial.params)


SAMPLERS = {"tdmpc2": sample_tdmpc2_params, "tdmpc": sample_tdmpc_params}
CONVERTERS = {"tdmpc2": convert_tdmpc2_params, "tdmpc": dict}


def package_algorithms() -> dict[str, type[BaseAlgorithm]]:
    """
    :return: every SB3 algorithm exported by ``sb3_tdmpc`` (``__all__``), keyed by lower-case class name
    """
    import sb3_tdmpc

    algorithms = {}
    for name in getattr(sb3_tdmpc, "__all__", ()):
        obj = getattr(sb3_tdmpc, name, None)
        if isinstance(obj, type) and issubclass(obj, BaseAlgorithm):
            algorithms[name.lower()] = obj
    return algorithms


class TDMPCExperimentManager(ExperimentManager):
    """
    RL Baselines3 Zoo's ``ExperimentManager`` as this package's ``train`` command runs it:

    - ``mt/`` task groups are built as one multitask VecEnv (:func:`make_multitask_vec_env`) and evaluated per task
      (:class:`~sb3_tdmpc.common.callbacks.MultitaskEvalCallback`); on other envs the evaluation is
      :class:`~sb3_tdmpc.common.callbacks.EvalAfterUpdatesCallback` (where the model updates after episodes, after the
      updates of the episode under way at the evaluation step);
    - a yml's ``replay_buffer_class`` may name this package's buffers (``HerSequenceReplayBuffer``...);
    - a yml entry's ``eval_freq`` / ``eval_episodes`` are the command's evaluation defaults (taken out of the
      algorithm's arguments, see :func:`zoo_argv`), and the eval env gets the entry's ``env_kwargs``;
    - continuing a run (``-i model.zip``) continues it: the step count goes on (no second seed phase; ``-n`` steps
      more), the replay buffer beside the model is loaded (``replay_buffer.pkl``, or a checkpoint's
      ``rl_model_replay_buffer_N_steps.pkl``), the evaluations stay on the run's schedule and the new run's
      ``evaluations.npz`` starts with those of the earlier run up to the model's step;
    - ``--save-freq`` checkpoints hold the replay buffer too when ``--save-replay-buffer`` is given, and the VecNormalize
      statistics where the env is normalised; a Ctrl-C or SIGTERM during a checkpoint's save stops the run once all its
      files are written (:class:`~sb3_tdmpc.common.callbacks.WholeCheckpointCallback`).

    Same arguments as ``ExperimentManager``.
    """

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """
        The zoo's ``read_hyperparameters``; with ``--storage``, ``--study-name`` and ``--trial-id N`` (training, not
        ``-optimize``) trial N's settings come before the command line's ``-params``, trial 0 included (the zoo reads
        only ids above 0), and an id the study does not hold is an error that names the ids it holds.
        """
        if not (self.storage and self.study_name and self.trial_id is not None) or self.optimize_hyperparameters:
            return super().read_hyperparameters()
        trial_params = self.load_study_trial(self.trial_id)
        custom, trial_id = self.custom_hyperparams, self.trial_id
        self.custom_hyperparams, self.trial_id = {**trial_params, **(custom or {})}, None
        try:
            return super().read_hyperparameters()
        finally:
            self.custom_hyperparams, self.trial_id = custom, trial_id

    def load_study_trial(self, trial_id: int) -> dict[str, Any]:
        """:return: the algorithm's arguments that trial ``trial_id`` of the ``--study-name`` study sampled"""
        assert self.storage is not None and self.study_name is not None
        if self.storage.endswith(".log"):
            storage: Any = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(self.storage))
        else:
            storage = self.storage
        trials = optuna.load_study(storage=storage, study_name=self.study_name).get_trials(deepcopy=False)
        complete = [trial.number for trial in trials if trial.state == optuna.trial.TrialState.COMPLETE]
        if trial_id not in complete:
            raise ValueError(
                f"--trial-id {trial_id}: study {self.study_name!r} has no finished trial {trial_id} (finished trials: "
                f"{complete or 'none'}); the search prints its best trial's number at the end and in report_*.csv"
            )
        print(f"Loading the hyperparameters of trial {trial_id} of study {self.study_name!r}")
        return self.load_trial(self.storage, self.study_name, trial_id)

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> Any:
        hyperparams = {key: value for key, value in hyperparams.items() if key not in EVALUATION_KEYS}
        buffer_class = hyperparams.get("replay_buffer_class")
        if isinstance(buffer_class, str) and buffer_class in common.__all__:
            hyperparams["replay_buffer_class"] = getattr(common, buffer_class)
        tasks = MULTITASK_GROUPS.get(self.env_name.gym_id)
        if tasks is not None:
            # n_envs per task (yml and command line) -> env columns, so that the zoo's step counting holds
            hyperparams["n_envs"] = hyperparams.get("n_envs", 1) * len(tasks)
        result = super()._preprocess_hyperparams(hyperparams)
        if self._eval_env_kwargs_args is None:  # the zoo gives the eval env only the command line's env_kwargs
            self.eval_env_kwargs = self.env_kwargs
        return result

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
        """
        The zoo's ``create_envs``; an ``mt/`` task group is one multitask VecEnv (``n_envs`` columns in all, at least
        one per task; the zoo's Monitor folder, seed, wrappers and normalization).
        """
        group = self.env_name.gym_id
        if group not in MULTITASK_GROUPS:
            return super().create_envs(n_envs, eval_env, no_log)
        tasks = MULTITASK_GROUPS[group]
        env_kwargs = self.eval_env_kwargs if eval_env else self.env_kwargs
        env = make_multitask_vec_env(
            tasks,
            n_envs_per_task=max(n_envs // len(tasks), 1),
            seed=self.seed,
            env_kwargs=group_env_kwargs(group, env_kwargs),
            monitor_dir=None if eval_env or no_log else self.save_path,
            monitor_kwargs=self.monitor_kwargs,
            wrapper_class=self.env_wrapper,
            vec_env_cls=self.vec_env_class,
            vec_env_kwargs=self.vec_env_kwargs,
        )
        if self.vec_env_wrapper is not None:
            env = self.vec_env_wrapper(env)
        return self._maybe_normalize(env, eval_env)

    def create_callbacks(self) -> None:
        """The zoo's progress bar, checkpoints (with the replay buffer when asked) and evaluation (see the class)."""
        if self.show_progress:
            self.callbacks.append(ProgressBarCallback())
        # the evaluation before the checkpoint: a checkpoint at an evaluation step holds the evaluation it owes
        self._create_evaluation_callback()
        if self.save_freq > 0:
            self.save_freq = max(self.save_freq // self.n_envs, 1)
            checkpoint = WholeCheckpointCallback(
                self.save_freq,
                self.save_path,
                "rl_model",
                save_replay_buffer=self.save_replay_buffer,
                save_vecnormalize=True,  # where the env is normalised
                verbose=1,
            )
            self.callbacks.append(checkpoint)

    def _create_evaluation_callback(self) -> None:
        """The evaluation callback (see the class), continuing the record of the run it continues."""
        if self.eval_freq > 0 and not self.optimize_hyperparameters:
            self.eval_freq = max(self.eval_freq // self.n_envs, 1)
            if self.verbose > 0:
                print("Creating test environment")
            evaluation = MultitaskEvalCallback(
                self.create_envs(self.n_eval_envs, eval_env=True),
                callback_on_new_best=SaveVecNormalizeCallback(save_freq=1, save_path=self.params_path),
                best_model_save_path=self.save_path,
                n_eval_episodes=self.n_eval_episodes,
                log_path=self.save_path,
                eval_freq=self.eval_freq,
                deterministic=self.deterministic_eval,
            )
            earlier = self._continued_evaluations() if self.continue_training else None
            if earlier is not None:
                evaluation.continue_record(earlier)
            self.callbacks.append(evaluation)

    def _continued_evaluations(self) -> Path | None:
        """
        :return: the evaluations.npz of the newest run in the chain of the continued model's run (``train -i`` one after
            the other) that has one: a run stopped before its first evaluation writes none, and the one before it holds
            the record up to there; None when no run of the chain has one
        """
        run = Path(self.trained_agent).parent
        try:
            chain = run_chain(run)
        except (FileNotFoundError, ValueError):  # an earlier run of the chain moved or gone: its own record only
            chain = [run]
        return next((path / "evaluations.npz" for path in reversed(chain) if (path / "evaluations.npz").is_file()), None)

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> BaseAlgorithm:
        model = super()._load_pretrained_agent(hyperparams, env)  # with the replay_buffer.pkl beside the model
        checkpoint = re.fullmatch(r"rl_model_(\d+)_steps\.zip", Path(self.trained_agent).name)
        beside = Path(self.trained_agent).parent
        if checkpoint is not None and hasattr(model, "load_replay_buffer"):
            buffer = beside / f"rl_model_replay_buffer_{checkpoint.group(1)}_steps.pkl"
            if buffer.is_file():  # the checkpoint's own buffer, also where the run's final buffer lies beside it
                print(f"Loading replay buffer {buffer.name}")
                model.load_replay_buffer(buffer, truncate_last_traj=self.truncate_last_trajectory)
            elif (beside / "replay_buffer.pkl").is_file():
                warnings.warn(
                    f"Continuing {self.algo} from the checkpoint {self.trained_agent} (step {checkpoint.group(1)}) with "
                    "the replay_buffer.pkl beside it, which its run saved at its end (a later step): the checkpoint has no "
                    f"{buffer.name}. Train with --save-replay-buffer to keep each checkpoint's buffer.",
                    stacklevel=1,
                )
        if getattr(model, "replay_buffer", None) is not None and model.replay_buffer.size() == 0:
            warnings.warn(
                f"Continuing {self.algo} from {self.trained_agent} with an empty replay buffer: no replay_buffer.pkl (or "
                "checkpoint buffer) beside it. Train with --save-replay-buffer to keep the buffer with the model.",
                stacklevel=1,
            )
        return model

    def learn(self, model: BaseAlgorithm) -> None:
        """
        The zoo's ``learn``; a continued run keeps its step count (``reset_num_timesteps=False``). After a Ctrl-C (or
        SIGTERM) only the progress bar is closed: the zoo ends its first callback, which here would run the evaluations
        that wait for their updates at the interrupt instead of saving them with the model (``owed_evaluations``).
        """
        if self.algo == "ars" and self.n_envs > 1:
            super().learn(model)  # the zoo's asynchronous ARS evaluation
            return
        kwargs: dict[str, Any] = {}
        if self.log_interval > -1:
            kwargs["log_interval"] = self.log_interval
        elif self.log_interval < -1:
            kwargs["log_interval"] = None
        if self.callbacks:
            kwargs["callback"] = self.callbacks
        try:
            model.learn(self.n_timesteps, reset_num_timesteps=not self.continue_training, **kwargs)
        except KeyboardInterrupt:
            pass  # the model is saved, as the zoo does
        finally:
            for callback in self.callbacks:
                if isinstance(callback, ProgressBarCallback):
                    callback.on_training_end()
            assert model.env is not None
            model.env.close()


def create_test_env(
    env_id: str,
    n_envs: int = 1,
    stats_path: str | None = None,
    seed: int = 0,
    log_dir: str | None = None,
    should_render: bool = True,
    hyperparams: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    rl-zoo's ``create_test_env`` (enjoy, record_video, benchmarks) that builds the ``mt/`` task groups as one multitask
    VecEnv (at least one column per task) with the run's saved ``VecNormalize`` statistics; other ids go to the zoo's.
    """
    tasks = MULTITASK_GROUPS.get(env_id)
    if tasks is None:
        return zoo_create_test_env(
            env_id, n_envs, stats_path, seed, log_dir, should_render, hyperparams, env_kwargs, vec_env_cls, vec_env_kwargs
        )
    hyperparams = hyperparams or {}
    env: VecEnv = make_multitask_vec_env(
        tasks,
        n_envs_per_task=max(n_envs // len(tasks), 1),
        seed=seed,
        env_kwargs=group_env_kwargs(env_id, env_kwargs),
        monitor_dir=log_dir,
        wrapper_class=get_wrapper_class(hyperparams),
        vec_env_cls=vec_env_cls,
        vec_env_kwargs=vec_env_kwargs,
    )
    if stats_path is not None and hyperparams.get("normalize"):
        env = VecNormalize.load(os.path.join(stats_path, "vecnormalize.pkl"), env)
        env.training, env.norm_reward = False, False
    return env


@contextmanager
def zoo_extension() -> Iterator[list[TDMPCExperimentManager]]:
    """
    The one point where this package extends rl-zoo3 beyond its registries: within this block, the zoo's ``train``
    builds a :class:`TDMPCExperimentManager` (each one recorded in the list it yields, so that a command can name its
    run folder even when other runs write to the same log folder), and ``enjoy`` / ``record_video`` build the ``mt/``
    task groups with :func:`create_test_env`. Everything is restored when the block ends; importing ``sb3_tdmpc``
    changes nothing in rl-zoo3.
    """
    managers: list[TDMPCExperimentManager] = []

    def experiment_manager(*args: Any, **kwargs: Any) -> TDMPCExperimentManager:
        manager = TDMPCExperimentManager(*args, **kwargs)
        managers.append(manager)
        return manager

    replaced = [
        (rl_zoo3.train, "ExperimentManager", experiment_manager),
        (rl_zoo3.enjoy, "create_test_env", create_test_env),
        (rl_zoo3.record_video, "create_test_env", create_test_env),
    ]
    originals = [getattr(module, name) for module, name, _ in replaced]
    for module, name, extension in replaced:
        setattr(module, name, extension)
    try:
        yield managers
    finally:
        for (module, name, _), original in zip(replaced, originals, strict=True):
            setattr(module, name, original)


def register_zoo() -> None:
    """
    Register our env ids, and our algorithms (with their Optuna samplers) in the zoo's registries
    (``rl_zoo3.utils.ALGOS``, ``HYPERPARAMS_SAMPLER``, ``HYPERPARAMS_CONVERTER``). Idempotent; must run before the zoo
    builds its argument parser (``--algo`` choices). The rest of the extension is scoped to our commands, see
    :func:`zoo_extension`.
    """
    register_envs()
    for name, algorithm in package_algorithms().items():
        ALGOS[name] = algorithm
        if name in SAMPLERS:
            HYPERPARAMS_SAMPLER[name] = SAMPLERS[name]
            HYPERPARAMS_CONVERTER[name] = CONVERTERS[name]


def packaged_conf_file(algo: str) -> Path | None:
    """
    :param algo: zoo algorithm name, e.g. ``"tdmpc2"``
    :return: the yml shipped with this package for ``algo``, or None (then the zoo's own yml is used)
    """
    path = HYPERPARAMS_DIR / f"{algo}.yml"
    return path if path.is_file() else None


def import_env_package_for(env_id: str) -> None:
    """
    Import the optional package that registers ``env_id`` when it is not registered yet
    (Gymnasium-Robotics for ``FetchReach-v4``...), so it works without ``--gym-packages``.

    :param env_id: the ``--env`` value
    """
    for package in OPTIONAL_ENV_PACKAGES:
        if env_id in gym.registry:
            return
        try:
            __import__(package)
        except ImportError:
            continue


def evaluation_defaults(conf_file: Path, env_id: str, argv: list[str]) -> list[str]:
    """
    The evaluation flags an entry of a yml file sets (``eval_freq``, ``eval_episodes``), for those not on the command
    line.

    :param conf_file: the yml file of hyperparameters
    :param env_id: the ``--env`` value
    :param argv: command line arguments without the program name
    :return: e.g. ``["--eval-freq", "5000", "--eval-episodes", "10"]``
    """
    if conf_file.suffix not in (".yml", ".yaml") or not conf_file.is_file():
        return []
    entry = (yaml.safe_load(conf_file.read_text()) or {}).get(env_id) or {}
    parser = argparse.ArgumentParser(add_help=False)
    for flag in EVALUATION_KEYS.values():
        parser.add_argument(flag)
    given = vars(parser.parse_known_args(argv)[0])
    flags = []
    for key, flag in EVALUATION_KEYS.items():
        if key in entry and given[flag.lstrip("-").replace("-", "_")] is None:
            flags += [flag, str(int(entry[key]))]
    return flags


def zoo_argv(argv: list[str], *, conf: bool = True, folder: str | None = None) -> list[str]:
    """
    Complete a zoo command line with this package's defaults, leaving every explicit flag alone:
    ``--algo tdmpc2``, ``--conf-file <packaged yml of the algo>`` (when ``conf``), the evaluation flags of the env's
    entry in that file (:func:`evaluation_defaults`), ``--folder <folder>`` (when given).

    Registers our algorithms and envs, and the env package the ``--env`` value needs.

    :param argv: command line arguments without the program name
    :param conf: add the packaged ``--conf-file`` (train) or not (enjoy)
    :param folder: default ``--folder`` (enjoy)
    :return: the completed argument list
    """
    register_zoo()
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("-conf", "--conf-file")
    parser.add_argument("-f", "--folder")
    known, _ = parser.parse_known_args(argv)

    completed = list(argv)
    algo = known.algo
    if algo is None:
        algo = DEFAULT_ALGO
        completed += ["--algo", algo]
    if known.env is not None:
        import_env_package_for(known.env)
    conf_file = known.conf_file
    if conf and conf_file is None:
        conf_file = packaged_conf_file(algo)
        if conf_file is not None:
            completed += ["--conf-file", str(conf_file)]
    if conf and conf_file is not None and known.env is not None:
        completed += evaluation_defaults(Path(conf_file), known.env, argv)
    if folder is not None and known.folder is None:
        completed += ["--folder", folder]
    return completed
