"""
The ``dmc/<task>-pixels-v0`` ids: the papers' pixel observations (shapes, dtype, stack order, reset, determinism under a
seed, action repeat), their env kwargs, and their zoo entries.
"""

import importlib.util
import os

import gymnasium as gym
import numpy as np
import pytest
import yaml
from gymnasium import spaces

import sb3_tdmpc.envs as tdmpc_envs
from sb3_tdmpc.envs import DMC_TASKS, dmc_pixels_id, paper_task_name, pixel_env_ids
from sb3_tdmpc.envs.dmc import tdmpc_action_repeat
from sb3_tdmpc.envs.wrappers import PixelObservation
from sb3_tdmpc.zoo import HYPERPARAMS_DIR

os.environ.setdefault("MUJOCO_GL", "egl")

HAS_DMC = importlib.util.find_spec("dm_control") is not None and importlib.util.find_spec("shimmy") is not None
needs_dmc = pytest.mark.skipif(not HAS_DMC, reason="dm_control/shimmy not installed (pip install sb3-tdmpc[envs])")

# The tasks with pixel entries in the zoo yml files (the DMControl-100k set both papers report from pixels).
YML_PIXEL_TASKS = ["cartpole-swingup", "reacher-easy", "cup-catch", "finger-spin", "walker-walk", "cheetah-run"]


def frames_of(obs: np.ndarray) -> list[np.ndarray]:
    """The stacked frames of an observation, oldest first, each (3, H, W)."""
    return [obs[index : index + 3] for index in range(0, len(obs), 3)]


def rendered(env: gym.Env) -> np.ndarray:
    """What the env shows now, channel-first (dm_control's render of the same camera and size)."""
    return env.unwrapped.render().transpose(2, 0, 1)


def test_every_dmc_task_has_a_pixel_id():
    assert pixel_env_ids() == [f"dmc/{task}-pixels-v0" for task in DMC_TASKS]
    assert set(pixel_env_ids()) <= set(gym.registry) and not set(pixel_env_ids()) & set(tdmpc_envs.registered_env_ids())
    spec = gym.spec(dmc_pixels_id("cup-catch"))
    assert spec.entry_point == "sb3_tdmpc.envs.dmc:make_dmc_pixels_env" and spec.max_episode_steps == 500
    assert spec.kwargs == {"domain": "ball_in_cup", "task": "catch"}
    # no published curves are from pixels: the pixel ids keep their own task name
    assert paper_task_name("dmc/walker-walk-pixels-v0") == "walker-walk-pixels"


@needs_dmc
def test_observations_stack_the_last_frames_oldest_first_and_reset_repeats_the_first():
    env = gym.make("dmc/walker-walk-pixels-v0", render_size=16)
    assert env.observation_space == spaces.Box(0, 255, (9, 16, 16), np.uint8)
    assert env.action_space == spaces.Box(-1, 1, (6,), np.float32)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 16, 16) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    first = rendered(env)
    assert all(np.array_equal(frame, first) for frame in frames_of(obs))
    env.action_space.seed(0)
    history = [first]
    for _ in range(4):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        history.append(rendered(env))
        assert obs.dtype == np.uint8 and np.isfinite(reward) and not (terminated or truncated)
        expected = ([history[0]] * 3 + history[1:])[-3:]
        assert all(np.array_equal(frame, want) for frame, want in zip(frames_of(obs), expected, strict=True))
    assert not np.array_equal(history[-1], history[0])
    # a new episode starts a new stack, with nothing of the previous one
    obs, _ = env.reset(seed=1)
    assert all(np.array_equal(frame, rendered(env)) for frame in frames_of(obs))
    assert not np.array_equal(obs[-3:], history[-1])
    env.close()


@needs_dmc
def test_same_seed_same_pixels():
    def rollout(seed: int) -> list[np.ndarray]:
        env = gym.make("dmc/cartpole-swingup-pixels-v0", render_size=16)
        observations = [env.reset(seed=seed)[0]]
        actions = np.linspace(-1, 1, 3, dtype=np.float32)
        observations += [env.step(actions[i : i + 1])[0] for i in range(3)]
        env.close()
        return observations

    first, again, other = rollout(3), rollout(3), rollout(4)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])


