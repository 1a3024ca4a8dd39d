"""MultiInputPolicy on Dict observations that mix images and vectors (SB3's CombinedExtractor layout), both algorithms."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.common.encoders import CombinedEncoder, PixelEncoder, StateEncoder, TDMPCPixelEncoder
from sb3_tdmpc.common.her import HerSequenceReplayBuffer
from sb3_tdmpc.common.policies import check_observation_space
from tests.conftest import small_kwargs, small_tdmpc_kwargs

ALGOS = [TDMPC2, TDMPC]


def kwargs_of(algo, **overrides):
    """The small test settings of the algorithm (CameraEnv's episodes are 20 steps: gamma set)."""
    overrides = {"gamma": 0.9, **overrides}
    return small_kwargs(**overrides) if algo is TDMPC2 else small_tdmpc_kwargs(**overrides)


class CameraEnv(gym.Env):
    """
    A point that must reach the origin, seen by a 40x40 RGB camera and a 20x20 grey one (channel-last, each draws the
    point as a bright square), with its velocity as a vector and a Discrete phase.
    """

    def __init__(self):
        self.observation_space = spaces.Dict(
            {
                "camera": spaces.Box(0, 255, (40, 40, 3), np.uint8),
                "small": spaces.Box(0, 255, (20, 20, 1), np.uint8),
                "velocity": spaces.Box(-1, 1, (2,), np.float32),
                "phase": spaces.Discrete(3),
            }
        )
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        camera = np.zeros((40, 40, 3), np.uint8)
        row, col = ((self.position + 1) * 18).astype(int)
        camera[row : row + 4, col : col + 4] = 255
        small = np.zeros((20, 20, 1), np.uint8)
        small[row // 2 : row // 2 + 2, col // 2 : col // 2 + 2] = 255
        return {"camera": camera, "small": small, "velocity": self.velocity.copy(), "phase": self.steps % 3}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.velocity = np.zeros(2, np.float32)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        self.velocity = np.clip(np.asarray(action, np.float32), -1, 1) * 0.1
        self.position = np.clip(self.position + self.velocity, -1, 1).astype(np.float32)
        self.steps += 1
        return self._obs(), -float(np.linalg.norm(self.position)), False, self.steps >= 20, {}


@pytest.mark.parametrize("algo", ALGOS)
def test_images_and_vectors_encoded_side_by_side(algo):
    model = algo("MultiInputPolicy", CameraEnv(), seed=0, **kwargs_of(algo))
    encoder = model.policy.world_model.encoder[0]
    assert isinstance(encoder, CombinedEncoder) and encoder.image_keys == ["camera", "small"]
    conv = PixelEncoder if algo is TDMPC2 else TDMPCPixelEncoder
    assert all(isinstance(body, conv) for body in encoder.images.values())
    assert isinstance(encoder.vectors, StateEncoder)
    # the images transposed channel-first by SB3 (VecTransposeImage); the 20x20 one padded to 39x39
    assert model.observation_space["camera"].shape == (3, 40, 40) and model.observation_space["small"].shape == (1, 20, 20)
    assert encoder.padding == {"camera": (0, 0, 0, 0), "small": (9, 10, 9, 10)}
    assert encoder.out_dim == sum(body.out_dim for body in encoder.images.values()) + encoder.vectors.out_dim

    env = model.get_env()
    obs = env.reset()
    policy = model.policy
    policy.set_training_mode(False)
    tensors, _ = policy.obs_to_tensor(obs)

    def latent(changed: dict[str, np.ndarray]) -> th.Tensor:
        with th.no_grad():
            entries = {**tensors, **{key: th.as_tensor(value) for key, value in changed.items()}}
            return policy.world_model.encode(policy.preprocess(entries))

    z = latent({})
    assert z.shape == (1, policy.latent_dim)
    for key in ("camera", "small", "velocity", "phase"):
        value = obs[key].copy()
        value = 255 - value if value.dtype == np.uint8 else (value + 1) % 3 if key == "phase" else value + 0.5
        assert not th.allclose(latent({key: value}), z), f"{key} does not reach the latent"


@pytest.mark.parametrize("algo", ALGOS)
def test_images_and_vectors_learn_save_and_load(tmp_path, algo):
    model = algo("MultiInputPolicy", CameraEnv(), seed=0, **kwargs_of(algo, learning_starts=40))
    model.learn(80)
    assert model._n_updates > 0 and model.replay_buffer.observations["camera"].dtype == np.uint8
    actions, _ = model.predict(model.get_env().reset(), deterministic=True)
    assert actions.shape == (1, 2) and np.all(np.abs(actions) <= 1)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model", env=CameraEnv())
    obs = loaded.get_env().reset()
    loaded.policy.set_training_mode(False)  # as predict does: TD-MPC2's conv bodies shift images in training mode
    with th.no_grad():
        z = [m.policy.world_model.encode(m.policy.preprocess(m.policy.obs_to_tensor(obs)[0])) for m in (model, loaded)]
    th.testing.assert_close(z[0], z[1], rtol=0, atol=0)


def test_tdmpc_shifts_the_image_entries_of_an_update():
    model = TDMPC("MultiInputPolicy", CameraEnv(), seed=0, **small_tdmpc_kwargs())
    obs = model.get_env().reset()
    windows = {key: th.as_tensor(np.stack([value] * 3)) for key, value in obs.items()}  # (H + 1, B, ...)
    preprocessed = model.policy.preprocess(windows, leading_dims=2)
    th.manual_seed(0)
    augmented = model.policy.augment(preprocessed)
    for key in ("velocity", "phase"):
        assert augmented[key] is preprocessed[key]
    # the official shift of int(size / 21) pixels: 1 for the 40x40 camera (at least one of its 3 images moved), none
    # for the 20x20 one
    assert augmented["camera"].shape == preprocessed["camera"].shape and augmented["camera"].sum() > 0
    assert not th.equal(augmented["camera"], preprocessed["camera"])
    assert th.equal(augmented["small"], preprocessed["small"])


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("n_envs, vec_env_cls", [(1, None), (2, SubprocVecEnv)])
def test_her_with_image_goals(algo, n_envs, vec_env_cls):
    # SB3's test_her / test_multiprocessing with image_obs_space=True: observation and goals are 36x36 grey images
    def env_fn():
        return BitFlippingEnv(n_bits=4, continuous=True, image_obs_space=True)

    env = make_vec_env(env_fn, n_envs, vec_env_cls=vec_env_cls)
    model = algo(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerSequenceReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        **kwargs_of(algo, learning_starts=100, buffer_size=20_000, gamma=0.99, horizon=3),  # 4-step episodes
    )
    assert model.policy.world_model.encoder[0].image_keys == ["achieved_goal", "desired_goal", "observation"]
    model.learn(150)
    assert model._n_updates > 0
    rewards, _ = evaluate_policy(model, Monitor(env_fn()), n_eval_episodes=2, return_episode_rewards=True)
    assert len(rewards) == 2
    env.close()


def test_entries_that_are_neither_images_nor_vectors_are_refused():
    # (SB3's VecEnvs refuse such spaces before a model is built; the policy's own check names the entry)
    space = spaces.Dict({"camera": CameraEnv().observation_space["camera"], "caption": spaces.Text(8)})
    with pytest.raises(ValueError, match=r"supports Dict observations of images .* entry 'caption' is Text"):
        check_observation_space(space, "MultiInputPolicy", "TDMPC")
    check_observation_space(CameraEnv().observation_space, "MultiInputPolicy", "TDMPC")  # images and vectors: accepted
