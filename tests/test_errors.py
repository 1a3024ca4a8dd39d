"""Bad input gets a clear error that names the problem, and never corrupts a model or buffer."""

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.noise import NormalActionNoise

import sb3_tdmpc.common.base as base_module
from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.common.buffers import SequenceReplayBuffer, sequence_buffer_nbytes
from tests.conftest import DictObsEnv, ImageObsEnv, small_kwargs, small_tdmpc_kwargs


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
        (dict(gamma=0.0), r"gamma=0.0: use 'auto' or a number in \(0, 1\]"),
        (dict(gamma=1.5), r"gamma=1.5"),
        (dict(rho=0.0), r"rho=0.0"),
        (dict(rho="sometimes"), r"rho='sometimes'"),
        (dict(tau=0.0), r"tau=0.0 must be in \(0, 1\]"),
        (dict(tau=2.0), r"tau=2.0"),
        (dict(temperature=0.0), r"temperature=0.0 must be > 0"),
        (dict(learning_starts=-1), r"learning_starts=-1: use 'auto' or an integer >= 0"),
        (dict(learning_starts=2.5), r"learning_starts=2.5"),
        (dict(iterations=0), r"iterations=0"),
        (dict(horizon=2.5), r"horizon=2.5 must be an integer"),
        (dict(policy_kwargs=dict(model_size=1, vmin=5.0, vmax=-5.0)), r"vmin=5.0 must be below vmax=-5.0"),
        (dict(optimize_memory_usage=True), r"optimize_memory_usage=True.*use optimize_memory_usage=False"),
        (dict(precision="float16"), r"precision='float16': choose one of"),
        (dict(grad_clip_norm=-1), r"grad_clip_norm=-1: use a number > 0"),
        (dict(grad_clip_norm=0), r"grad_clip_norm=0: use a number > 0"),
        (dict(enc_lr_scale=-1), r"enc_lr_scale=-1: use a number > 0"),
        (dict(enc_lr_scale=0), r"enc_lr_scale=0: use a number > 0"),
        (dict(batch_size=0), r"batch_size=0: use an integer >= 1"),
        (dict(learning_rate=-1e-3), r"learning_rate=-0.001: use a number >= 0 or a schedule"),
        (dict(learning_rate=float("nan")), r"learning_rate=nan"),
        (dict(train_freq=0), r"train_freq=0: use an integer >= 1"),
        (dict(train_freq=(0, "episode")), r"train_freq=\(0, 'episode'\)"),
        (dict(gradient_steps=-2), r"gradient_steps=-2: use -1 \(as many as env steps\) or an integer >= 0"),
        (dict(gradient_steps=float("nan")), r"gradient_steps=nan"),
        (dict(consistency_coef=-1), r"consistency_coef=-1: use a number >= 0"),
        (dict(reward_coef=float("nan")), r"reward_coef=nan"),
        (dict(value_coef=-0.5), r"value_coef=-0.5"),
        (dict(termination_coef=-1), r"termination_coef=-1"),
        (dict(entropy_coef=-1e-4), r"entropy_coef=-0.0001"),
        (dict(prior_coef=float("nan")), r"prior_coef=nan"),
        (dict(constraint_q_scale_threshold=-1), r"constraint_q_scale_threshold=-1"),
        (dict(stats_window_size=0), r"stats_window_size=0: use an integer >= 1"),
    ],
)
def test_impossible_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(**kwargs))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(grad_clip_norm=-1), "grad_clip_norm=-1"),
        (dict(batch_size=0), "batch_size=0"),
        (dict(learning_rate=-1), "learning_rate=-1"),
        (dict(value_coef=float("nan")), "value_coef=nan"),
        (dict(gradient_steps=1.5), "gradient_steps=1.5"),
        (dict(train_freq=-1), "train_freq=-1"),
    ],
)
def test_impossible_tdmpc_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TDMPC("MlpPolicy", "Pendulum-v1", **small_tdmpc_kwargs(**kwargs))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_observation_in_predict(bad):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    obs = np.array([[0.0, 1.0, bad]], np.float32)
    with pytest.raises(ValueError, match=r"NaN or infinite values, at index \[0, 2\].*VecCheckNan"):
        model.predict(obs)
    model.predict(np.zeros((1, 3), np.float32))  # finite observations still plan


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