@needs_dmc
def test_env_kwargs_frames_camera_and_action_repeat():
    env = gym.make("dmc/quadruped-walk-pixels-v0", render_size=16, frame_stack=2)
    assert env.observation_space.shape == (6, 16, 16)
    assert env.unwrapped.render_kwargs == {"height": 16, "width": 16, "camera_id": 2}  # the papers' quadruped camera
    env.close()
    env = gym.make("dmc/walker-walk-pixels-v0", render_size=20, frame_stack=1, camera_id=1, action_repeat=4)
    assert env.observation_space.shape == (3, 20, 20) and env.unwrapped.render_kwargs["camera_id"] == 1
    env.reset(seed=0)
    env.step(env.action_space.sample())
    physics = env.unwrapped._env.physics
    assert physics.data.time == pytest.approx(4 * env.unwrapped._env.control_timestep())
    assert gym.make("dmc/walker-walk-pixels-v0", render_size=20).unwrapped.render_kwargs["camera_id"] == 0
    env.close()
    with pytest.raises(ValueError, match=r"frame_stack must be an integer >= 1"):
        gym.make("dmc/walker-walk-pixels-v0", render_size=16, frame_stack=0)
    with pytest.raises(ValueError, match=r"render_size must be an integer >= 1"):
        gym.make("dmc/walker-walk-pixels-v0", render_size=0)
    with pytest.raises(ValueError, match=r"render_mode='human' is not supported"):
        gym.make("dmc/walker-walk-pixels-v0", render_size=16, render_mode="human")


@needs_dmc
def test_default_is_the_tdmpc2_protocol_at_64x64():
    from stable_baselines3.common.env_checker import check_env

    env = gym.make("dmc/cheetah-run-pixels-v0")
    assert env.observation_space == spaces.Box(0, 255, (9, 64, 64), np.uint8)
    assert env.unwrapped.render_kwargs == {"height": 64, "width": 64, "camera_id": 0}
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 64, 64) and obs.dtype == np.uint8 and obs.flags["C_CONTIGUOUS"]
    env.step(env.action_space.sample())
    physics = env.unwrapped._env.physics
    assert physics.data.time == pytest.approx(2 * env.unwrapped._env.control_timestep())  # action repeat 2
    env.close()


def test_pixel_observation_needs_rgb_rendering():
    with pytest.raises(ValueError, match=r"render_mode='rgb_array'"):
        PixelObservation(gym.make("Pendulum-v1"))


def test_zoo_entries_of_the_pixel_ids():
    configs = {algo: yaml.safe_load((HYPERPARAMS_DIR / f"{algo}.yml").read_text()) for algo in ("tdmpc2", "tdmpc", "sac")}
    for task in YML_PIXEL_TASKS:
        env_id = dmc_pixels_id(task)
        tdmpc2, tdmpc, sac = (configs[algo][env_id] for algo in ("tdmpc2", "tdmpc", "sac"))
        assert tdmpc2["policy"] == tdmpc["policy"] == sac["policy"] == "CnnPolicy"
        # TD-MPC2 and SAC: the same env at the ids' default protocol (64x64, 3 frames, action repeat 2) and budget
        assert "env_kwargs" not in tdmpc2 and "env_kwargs" not in sac and tdmpc2["episodic"] is False
        assert tdmpc2["n_timesteps"] == sac["n_timesteps"] == 250_000
        # TD-MPC: its own protocol, 84x84 at the official action repeat of the domain, pixel learning rate and batch
        assert tdmpc["env_kwargs"] == {"action_repeat": tdmpc_action_repeat(task), "render_size": 84}
        assert tdmpc["n_timesteps"] * tdmpc_action_repeat(task) == 500_000
        assert tdmpc["learning_rate"] == 3e-4 and tdmpc["batch_size"] == 256
        # a buffer that holds the whole run
        assert tdmpc2["buffer_size"] >= tdmpc2["n_timesteps"] and tdmpc["buffer_size"] >= tdmpc["n_timesteps"]


@needs_dmc
def test_sac_cnn_policy_builds_on_the_pixel_id():
    """The identical-tooling comparison: SB3's SAC with its own CnnPolicy on the same env."""
    from stable_baselines3 import SAC

    model = SAC("CnnPolicy", "dmc/cup-catch-pixels-v0", buffer_size=10, learning_starts=5, batch_size=4)
    assert model.observation_space.shape == (9, 64, 64)
    model.learn(6)
    assert model.num_timesteps == 6
