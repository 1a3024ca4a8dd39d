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
database server). Train with the best trial, or any trial, of a finished study::

    python -m sb3_tdmpc.train --algo tdmpc2 --env dmc/walker-walk-v0 \\
        --storage postgresql://user:password@db-host:5432/tdmpc2_optuna --study-name tdmpc2-walker-walk --trial-id 7
"""

import argparse
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import optuna
import yaml
import rl_zoo3.enjoy
import rl_zoo3.exp_manager
import rl_zoo3.record_video
import rl_zoo3.utils
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_tdmpc import common
from sb3_tdmpc.common.callbacks import MultitaskEvalCallback
from sb3_tdmpc.envs import MULTITASK_GROUPS, make_multitask_vec_env, register_envs
from sb3_tdmpc.envs.multitask import group_env_kwargs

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


SAMPLERS = {"tdmpc2": sample_tdmpc2_params}
CONVERTERS = {"tdmpc2": convert_tdmpc2_params}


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


_zoo_create_envs = ExperimentManager.create_envs
_zoo_preprocess_hyperparams = ExperimentManager._preprocess_hyperparams


def preprocess_hyperparams(self: ExperimentManager, hyperparams: dict[str, Any]) -> Any:
    """
    The zoo's ``_preprocess_hyperparams``, with three changes:

    - the evaluation keys of an entry (``EVALUATION_KEYS``, which :func:`zoo_argv` turned into ``--eval-freq`` /
      ``--eval-episodes``) are removed before the rest goes to the algorithm;
    - the eval env gets the entry's ``env_kwargs`` (the zoo gives it only those of ``--env-kwargs`` /
      ``--eval-env-kwargs``, so an entry's ``action_repeat`` would not reach the evaluation);
    - for an ``mt/`` task group, ``n_envs`` (per task in the yml and on the command line) becomes the number of env
      columns, so that the zoo's step counting (``--eval-freq``, ``--save-freq``) holds.
    """
    hyperparams = {key: value for key, value in hyperparams.items() if key not in EVALUATION_KEYS}
    tasks = MULTITASK_GROUPS.get(self.env_name.gym_id)
    if tasks is not None:
        hyperparams = {**hyperparams, "n_envs": hyperparams.get("n_envs", 1) * len(tasks)}
    result = _zoo_preprocess_hyperparams(self, hyperparams)
    if self._eval_env_kwargs_args is None:
        self.eval_env_kwargs = self.env_kwargs
    return result


def create_envs(self: ExperimentManager, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
    """
    ``ExperimentManager.create_envs`` that builds the ``mt/`` task groups as one multitask VecEnv (``n_envs`` columns in
    all, at least one per task; the zoo's Monitor folder, seed, wrappers and normalization); every other id goes to the
    zoo's own.
    """
    group = self.env_name.gym_id
    if group not in MULTITASK_GROUPS:
        return _zoo_create_envs(self, n_envs, eval_env, no_log)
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


_zoo_create_test_env = rl_zoo3.utils.create_test_env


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
        return _zoo_create_test_env(
            env_id, n_envs, stats_path, seed, log_dir, should_render, hyperparams, env_kwargs, vec_env_cls, vec_env_kwargs
        )
    hyperparams = hyperparams or {}
    env: VecEnv = make_multitask_vec_env(
        tasks,
        n_envs_per_task=max(n_envs // len(tasks), 1),
        seed=seed,
        env_kwargs=group_env_kwargs(env_id, env_kwargs),
        monitor_dir=log_dir,
        wrapper_class=rl_zoo3.utils.get_wrapper_class(hyperparams),
        vec_env_cls=vec_env_cls,
        vec_env_kwargs=vec_env_kwargs,
    )
    if stats_path is not None and hyperparams.get("normalize"):
        env = VecNormalize.load(os.path.join(stats_path, "vecnormalize.pkl"), env)
        env.training, env.norm_reward = False, False
    return env


def register_zoo() -> None:
    """
    Register our env ids, our algorithms (with their Optuna samplers) in ``rl_zoo3.utils.ALGOS``, our replay
    buffer classes where the zoo resolves a yml's ``replay_buffer_class`` name, and the ``mt/`` task groups in the
    zoo's env creation and evaluation.
    Idempotent; must run before the zoo builds its argument parser (``--algo`` choices).
    """
    register_envs()
    # The zoo evaluates a yml's `replay_buffer_class: HerSequenceReplayBuffer` in its exp_manager's namespace.
    for name in common.__all__:
        setattr(rl_zoo3.exp_manager, name, getattr(common, name))
    # mt/ task groups: one VecEnv with a column per task, evaluated per task (on other envs both are the zoo's own)
    ExperimentManager._preprocess_hyperparams = preprocess_hyperparams  # type: ignore[method-assign]
    ExperimentManager.create_envs = create_envs  # type: ignore[method-assign]
    rl_zoo3.exp_manager.EvalCallback = MultitaskEvalCallback  # type: ignore[misc]
    rl_zoo3.enjoy.create_test_env = create_test_env  # type: ignore[assignment]
    rl_zoo3.record_video.create_test_env = create_test_env  # type: ignore[assignment]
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
