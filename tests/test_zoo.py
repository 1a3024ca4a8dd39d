"""
``python -m sb3_tdmpc.train`` / ``enjoy`` / ``compare`` through RL Baselines3 Zoo, as rl-zoo's ``tests/test_train.py``:
subprocess runs with tiny budgets, checked against the folders the zoo writes.
"""

import importlib.util
import inspect
import os
import pickle
import re
import shlex
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import matplotlib
import numpy as np
import optuna
import pytest
import yaml
from stable_baselines3 import SAC

import sb3_tdmpc
from sb3_tdmpc.enjoy import split_load_overrides, with_load_overrides
from sb3_tdmpc.zoo import HYPERPARAMS_DIR, convert_tdmpc2_params, packaged_conf_file, sample_tdmpc2_params, zoo_argv
from tests.conftest import small_kwargs

REPO_ROOT = Path(__file__).parent.parent
PAPER_RESULTS = Path(sb3_tdmpc.__file__).parent / "data" / "paper_results"
HAS_DMC = importlib.util.find_spec("dm_control") is not None and importlib.util.find_spec("shimmy") is not None

# Tiny models so that each run takes seconds on a 2-core CPU (values are evaluated by the zoo's StoreDict).
TDMPC2_TINY = [
    "-params",
    "policy_kwargs:dict(model_size=1, mlp_dim=32, latent_dim=16, enc_dim=32, num_q=2)",
    "num_samples:16",
    "num_elites:4",
    "num_pi_trajs:2",
    "iterations:1",
    "learning_starts:50",
    "batch_size:8",
    "buffer_size:2000",
]
TDMPC_TINY = [
    "-params",
    "policy_kwargs:dict(latent_dim=16, mlp_dim=32, enc_dim=32)",
    "num_samples:40",
    "num_elites:4",
    "iterations:1",
    "learning_starts:50",
    "batch_size:8",
    "buffer_size:2000",
]
SAC_TINY = ["-params", "policy_kwargs:dict(net_arch=[32, 32])", "learning_starts:50", "batch_size:32", "buffer_size:2000"]
TINY = {"tdmpc2": TDMPC2_TINY, "tdmpc": TDMPC_TINY, "sac": SAC_TINY}
ALGO_NAMES = list(TINY)

# The env ids the issue asks the yml files to cover.
YML_ENV_IDS = [
    "Pendulum-v1",
    "InvertedPendulum-v5",
    "HalfCheetah-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
    *[
        f"dmc/{task}-v0"
        for task in (
            "cartpole-swingup cartpole-balance pendulum-swingup acrobot-swingup reacher-easy reacher-hard finger-spin "
            "cup-catch walker-stand walker-walk walker-run cheetah-run hopper-stand hopper-hop quadruped-walk "
            "humanoid-walk dog-run"
        ).split()
    ],
    *[
        f"dmc/{task}-pixels-v0"
        for task in "cartpole-swingup reacher-easy cup-catch finger-spin walker-walk cheetah-run".split()
    ],
    *[f"mw/{task}-v3" for task in "reach push pick-place door-open drawer-close button-press window-open assembly".split()],
    "FetchReach-v4",
    "FetchPush-v4",
    "mt/dmc-cartpole-v0",
    "mt/dmc-walker-v0",
    "mt/dmc-mixed-v0",
    "mt/mw-mt10-v3",
]