def test_action_noise_of_another_dimension():
    wrong = NormalActionNoise(mean=np.zeros(3), sigma=0.1 * np.ones(3))
    with pytest.raises(
        ValueError, match=r"action_noise gives samples of shape \(3,\), which do not fit actions of shape \(1, 1\)"
    ):
        TDMPC2("MlpPolicy", "Pendulum-v1", action_noise=wrong, **small_kwargs())
    TDMPC2("MlpPolicy", "Pendulum-v1", action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)), **small_kwargs())


def test_horizon_changed_on_a_built_model():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    model.learn(10)
    model.horizon = 5
    with pytest.raises(ValueError, match=r"horizon was changed to 5 .* windows of horizon=3"):
        model.learn(10, reset_num_timesteps=False)


def test_episode_start_of_the_wrong_length():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    obs = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match=r"episode_start has 3 entries for 2 observation\(s\)"):
        model.predict(obs, episode_start=np.array([True, False, True]))
    model.predict(obs, episode_start=np.array([True, False]))


def test_loading_a_file_of_another_algorithm(tmp_path):
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "sac")
    with pytest.raises(ValueError, match=r"is not a TDMPC2 policy.*saved by another algorithm"):
        TDMPC2.load(tmp_path / "sac")


class FloatImageEnv(gym.Env):
    observation_space = spaces.Box(0.0, 1.0, (3, 64, 64), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros((3, 64, 64), np.float32), {}

    def step(self, action):
        return np.zeros((3, 64, 64), np.float32), 0.0, False, False, {}


def test_float_images_with_cnn_policy_refused_before_the_buffer_exists(monkeypatch):
    def no_allocation(*args, **kwargs):
        raise AssertionError("the replay buffer must not be built")

    monkeypatch.setattr(base_module.SequenceReplayBuffer, "__init__", no_allocation)
    # 1M transitions of 3x64x64 float32 images (and next images) would be about 92 GiB
    with pytest.raises(ValueError, match=r"'CnnPolicy' needs image observations \(uint8 Box"):
        TDMPC2("CnnPolicy", FloatImageEnv(), buffer_size=1_000_000)


def test_replay_buffer_too_large_for_memory(monkeypatch, capsys):
    monkeypatch.setattr(base_module, "available_memory_bytes", lambda: 2**29)
    # 40x40x3 uint8 images and next images, 1-d float32 actions, planner mean/std, reward/done/timeout, segment length
    expected = sequence_buffer_nbytes(100_000, ImageObsEnv.observation_space, ImageObsEnv.action_space)
    assert expected == 100_000 * (2 * 40 * 40 * 3 + 3 * 4 + 3 * 4 + 4)
    with pytest.raises(MemoryError, match=r"buffer_size=100,000 transitions needs about 0.9 GiB, but only 0.5 GiB"):
        TDMPC2("CnnPolicy", ImageObsEnv(), buffer_size=100_000, replay_buffer_class=SequenceReplayBuffer, verbose=1)
    assert "replay buffer of 100,000 transitions needs about 0.90 GiB" in capsys.readouterr().out
    model = TDMPC2(
        "CnnPolicy", ImageObsEnv(), buffer_size=1000, **{k: v for k, v in small_kwargs().items() if k != "buffer_size"}
    )
    assert model.replay_buffer.buffer_size == 1000


def test_buffer_nbytes_matches_the_allocated_arrays():
    model = TDMPC2("MultiInputPolicy", DictObsEnv(), **small_kwargs(buffer_size=500))
    buffer = model.replay_buffer
    arrays = [*buffer.observations.values(), *buffer.next_observations.values()]
    arrays += [buffer.actions, buffer.rewards, buffer.dones, buffer.timeouts, buffer.planner_means, buffer.planner_stds]
    arrays.append(buffer.segment_lengths)
    assert sequence_buffer_nbytes(500, model.observation_space, model.action_space) == sum(a.nbytes for a in arrays)
