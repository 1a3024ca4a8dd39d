"""Bad input gets a clear error that names the problem, and never corrupts a model or buffer."""

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_tdmpc import TDMPC2
from tests.conftest import DictObsEnv, small_kwargs


class DiscreteActionEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (3,), np.float32)
    action_space = spaces.Discrete(3)

    def reset(self, seed=None, options=None):
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, {}


def test_discrete_action_space():
    # SB3's own check (an AssertionError, as for SAC/TD3)
    with pytest.raises(AssertionError, match=r"only supports.*Box.*Discrete\(3\)"):
        TDMPC2("MlpPolicy", DiscreteActionEnv(), **small_kwargs())


def test_unbounded_action_space():
    env = gym.make("Pendulum-v1")
    env.action_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    with pytest.raises(AssertionError, match="finite lower and upper bound"):
        TDMPC2("MlpPolicy", env, **small_kwargs())


def test_dict_obs_with_mlp_policy():
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        TDMPC2("MlpPolicy", DictObsEnv(), **small_kwargs())


def test_box_obs_with_multi_input_policy():
    with pytest.raises(ValueError, match="needs a Dict observation space"):
        TDMPC2("MultiInputPolicy", "Pendulum-v1", **small_kwargs())


def test_image_obs_with_mlp_policy():
    env = gym.make("Pendulum-v1")
    env.observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=r"image observations.*CnnPolicy"):
        TDMPC2("MlpPolicy", env, **small_kwargs())
    with pytest.raises(ValueError, match="'CnnPolicy' needs image observations"):
        TDMPC2("CnnPolicy", "Pendulum-v1", **small_kwargs())
    small_images = gym.make("Pendulum-v1")
    small_images.observation_space = spaces.Box(0, 255, (3, 32, 32), np.uint8)
    with pytest.raises(ValueError, match="at least 39x39 pixels"):
        TDMPC2("CnnPolicy", small_images, **small_kwargs())


def test_buffer_too_small_for_a_window():
    with pytest.raises(ValueError, match="buffer_size"):
        TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(buffer_size=2))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(num_elites=32, num_samples=16), "num_elites"),
        (dict(num_pi_trajs=16, num_samples=16), "num_pi_trajs"),
        (dict(min_std=0.5, max_std=0.1), "min_std"),
        (dict(horizon=0), "horizon"),
        (dict(gamma="sometimes"), "gamma"),
        (dict(episodic="maybe"), "episodic"),
        (dict(policy_kwargs=dict(model_size=3)), "model_size"),
        (dict(policy_kwargs=dict(model_size=1, num_q=1)), "num_q"),
        (dict(policy_kwargs=dict(model_size=1, latent_dim=20, simnorm_dim=8)), "simnorm_dim"),
        (dict(policy_kwargs=dict(model_size=1, episodic=True)), "episodic"),
    ],
)
def test_impossible_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(**kwargs))


def test_wrong_state_shape_in_predict():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    obs = np.zeros(3, np.float32)
    with pytest.raises(ValueError, match=r"state has shape \(2, 3, 1\), expected \(1, 3, 1\)"):
        model.predict(obs, state=np.zeros((2, 3, 1)))


def test_non_finite_loss_stops_and_keeps_saved_model(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=30))
    checkpoint = CheckpointCallback(save_freq=40, save_path=str(tmp_path), name_prefix="tdmpc2")
    model.learn(45, callback=checkpoint)
    saved = tmp_path / "tdmpc2_40_steps.zip"
    assert saved.exists()
    saved_mtime = os.path.getmtime(saved)
    before = [p.detach().clone() for p in model.policy.parameters()]
    # Corrupt the stored rewards: the next update sees NaN in its targets.
    model.replay_buffer.rewards[:] = np.nan
    with pytest.raises(FloatingPointError, match=r"non-finite .*loss.* at update \d+ \(env step \d+\)"):
        model.learn(10, callback=checkpoint, reset_num_timesteps=False)
    for b, p in zip(before, model.policy.parameters(), strict=True):
        assert np.array_equal(b.numpy(), p.detach().numpy()), "a non-finite update must not touch the parameters"
    assert os.path.getmtime(saved) == saved_mtime
    TDMPC2.load(saved)  # the last saved model is intact
