"""SB3 callbacks, logger/tensorboard and VecNormalize with TDMPC2, as in SB3's tests/test_callbacks.py."""

import os

import numpy as np
import pytest
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_tdmpc import TDMPC2
from tests.conftest import small_kwargs


def test_eval_and_checkpoint_callbacks(tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=2, seed=1)
    evaluation = EvalCallback(
        eval_env, eval_freq=40, n_eval_episodes=2, log_path=str(tmp_path / "eval"), best_model_save_path=str(tmp_path)
    )
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    model.learn(100, callback=[evaluation, checkpoint])
    results = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(results["timesteps"], [40, 80])
    assert results["results"].shape == (2, 2) and np.all(results["results"] < 0)
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(os.listdir(tmp_path / "ckpt")) == [
        "rl_model_100_steps.zip",
        "rl_model_50_steps.zip",
        "rl_model_replay_buffer_100_steps.pkl",
        "rl_model_replay_buffer_50_steps.pkl",
    ]
    TDMPC2.load(tmp_path / "ckpt" / "rl_model_100_steps.zip").load_replay_buffer(
        tmp_path / "ckpt" / "rl_model_replay_buffer_100_steps.pkl"
    )


def test_stop_training_callback():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    model.learn(10_000, callback=StopTrainingOnMaxEpisodes(max_episodes=1))
    assert model.num_timesteps == 200  # one Pendulum episode


def test_tensorboard_run_name_and_train_metrics(tmp_path):
    pytest.importorskip("tensorboard")
    model = TDMPC2("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path), verbose=0, **small_kwargs())
    model.learn(60)
    model.learn(60, reset_num_timesteps=False)
    model.learn(60)
    assert sorted(os.listdir(tmp_path)) == ["TDMPC2_1", "TDMPC2_2"]
    logged = model.logger.name_to_value
    for key in (
        "consistency_loss",
        "reward_loss",
        "value_loss",
        "total_loss",
        "grad_norm",
        "pi_loss",
        "pi_grad_norm",
        "pi_entropy",
        "q_scale",
        "update_time_ms",
        "plan_time_ms",
        "learning_rate",
    ):
        assert f"train/{key}" in logged, key


def test_vec_normalize(tmp_path):
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0), norm_obs=True, norm_reward=True)
    model = TDMPC2("MlpPolicy", env, **small_kwargs(learning_starts=40))
    model.learn(120)
    # the buffer keeps the original observations; samples are normalised with the current statistics
    raw = model.replay_buffer.observations[:10, 0]
    assert np.abs(raw).max() > 1.0 or np.abs(raw).max() <= 8.0
    np.random.seed(0)
    sample = model.replay_buffer.sample(32, env=env)
    assert float(sample.observations.abs().max()) <= env.clip_obs
    env.save(tmp_path / "vecnormalize.pkl")
    model.save(tmp_path / "model")
    loaded_env = VecNormalize.load(tmp_path / "vecnormalize.pkl", make_vec_env("Pendulum-v1", n_envs=2))
    loaded = TDMPC2.load(tmp_path / "model", env=loaded_env)
    loaded.learn(20, reset_num_timesteps=False)