def run_module(module: str, *args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` in ``cwd``, single-threaded (faster on a small CI machine)."""
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    result = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True)
    if check:
        assert result.returncode == 0, f"{module} {args} failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return result


def train(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    return run_module("sb3_tdmpc.train", *args, cwd=cwd, check=check)


def assert_zoo_run(run: Path, env_name: str) -> None:
    """The files the zoo writes for one run."""
    for name in ("evaluations.npz", "0.monitor.csv", f"{env_name}.zip", "best_model.zip"):
        assert (run / name).is_file(), f"{run / name} missing"
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (run / env_name / name).is_file(), f"{run / env_name / name} missing"


# --- Plumbing (in-process, fast) ---


def test_default_conf_points_at_the_packaged_yml():
    completed = zoo_argv(["--env", "Pendulum-v1"])
    assert completed[-4:] == ["--algo", "tdmpc2", "--conf-file", str(HYPERPARAMS_DIR / "tdmpc2.yml")]
    assert zoo_argv(["--algo", "sac"])[-1] == str(HYPERPARAMS_DIR / "sac.yml")
    # Explicit flags win; algorithms without a packaged yml keep the zoo's own.
    assert zoo_argv(["--algo", "sac", "-conf", "my.yml"]) == ["--algo", "sac", "-conf", "my.yml"]
    assert zoo_argv(["--algo=sac", "--conf-file=my.yml"]) == ["--algo=sac", "--conf-file=my.yml"]
    assert zoo_argv(["--algo", "ppo"]) == ["--algo", "ppo"]
    assert packaged_conf_file("ppo") is None
    # enjoy: no conf, default folder
    assert zoo_argv(["--algo", "sac"], conf=False, folder="logs") == ["--algo", "sac", "--folder", "logs"]
    assert zoo_argv(["--algo", "sac", "-f", "x"], conf=False, folder="logs") == ["--algo", "sac", "-f", "x"]


def test_algorithms_registered_in_the_zoo():
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    from sb3_tdmpc import TDMPC, TDMPC2

    zoo_argv([])
    assert ALGOS["tdmpc2"] is TDMPC2 and ALGOS["tdmpc"] is TDMPC
    assert HYPERPARAMS_SAMPLER["tdmpc2"] is sample_tdmpc2_params
    assert HYPERPARAMS_CONVERTER["tdmpc2"] is convert_tdmpc2_params
    assert ALGOS["sac"].__name__ == "SAC"


def test_tdmpc2_sampler():
    params = {
        "learning_rate": 3e-4,
        "batch_size": 256,
        "horizon": 3,
        "num_samples": 512,
        "model_size": 5,
        "entropy_coef": 1e-4,
        "rho": 0.5,
    }
    hyperparams = sample_tdmpc2_params(optuna.trial.FixedTrial(params), n_actions=2, n_envs=1, additional_args={})
    expected = {key: value for key, value in params.items() if key != "model_size"}
    assert hyperparams == {**expected, "policy_kwargs": {"model_size": 5}}
    # --trial-id converts a stored trial's params the same way.
    assert convert_tdmpc2_params(params) == hyperparams
    study = optuna.create_study()
    sampled = sample_tdmpc2_params(study.ask(), n_actions=2, n_envs=1, additional_args={})
    assert sampled["policy_kwargs"]["model_size"] in (1, 5, 19) and 2 <= sampled["horizon"] <= 5


def test_malformed_params_are_named():
    from sb3_tdmpc.train import check_params, main

    check_params(["-params", "learning_rate:3e-4", "planner:'cem'", "policy_kwargs:dict(model_size=1)"])
    with pytest.raises(ValueError, match=r"-params 'batch_size:\(256': '\(256' is not a Python expression"):
        main(["--env", "Pendulum-v1", "-params", "batch_size:(256"])
    with pytest.raises(ValueError, match=r"-params 'batch_size': write key:value"):
        check_params(["-params", "batch_size"])


def test_tdmpc_sampler():
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    from sb3_tdmpc.zoo import sample_tdmpc_params

    params = {"learning_rate": 1e-3, "batch_size": 512, "horizon": 5, "num_samples": 512, "num_elites": 64}
    assert sample_tdmpc_params(optuna.trial.FixedTrial(params), n_actions=2, n_envs=1, additional_args={}) == params
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(20):
        sampled = sample_tdmpc_params(study.ask(), n_actions=2, n_envs=1, additional_args={})
        assert sampled["num_elites"] <= sampled["num_samples"] and 3 <= sampled["horizon"] <= 7
        sb3_tdmpc.TDMPC("MlpPolicy", "Pendulum-v1", **sampled, _init_setup_model=False)  # valid settings
    zoo_argv([])
    assert HYPERPARAMS_SAMPLER["tdmpc"] is sample_tdmpc_params and HYPERPARAMS_CONVERTER["tdmpc"](params) == params


def test_yml_files_cover_the_same_env_ids():
    assert (REPO_ROOT / "zoo_hyperparams").resolve() == HYPERPARAMS_DIR.resolve()
    configs = {algo: yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text()) for algo in ALGO_NAMES}
    assert set(configs["tdmpc2"]) == set(configs["tdmpc"]) == set(configs["sac"]) == set(YML_ENV_IDS)
    for algo, config in configs.items():
        for env_id, hyperparams in config.items():
            assert {"n_timesteps", "policy"} <= set(hyperparams), f"{algo} {env_id}"
            expected_policy = "MultiInputPolicy" if env_id.startswith(("Fetch", "mt/")) else "MlpPolicy"
            expected_policy = "CnnPolicy" if env_id.endswith("-pixels-v0") else expected_policy
            assert hyperparams["policy"] == expected_policy
    for env_id in YML_ENV_IDS:
        hyperparams = configs["tdmpc2"][env_id]
        if env_id.startswith(("dmc/", "mw/", "mt/")):
            assert hyperparams["episodic"] is False
        assert hyperparams["n_timesteps"] == configs["sac"][env_id]["n_timesteps"]
        if not env_id.startswith("dmc/"):  # TD-MPC's DMControl entries have the official budgets (next test)
            assert hyperparams["n_timesteps"] == configs["tdmpc"][env_id]["n_timesteps"]
    # the official per-task settings of TD-MPC (cfgs/tasks/humanoid.yaml, dog.yaml)
    assert configs["tdmpc"]["dmc/humanoid-walk-v0"]["iterations"] == 12
    assert configs["tdmpc"]["dmc/dog-run-v0"]["batch_size"] == 2048


def test_tdmpc_dmc_entries_follow_the_official_protocol():
    from sb3_tdmpc.envs import paper_task_name
    from sb3_tdmpc.envs.dmc import tdmpc_action_repeat

    config = yaml.safe_load((HYPERPARAMS_DIR / "tdmpc.yml").read_text())
    official_env_steps = {"humanoid": 3_000_000, "dog": 5_000_000}
    dmc_ids = [env_id for env_id in YML_ENV_IDS if env_id.startswith("dmc/")]
    for env_id in dmc_ids:
        entry, task = config[env_id], paper_task_name(env_id)
        action_repeat = entry["env_kwargs"]["action_repeat"]
        assert action_repeat == tdmpc_action_repeat(task), env_id
        assert entry["n_timesteps"] * action_repeat == official_env_steps.get(task.split("-")[0], 500_000), env_id
        assert entry["eval_freq"] * action_repeat == 20_000 and entry["eval_episodes"] == 10, env_id
        assert entry["learning_starts"] == 5000 and entry["gradient_steps"] == -1, env_id
        assert entry["train_freq"] == [1, "episode"], env_id
    assert [tdmpc_action_repeat(task) for task in ("cartpole-swingup", "walker-walk", "cup-catch", "dog-run")] == [8, 2, 4, 2]


def test_yml_evaluation_keys_become_the_command_s_defaults():
    conf = str(HYPERPARAMS_DIR / "tdmpc.yml")
    argv = zoo_argv(["--algo", "tdmpc", "--env", "dmc/cup-catch-v0"])
    assert argv[-4:] == ["--eval-freq", "5000", "--eval-episodes", "10"] and argv[argv.index("--conf-file") + 1] == conf
    explicit = zoo_argv(["--algo", "tdmpc", "--env", "dmc/cup-catch-v0", "--eval-freq", "100"])
    assert explicit.count("--eval-freq") == 1 and explicit[explicit.index("--eval-freq") + 1] == "100"
    assert explicit[-2:] == ["--eval-episodes", "10"]
    # entries without evaluation keys, and other conf files, leave the zoo's defaults
    assert "--eval-freq" not in zoo_argv(["--algo", "tdmpc2", "--env", "dmc/cup-catch-v0"])
    assert "--eval-freq" not in zoo_argv(["--algo", "tdmpc", "--env", "Pendulum-v1"])
    assert "--eval-freq" not in zoo_argv(["--algo", "tdmpc", "--env", "dmc/cup-catch-v0"], conf=False)


@pytest.mark.parametrize("algo", ["tdmpc2", "tdmpc"])
def test_yml_keys_are_constructor_arguments(algo: str):
    zoo_keys = {"n_timesteps", "policy", "monitor_kwargs", "env_wrapper", "normalize", "n_envs", "frame_stack", "env_kwargs"}
    zoo_keys |= {"eval_freq", "eval_episodes"}  # the train command's evaluation defaults
    arguments = set(inspect.signature(getattr(sb3_tdmpc, algo.upper()).__init__).parameters)
    for env_id, hyperparams in yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text()).items():
        assert set(hyperparams) - zoo_keys <= arguments, env_id


def test_yml_env_ids_are_registered():
    zoo_argv([])
    for env_id in YML_ENV_IDS:
        if env_id.startswith("Fetch"):
            zoo_argv(["--env", env_id])
            if importlib.util.find_spec("gymnasium_robotics") is None:
                continue
        assert env_id in gym.registry, env_id


# --- Training command (subprocess, like rl-zoo's tests/test_train.py) ---


def test_sigterm_stops_a_background_run_with_its_final_save(tmp_path: Path):
    """A run started in the background (SIGINT ignored) stops on SIGTERM and saves its model and replay buffer."""
    import signal
    import time

    command = [sys.executable, "-m", "sb3_tdmpc.train", "--algo", "tdmpc2", "--env", "Pendulum-v1", "-f", "logs"]
    command += [*TDMPC2_TINY, "-n", "100000", "--eval-freq", "-1", "--save-replay-buffer", "--verbose", "1"]
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    ignore_sigint = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731 (as `command &` in a script)
    process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True, preexec_fn=ignore_sigint)
    run = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_1"
    deadline = time.time() + 120
    while not (run / "0.monitor.csv").is_file() or len((run / "0.monitor.csv").read_text().splitlines()) < 4:
        assert process.poll() is None and time.time() < deadline, "the run did not start training"
        time.sleep(0.5)  # two episodes done: past the seed phase of TDMPC2_TINY
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 0, output[-3000:]
    assert (run / "Pendulum-v1.zip").is_file() and (run / "replay_buffer.pkl").is_file()
    assert "Trained tdmpc2 on Pendulum-v1" in output


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_train_and_continue_with_replay_buffer(tmp_path: Path, algo: str):
    common = ["--algo", algo, "--env", "Pendulum-v1", "-f", "logs", "--eval-freq", "100", "--eval-episodes", "2"]
    result = train(
        *common,
        *TINY[algo],
        "-n",
        "200",
        "--seed",
        "3",
        "--n-eval-envs",
        "2",
        "-tb",
        "tb",
        "-P",
        "--save-replay-buffer",
        cwd=tmp_path,
    )
    run = tmp_path / "logs" / algo / "Pendulum-v1_1"
    assert_zoo_run(run, "Pendulum-v1")
    assert (run / "replay_buffer.pkl").is_file()
    assert "Seed: 3" in result.stdout
    # the summary at the end: time, last evaluation, where the run went, how to watch and plot it
    summary = result.stdout[result.stdout.index(f"Trained {algo} on Pendulum-v1 in ") :].splitlines()
    with np.load(run / "evaluations.npz") as log:
        last = log["results"][-1]
    assert summary[1] == f"Last evaluation (step 200, 2 episodes): mean return {last.mean():.1f} +/- {last.std():.1f}."
    assert summary[2] == f"Model, evaluations and logs: {Path('logs', algo, 'Pendulum-v1_1')}"
    assert summary[3].startswith(f"Watch it: python -m sb3_tdmpc.enjoy --algo {algo} --env Pendulum-v1 -f logs")
    plot = f"python -m sb3_tdmpc.compare --algos {algo} --env Pendulum-v1 -f logs --seeds 1 --plot-only"
    assert summary[4] == f"Plot it:  {plot}"
    assert any((tmp_path / "tb" / "Pendulum-v1").iterdir())
    with np.load(run / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [100, 200] and log["results"].shape == (2, 2)
    config = yaml.load((run / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["batch_size"] == (32 if algo == "sac" else 8)
    args = yaml.load((run / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["conf_file"] == str(HYPERPARAMS_DIR / f"{algo}.yml")

    result = train(*common, "-n", "100", "-i", str(run / "Pendulum-v1.zip"), "--save-replay-buffer", cwd=tmp_path)
    assert "Loading pretrained agent" in result.stdout and "Loading replay buffer" in result.stdout
    continued = tmp_path / "logs" / algo / "Pendulum-v1_2"
    assert_zoo_run(continued, "Pendulum-v1")
    assert f"Model, evaluations and logs: {Path('logs', algo, 'Pendulum-v1_2')}" in result.stdout
    # the run goes on: its step count (100 steps more, no second seed phase), its evaluation schedule and record
    with np.load(continued / "evaluations.npz") as log, np.load(run / "evaluations.npz") as first:
        assert list(log["timesteps"]) == [100, 200, 300]
        np.testing.assert_array_equal(log["results"][:2], first["results"])
    model = SAC if algo == "sac" else getattr(sb3_tdmpc, algo.upper())
    assert model.load(continued / "Pendulum-v1.zip").num_timesteps == 300


def test_a_checkpoint_keeps_the_evaluation_it_owes(tmp_path: Path):
    # Updates after each Pendulum episode (200 steps): the evaluation due at step 200 runs after the burst at 400, so
    # the checkpoint at 200 holds it as owed; a run killed after that checkpoint (no evaluations.npz) runs it when
    # continued from the checkpoint.
    params = [value for value in TDMPC_TINY if not value.startswith("learning_starts")]
    params += ["learning_starts:200", "train_freq:[1, 'episode']", "gradient_steps:-1"]
    common = ["--algo", "tdmpc", "--env", "Pendulum-v1", "-f", "logs", "--eval-freq", "200", "--eval-episodes", "1"]
    train(*common, *params, "-n", "300", "--save-freq", "200", "--save-replay-buffer", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc" / "Pendulum-v1_1"
    assert sb3_tdmpc.TDMPC.load(run / "rl_model_200_steps.zip").owed_evaluations == [[200, 200, 0]]
    (run / "evaluations.npz").unlink()
    result = train(*common, "-n", "200", "-i", str(run / "rl_model_200_steps.zip"), cwd=tmp_path)
    assert "Loading replay buffer rl_model_replay_buffer_200_steps.pkl" in result.stdout
    continued = tmp_path / "logs" / "tdmpc" / "Pendulum-v1_2"
    with np.load(continued / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [200, 400]
    assert sb3_tdmpc.TDMPC.load(continued / "Pendulum-v1.zip").owed_evaluations == []


INTERRUPTING_ENV = """
import os
import signal

import gymnasium as gym


class InterruptAt(gym.Wrapper):
    \"\"\"Pendulum-v1 that sends its own process a SIGINT (a Ctrl-C) at its interrupt_at-th step.\"\"\"

    def __init__(self, env, interrupt_at=None):
        super().__init__(env)
        self.interrupt_at, self.steps = interrupt_at, 0

    def step(self, action):
        self.steps += 1
        if self.steps == self.interrupt_at:
            os.kill(os.getpid(), signal.SIGINT)
        return self.env.step(action)


gym.register("InterruptedPendulum-v1", lambda interrupt_at=None: InterruptAt(gym.make("Pendulum-v1"), interrupt_at),
             max_episode_steps=200)
"""


def test_a_ctrl_c_keeps_the_evaluation_owed_for_the_continued_run(tmp_path: Path):
    # Updates after each episode, seed phase 200 steps: the evaluation due at 200 waits for the burst at 400; a Ctrl-C
    # at 300 saves it with the model (the zoo would run it at the interrupt, ending its first callback), and the run
    # continued from the final save runs it right after the burst.
    (tmp_path / "interrupting_env.py").write_text(INTERRUPTING_ENV)
    entry = {"n_timesteps": 1000, "policy": "MlpPolicy", "train_freq": [1, "episode"], "gradient_steps": -1}
    params = {"learning_starts": 200, "num_samples": 40, "num_elites": 4, "iterations": 1, "batch_size": 8}
    entry.update(params, policy_kwargs="dict(latent_dim=16, mlp_dim=32, enc_dim=32)", buffer_size=2000)
    (tmp_path / "tdmpc.yml").write_text(yaml.safe_dump({"InterruptedPendulum-v1": entry}))
    common = ["--algo", "tdmpc", "--env", "InterruptedPendulum-v1", "--gym-packages", "interrupting_env", "-conf"]
    common += ["tdmpc.yml", "-f", "logs", "--eval-freq", "200", "--eval-episodes", "1", "--save-replay-buffer"]
    train(*common, "--env-kwargs", "interrupt_at:300", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc" / "InterruptedPendulum-v1_1"
    stopped = sb3_tdmpc.TDMPC.load(run / "InterruptedPendulum-v1.zip")
    assert stopped.num_timesteps == 299 and stopped.owed_evaluations == [[200, 200, 0]]  # the 300th step was cut
    assert not (run / "evaluations.npz").exists()

    train(*common, "-n", "200", "-i", str(run / "InterruptedPendulum-v1.zip"), cwd=tmp_path)
    continued = tmp_path / "logs" / "tdmpc" / "InterruptedPendulum-v1_2"
    with np.load(continued / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [200, 400]


def test_continuing_from_a_checkpoint_loads_its_replay_buffer(tmp_path: Path):
    common = ["--algo", "tdmpc2", "--env", "Pendulum-v1", "-f", "logs", "--eval-freq", "-1", *TDMPC2_TINY]
    train(*common, "-n", "120", "--save-freq", "60", "--save-replay-buffer", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_1"
    assert (run / "rl_model_replay_buffer_60_steps.pkl").is_file() and (run / "replay_buffer.pkl").is_file()
    # The checkpoint's own buffer, not the run's final one (step 120) beside it.
    continued = ["-n", "20", "-i", str(run / "rl_model_60_steps.zip"), "--save-replay-buffer"]
    result = train(*common, *continued, cwd=tmp_path)
    assert "Loading replay buffer rl_model_replay_buffer_60_steps.pkl" in result.stdout
    second = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_2"
    model = sb3_tdmpc.TDMPC2.load(second / "Pendulum-v1.zip")
    assert model.num_timesteps == 80
    model.load_replay_buffer(second / "replay_buffer.pkl")
    assert model.replay_buffer.size() == 79  # the checkpoint's 59 (step 60's transition comes after it) and 20 more
    (run / "rl_model_replay_buffer_60_steps.pkl").unlink()
    result = train(*common, "-n", "20", "-i", str(run / "rl_model_60_steps.zip"), cwd=tmp_path)
    assert "the replay_buffer.pkl beside it, which its run saved at its end" in result.stderr
    (run / "replay_buffer.pkl").unlink()  # as after a crash: the checkpoint without its buffer
    result = train(*common, "-n", "20", "-i", str(run / "rl_model_60_steps.zip"), cwd=tmp_path)
    assert "with an empty replay buffer" in result.stderr


def test_importing_the_package_changes_nothing_in_the_zoo():
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager
    import rl_zoo3.train

    from sb3_tdmpc.zoo import TDMPCExperimentManager, zoo_extension

    zoo_argv(["--algo", "tdmpc2"])  # registers algorithms and envs: registries only
    original = (rl_zoo3.train.ExperimentManager, rl_zoo3.enjoy.create_test_env, rl_zoo3.exp_manager.EvalCallback)
    assert original[0] is rl_zoo3.exp_manager.ExperimentManager and original[2].__module__.startswith("stable_baselines3")
    with zoo_extension() as managers:
        assert rl_zoo3.train.ExperimentManager is not original[0]
        assert rl_zoo3.enjoy.create_test_env is not original[1]
        assert managers == []
    assert (rl_zoo3.train.ExperimentManager, rl_zoo3.enjoy.create_test_env, rl_zoo3.exp_manager.EvalCallback) == original
    assert issubclass(TDMPCExperimentManager, rl_zoo3.exp_manager.ExperimentManager)


def test_no_module_assigns_into_the_zoo_or_sb3():
    # Assignments to attributes of rl_zoo3 / stable_baselines3 modules or classes (a name imported from them,
    # then `name.attr = ...` or setattr(name, ...)), anywhere but the one extension point, zoo.zoo_extension.
    import ast

    for path in sorted((REPO_ROOT / "sb3_tdmpc").rglob("*.py")):
        tree = ast.parse(path.read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {
                    alias.asname or alias.name
                    for alias in node.names
                    if alias.name.startswith(("rl_zoo3", "stable_baselines3"))
                }
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(("rl_zoo3", "stable_baselines3")):
                imported |= {alias.asname or alias.name for alias in node.names}
        scopes = [node for node in ast.walk(tree) if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)]
        allowed = {
            id(node) for scope in scopes if path.name == "zoo.py" and scope.name == "zoo_extension" for node in ast.walk(scope)
        }
        for node in ast.walk(tree):
            if id(node) in allowed:
                continue
            targets = (
                node.targets
                if isinstance(node, ast.Assign)
                else [node.target]
                if isinstance(node, ast.AugAssign | ast.AnnAssign)
                else []
            )
            for target in targets:
                if isinstance(target, ast.Attribute):
                    root = target.value
                    while isinstance(root, ast.Attribute):
                        root = root.value
                    assert not (isinstance(root, ast.Name) and root.id in imported), (
                        f"{path.name}:{node.lineno} assigns into {root.id}"
                    )
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "setattr" and node.args:
                first = node.args[0]
                assert not (isinstance(first, ast.Name) and first.id in imported), (
                    f"{path.name}:{node.lineno} setattr on {first.id}"
                )


def test_summary_names_this_run_while_another_run_starts_in_the_same_folder(tmp_path: Path, monkeypatch, capsys):
    from sb3_tdmpc import train as train_module

    zoo_train = train_module.train

    def train_then_another_run_starts() -> None:
        zoo_train()
        (tmp_path / "logs" / "sac" / "Pendulum-v1_2").mkdir()  # a parallel run's folder, the latest id now

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(train_module, "train", train_then_another_run_starts)
    argv = ["--algo", "sac", "--env", "Pendulum-v1", "-f", "logs", "-n", "60", "--eval-freq", "60", "--eval-episodes", "1"]
    train_module.main([*argv, *SAC_TINY])
    summary = capsys.readouterr().out
    assert f"Model, evaluations and logs: {Path('logs', 'sac', 'Pendulum-v1_1')}" in summary
    assert "Last evaluation (step 60, 1 episodes)" in summary


HAS_ROBOTICS = importlib.util.find_spec("gymnasium_robotics") is not None


@pytest.mark.skipif(not HAS_ROBOTICS, reason="needs gymnasium-robotics (sb3-tdmpc[envs])")
def test_fetch_reach_trains_with_hindsight_relabeling(tmp_path: Path):
    common = ["--algo", "tdmpc2", "--env", "FetchReach-v4", "-f", "logs", "--eval-freq", "100", "--eval-episodes", "1"]
    result = train(*common, *TDMPC2_TINY, "-n", "100", "--save-replay-buffer", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc2" / "FetchReach-v4_1"
    assert_zoo_run(run, "FetchReach-v4")
    config = dict(yaml.load((run / "FetchReach-v4" / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["replay_buffer_class"] == "HerSequenceReplayBuffer"
    with open(run / "replay_buffer.pkl", "rb") as file:
        buffer = pickle.load(file)
    assert isinstance(buffer, sb3_tdmpc.HerSequenceReplayBuffer) and buffer.n_sampled_goal == 4 and buffer.env is None
    with np.load(run / "evaluations.npz") as log:
        success = log["successes"][-1].mean()
    assert f"success rate {success:.2f}." in result.stdout
    result = train(*common, "-n", "100", "-i", str(run / "FetchReach-v4.zip"), cwd=tmp_path)
    assert "Loading replay buffer" in result.stdout
    assert_zoo_run(tmp_path / "logs" / "tdmpc2" / "FetchReach-v4_2", "FetchReach-v4")


@pytest.mark.skipif(not HAS_DMC, reason="needs dm_control and shimmy (pip install sb3-tdmpc[envs])")
def test_task_group_trains_one_column_per_task_and_evaluates_each(tmp_path: Path):
    common = ["--algo", "tdmpc2", "--env", "mt/dmc-cartpole-v0", "-f", "logs"]
    result = train(*common, *TDMPC2_TINY, "-n", "100", "--eval-freq", "100", "--eval-episodes", "4", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc2" / "mt-dmc-cartpole-v0_1"
    assert_zoo_run(run, "mt-dmc-cartpole-v0")
    assert sorted(path.name for path in run.glob("*.monitor.csv")) == [f"{column}.monitor.csv" for column in range(4)]
    assert "Using 4 environments" in result.stdout  # n_envs (1) per task
    with np.load(run / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [100]  # --eval-freq counts env steps of all columns, as for any VecEnv
        assert sorted(log["episode_tasks"][0]) == [0, 1, 2, 3]
        assert log["task_names"][2] == "dmc/cartpole-swingup-v0"
    for task in ("cartpole-balance", "cartpole-swingup"):  # (the logger's table cuts the longer names)
        assert f"{task}/mean_reward" in result.stdout
    result = run_module("sb3_tdmpc.enjoy", *common, "--no-render", "-n", "20", cwd=tmp_path)
    assert "mt-dmc-cartpole-v0.zip" in result.stdout


@pytest.mark.skipif(not HAS_DMC, reason="needs dm_control and shimmy (pip install sb3-tdmpc[envs])")
def test_tdmpc_trains_and_evaluates_at_the_official_action_repeat(tmp_path: Path):
    # the entry's env_kwargs (action repeat 4: 250 agent steps per episode) reach the training and the eval env
    tiny = [arg if not arg.startswith("learning_starts") else "learning_starts:250" for arg in TDMPC_TINY]
    args = ["--algo", "tdmpc", "--env", "dmc/reacher-easy-v0", "-f", "logs", *tiny, "-n", "500", "--eval-freq", "250"]
    result = train(*args, "--eval-episodes", "1", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc" / "dmc-reacher-easy-v0_1"
    with np.load(run / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [250, 500] and log["ep_lengths"].tolist() == [[250], [250]]
    monitor = np.loadtxt(run / "0.monitor.csv", delimiter=",", skiprows=2)
    assert monitor[:, 1].tolist() == [250, 250]
    # the burst of 250 seed-phase updates follows the first planned episode, then 250 updates per episode
    assert "pretraining the world model with 250 updates" in result.stdout
    assert re.search(r"n_updates\s+\|\s+250\s", result.stdout)


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="needs metaworld (pip install sb3-tdmpc[envs])")
def test_mt10_group_trains_the_ten_metaworld_tasks(tmp_path: Path):
    args = ["--algo", "tdmpc2", "--env", "mt/mw-mt10-v3", "-f", "logs", *TDMPC2_TINY, "-n", "60", "--eval-freq", "-1"]
    result = train(*args, cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc2" / "mt-mw-mt10-v3_1"
    assert "Using 10 environments" in result.stdout
    assert len(list(run.glob("*.monitor.csv"))) == 10
    model = sb3_tdmpc.TDMPC2.load(run / "mt-mw-mt10-v3.zip")
    assert model.multitask and [task.name for task in model.tasks][:2] == ["mw/reach-v3", "mw/push-v3"]
    assert model.task_episodic == [False] * 10 and model.task_gammas == pytest.approx([0.95] * 10)  # 100 steps


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_enjoy(tmp_path: Path, algo: str):
    train("--algo", algo, "--env", "Pendulum-v1", "-f", "logs", "-n", "100", "--eval-freq", "-1", *TINY[algo], cwd=tmp_path)
    result = run_module("sb3_tdmpc.enjoy", "--algo", algo, "--env", "Pendulum-v1", "--no-render", "-n", "250", cwd=tmp_path)
    assert f"Loading logs/{algo}/Pendulum-v1_1/Pendulum-v1.zip" in result.stdout
    assert "Episode Reward" in result.stdout


def test_enjoy_load_overrides(tmp_path: Path):
    """enjoy's -params: attributes of the loaded model, e.g. the policy prior without planning, or CEM."""
    arguments = ["--env", "Pendulum-v1", "-params", "mpc:False", "planner:'cem'", "--no-render", "-n", "5", "-P"]
    others, overrides = split_load_overrides(arguments)
    assert others == ["--env", "Pendulum-v1", "--no-render", "-n", "5", "-P"]
    assert overrides == {"mpc": False, "planner": "cem"}
    assert split_load_overrides(["--env", "Pendulum-v1"]) == (["--env", "Pendulum-v1"], {})
    for bad in ("planner:__import__('os').system('true')", "planner", "planner:cem", "x:dict(a=open('f'))", "x:dict(**y)"):
        with pytest.raises(ValueError, match="enjoy -params"):
            split_load_overrides(["-params", bad])
    _, parsed = split_load_overrides(["-params", "policy_kwargs:dict(net_arch=[64, 64], log_std_init=-1.5)", "n:[1, 2]"])
    assert parsed == {"policy_kwargs": {"net_arch": [64, 64], "log_std_init": -1.5}, "n": [1, 2]}
    sb3_tdmpc.TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs()).save(tmp_path / "model")
    loaded = with_load_overrides(sb3_tdmpc.TDMPC2, overrides).load(tmp_path / "model", device="cpu")
    assert type(loaded) is sb3_tdmpc.TDMPC2
    assert loaded.mpc is False and loaded.policy.planner_config.planner == "cem"

    # train's -params reach the constructor (planner), enjoy's the loaded model (mpc)
    train("--env", "Pendulum-v1", "-f", "logs", "-n", "60", "--eval-freq", "-1", *TDMPC2_TINY, "planner:'cem'", cwd=tmp_path)
    run = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_1"
    assert sb3_tdmpc.TDMPC2.load(run / "Pendulum-v1.zip").policy.planner_config.planner == "cem"
    result = run_module(
        "sb3_tdmpc.enjoy", "--env", "Pendulum-v1", "--no-render", "-n", "210", "-params", "mpc:False", cwd=tmp_path
    )
    assert "Loading the tdmpc2 model with {'mpc': False}" in result.stdout
    assert "Episode Reward" in result.stdout


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_missing_env_entry_is_a_clear_error(tmp_path: Path, algo: str):
    result = train("--algo", algo, "--env", "MountainCarContinuous-v0", "-n", "10", cwd=tmp_path, check=False)
    assert result.returncode != 0
    assert f"Hyperparameters not found for {algo}-MountainCarContinuous-v0" in result.stderr
    assert str(HYPERPARAMS_DIR / f"{algo}.yml") in result.stderr


def test_custom_conf_file(tmp_path: Path):
    conf = tmp_path / "custom.yml"
    conf.write_text(
        "Pendulum-v1:\n  n_timesteps: 100\n  policy: 'MlpPolicy'\n  learning_starts: 60\n  batch_size: 16\n"
        "  policy_kwargs: 'dict(net_arch=[16])'\n"
    )
    result = train(
        "--algo", "sac", "--env", "Pendulum-v1", "-conf", str(conf), "--eval-freq", "-1", "--gym-packages", "sb3_tdmpc.envs",
        cwd=tmp_path,
    )  # fmt: skip
    assert f"Loading hyperparameters from: {conf}" in result.stdout
    config = yaml.load((tmp_path / "logs/sac/Pendulum-v1_1/Pendulum-v1/config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["learning_starts"] == 60 and config["n_timesteps"] == 100


@pytest.mark.parametrize("algo", ["sac", pytest.param("tdmpc2", marks=pytest.mark.slow)])
def test_optimize_with_shared_storage(tmp_path: Path, algo: str):
    # Two workers sharing one Optuna journal file, as several machines would share a database.
    storage = str(tmp_path / "optuna" / "study.log")
    optimize = ["--algo", algo, "--env", "Pendulum-v1", "-optimize", "--n-trials", "1", "-n", "100", "--n-evaluations", "1"]
    optimize += ["--eval-episodes", "1", "--storage", storage, "--study-name", "shared", "--no-optim-plots", "--seed", "0"]
    if algo == "tdmpc2":
        optimize += ["-params", "iterations:1"]  # not sampled; keeps the planner cheap
    for _ in range(2):
        train(*optimize, cwd=tmp_path)
    storage_backend = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    assert len(optuna.load_study(study_name="shared", storage=storage_backend).trials) == 2
    assert list((tmp_path / "logs" / algo).glob("report_Pendulum-v1_1-trials-100-tpe-median_*.csv"))


# --- Compare command ---


def check_compare_output(tmp_path: Path, result: subprocess.CompletedProcess, algos: list[str], env_name: str) -> Path:
    output = tmp_path / "logs" / "compare" / f"{env_name}_1"
    png = output / "learning_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (output / "results.md").read_text()
    assert table in result.stdout
    rows = [line for line in table.splitlines() if line.startswith("|")]
    cells = [[cell.strip() for cell in row.split("|")[1:-1]] for row in rows]
    assert cells[0] == ["Algorithm", "Runs", "100", "200"]
    assert [row[0] for row in cells[2:]][: len(algos)] == algos
    # mean [lower, upper]: the band is clipped to the runs, so it is not symmetric in general
    bands = [[float(number) for number in re.findall(r"-?\d+\.\d+", cell)] for row in cells[2:] for cell in row[2:]]
    assert all(len(band) == 3 and band[1] <= band[0] <= band[2] for band in bands)
    if PAPER_RESULTS.is_dir():
        assert {"TD-MPC2 (paper)", "SAC (paper)"} <= {row[0] for row in cells[2:]}
    return output


SAC_COMPARE = ["--algos", "sac", "--env", "dmc/cartpole-swingup-v0", "--seeds", "2", "-n", "200", "--eval-freq", "100"]
SAC_COMPARE += ["--eval-episodes", "1", "-f", "logs", "--paper-results", str(PAPER_RESULTS)]
SAC_COMPARE += ["--algo-args", "sac", shlex.join(SAC_TINY)]
# Two runs in parallel: the second starts once the first has created its run folder (no run-id race).
SAC_COMPARE += ["--jobs", "2"]


@pytest.fixture(scope="module")
def sac_compare(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """One tiny compare run shared by the compare tests: its folder and its output."""
    if not HAS_DMC:
        pytest.skip("needs dm_control and shimmy (pip install sb3-tdmpc[envs])")
    folder = tmp_path_factory.mktemp("compare")
    return folder, run_module("sb3_tdmpc.compare", *SAC_COMPARE, cwd=folder)


def test_compare_sac_on_dmc(sac_compare):
    folder, result = sac_compare
    assert "[2/2] sac seed 1" in result.stdout
    for run_id in (1, 2):
        assert_zoo_run(folder / "logs" / "sac" / f"dmc-cartpole-swingup-v0_{run_id}", "dmc-cartpole-swingup-v0")
    check_compare_output(folder, result, ["sac"], "dmc-cartpole-swingup-v0")

    # Re-plot the same runs without training.
    run_module("sb3_tdmpc.compare", *SAC_COMPARE, "--plot-only", "-o", "replot", cwd=folder)
    assert "logs/sac/dmc-cartpole-swingup-v0_2" in (folder / "replot" / "results.md").read_text()


def test_zoo_plot_scripts_read_the_runs_and_compare_output(sac_compare, monkeypatch):
    pytest.importorskip("seaborn", reason="the zoo's plot scripts need rl-zoo3[plots]")
    matplotlib.use("Agg")
    from rl_zoo3.plots import all_plots, plot_from_file

    folder, _ = sac_compare
    env_name = "dmc-cartpole-swingup-v0"
    monkeypatch.chdir(folder)
    monkeypatch.setattr(sys, "argv", ["all_plots", "-a", "sac", "-e", env_name, "-f", "logs", "--no-display", "-o", "zoo"])
    all_plots()
    with open(folder / "zoo.pkl", "rb") as file:
        assert set(pickle.load(file)[env_name]) == {"SAC-logs"}
    compare_pickle = folder / "logs" / "compare" / f"{env_name}_1" / "results.pkl"
    monkeypatch.setattr(sys, "argv", ["plot_from_file", "-i", str(compare_pickle), "-o", "zoo.png", "--format", "png"])
    plot_from_file()
    assert (folder / "zoo.png").is_file()


@pytest.mark.slow
@pytest.mark.skipif(not HAS_DMC, reason="needs dm_control and shimmy (pip install sb3-tdmpc[envs])")
def test_compare_tdmpc_tdmpc2_and_sac_on_dmc(tmp_path: Path):
    compare = ["--algos", "tdmpc", "tdmpc2", "sac", "--env", "dmc/cartpole-swingup-v0", "--seeds", "2", "-n", "200"]
    compare += ["--eval-freq", "100", "--eval-episodes", "1", "-f", "logs", "--paper-results", str(PAPER_RESULTS)]
    compare += [argument for algo in ALGO_NAMES for argument in ("--algo-args", algo, shlex.join(TINY[algo]))]
    result = run_module("sb3_tdmpc.compare", *compare, cwd=tmp_path)
    output = check_compare_output(tmp_path, result, ["tdmpc", "tdmpc2", "sac"], "dmc-cartpole-swingup-v0")
    rows = [line.split("|")[1].strip() for line in (output / "results.md").read_text().splitlines() if line.startswith("|")]
    assert "TD-MPC (paper)" in rows


def test_trial_id_trains_with_that_trial_of_the_study_trial_0_included(tmp_path: Path):
    from sb3_tdmpc.zoo import TDMPCExperimentManager, register_zoo

    register_zoo()
    storage = str(tmp_path / "study.log")
    study = optuna.create_study(
        study_name="search",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)),
    )
    distributions = {"learning_rate": optuna.distributions.FloatDistribution(1e-4, 1e-3, log=True)}
    for learning_rate in (2e-4, 7e-4):
        study.add_trial(
            optuna.trial.create_trial(params={"learning_rate": learning_rate}, distributions=distributions, value=1.0)
        )
    study.enqueue_trial({"learning_rate": 5e-4})  # waiting: not a finished trial
    conf = str(HYPERPARAMS_DIR / "tdmpc2.yml")

    def read(trial_id: int | None, custom: dict | None = None) -> dict:
        manager = TDMPCExperimentManager(
            None, "tdmpc2", "Pendulum-v1", str(tmp_path / "logs"), storage=storage, study_name="search",
            trial_id=trial_id, hyperparams=custom, config=conf,
        )  # fmt: skip
        return manager.read_hyperparameters()[0]

    default = read(None).get("learning_rate")
    assert default not in (2e-4, 7e-4)
    assert read(0)["learning_rate"] == 2e-4  # trial 0 too (the zoo itself reads only ids above 0)
    assert read(1)["learning_rate"] == 7e-4
    assert read(1, {"learning_rate": 1e-3})["learning_rate"] == 1e-3  # -params still win
    for missing in (2, 5):
        with pytest.raises(ValueError, match=rf"--trial-id {missing}: study 'search' has no finished trial.*\[0, 1\]"):
            read(missing)


def test_a_continued_run_keeps_the_evaluations_of_its_chain_past_a_run_without_any(tmp_path: Path):
    # 60 steps evaluated at 40; continued for 10 (no evaluation, no evaluations.npz); continued again, evaluated at 80:
    # its record holds 40 from the first run, found through the second run's args.yml
    common = ["--algo", "tdmpc2", "--env", "Pendulum-v1", "-f", "logs", "--eval-freq", "40", "--eval-episodes", "1"]
    common += ["--save-replay-buffer", *TDMPC2_TINY]
    train(*common, "-n", "60", cwd=tmp_path)
    runs = tmp_path / "logs" / "tdmpc2"
    train(*common, "-n", "10", "-i", str(runs / "Pendulum-v1_1" / "Pendulum-v1.zip"), cwd=tmp_path)
    assert not (runs / "Pendulum-v1_2" / "evaluations.npz").exists()
    train(*common, "-n", "20", "-i", str(runs / "Pendulum-v1_2" / "Pendulum-v1.zip"), cwd=tmp_path)
    with np.load(runs / "Pendulum-v1_3" / "evaluations.npz") as log:
        assert list(log["timesteps"]) == [40, 80]
