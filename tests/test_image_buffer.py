"""
ImageSequenceReplayBuffer: each frame of stacked image observations stored once, the same windows and the same sampled
batches as SequenceReplayBuffer on the same transitions, its memory, its errors, save/load and its use by the algorithms.
"""

import io
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.common.buffers import SequenceReplayBuffer, sequence_buffer_nbytes
from sb3_tdmpc.common.image_buffers import ImageSequenceReplayBuffer, image_sequence_buffer_nbytes
from sb3_tdmpc.common.prioritized import PrioritizedImageSequenceReplayBuffer, PrioritizedSequenceReplayBuffer
from sb3_tdmpc.envs.wrappers import PixelObservation
from tests.conftest import ImageObsEnv, small_kwargs, small_tdmpc_kwargs

ACTIONS = spaces.Box(-1, 1, (2,), np.float32)


def image_space(frame_stack: int, channels: int = 3, size: int = 12) -> spaces.Box:
    return spaces.Box(0, 255, (frame_stack * channels, size, size), np.uint8)


class FrameStackedEpisodes:
    """
    Transitions of ``n_envs`` env columns as SB3's ``collect_rollouts`` stores them: observations that stack the last
    ``frame_stack`` random frames, episodes of the given lengths (cycled; a done ends one, a timeout or a
    termination at random), the true final observation as ``next_obs`` at an episode end. At reset the first frame
    fills the stack (``padding="first"``, the pixel ids) or zeros do (``"zeros"``, SB3's VecFrameStack).
    """

    def __init__(self, frame_stack, n_envs, lengths, padding="first", channels=3, size=12, seed=0):
        self.rng = np.random.default_rng(seed)
        self.frame_stack, self.n_envs, self.padding = frame_stack, n_envs, padding
        self.frame_shape = (channels, size, size)
        self.lengths = [lengths[(env * 3) % len(lengths) :] + lengths[: (env * 3) % len(lengths)] for env in range(n_envs)]
        self.episode = [0] * n_envs
        self.step_in_episode = [0] * n_envs
        self.stacks = [self._reset_stack() for _ in range(n_envs)]

    def _frame(self) -> np.ndarray:
        return self.rng.integers(0, 256, self.frame_shape, dtype=np.uint8)

    def _reset_stack(self) -> list[np.ndarray]:
        first = self._frame()
        older = first if self.padding == "first" else np.zeros_like(first)
        return [older] * (self.frame_stack - 1) + [first]

    def step(self):
        obs = np.stack([np.concatenate(stack) for stack in self.stacks])
        next_obs, dones, infos = [], [], []
        for env in range(self.n_envs):
            self.stacks[env] = [*self.stacks[env][1:], self._frame()]
            next_obs.append(np.concatenate(self.stacks[env]))
            self.step_in_episode[env] += 1
            lengths = self.lengths[env]
            done = self.step_in_episode[env] >= lengths[self.episode[env] % len(lengths)]
            dones.append(done)
            infos.append({"TimeLimit.truncated": bool(done and self.rng.random() < 0.5)})
            if done:
                self.episode[env] += 1
                self.step_in_episode[env] = 0
                self.stacks[env] = self._reset_stack()
        actions = self.rng.uniform(-1, 1, (self.n_envs, 2)).astype(np.float32)
        rewards = self.rng.normal(size=self.n_envs).astype(np.float32)
        planner = (self.rng.normal(size=(self.n_envs, 2)), self.rng.uniform(0.1, 2, (self.n_envs, 2)))
        return obs, np.stack(next_obs), actions, rewards, np.array(dones), infos, *planner


def assert_same_batches(reference, image_buffer, seeds=range(3), batch_size=16):
    assert image_buffer.n_valid_windows == reference.n_valid_windows
    np.testing.assert_array_equal(image_buffer.segment_lengths, reference.segment_lengths)
    for seed in seeds:
        np.random.seed(seed)
        expected = reference.sample(batch_size)
        np.random.seed(seed)
        got = image_buffer.sample(batch_size)
        assert type(got) is type(expected)
        for name, value in expected._asdict().items():
            if isinstance(value, th.Tensor):
                assert th.equal(getattr(got, name), value), name
            else:
                np.testing.assert_array_equal(getattr(got, name), value, err_msg=name)


@pytest.mark.parametrize(
    ("buffer_classes", "horizon", "frame_stack", "n_envs", "padding"),
    [
        ((SequenceReplayBuffer, ImageSequenceReplayBuffer), 3, 3, 2, "first"),
        ((SequenceReplayBuffer, ImageSequenceReplayBuffer), 3, 3, 2, "zeros"),
        ((SequenceReplayBuffer, ImageSequenceReplayBuffer), 1, 3, 1, "first"),
        ((SequenceReplayBuffer, ImageSequenceReplayBuffer), 5, 2, 3, "zeros"),
        ((SequenceReplayBuffer, ImageSequenceReplayBuffer), 2, 1, 2, "first"),
        ((PrioritizedSequenceReplayBuffer, PrioritizedImageSequenceReplayBuffer), 3, 3, 2, "first"),
    ],
)
def test_samples_the_same_batches_as_the_sequence_buffer(buffer_classes, horizon, frame_stack, n_envs, padding):
    """
    The same episodes (lengths 1 and 2 end inside the stack depth, 7 and 11 run past it) into both buffers, which wrap
    around several times: after every add the valid windows match, and at intervals the sampled batches are identical.
    """
    reference_class, image_class = buffer_classes
    space = image_space(frame_stack)
    kwargs = dict(n_envs=n_envs, horizon=horizon)
    reference = reference_class(23 * n_envs, space, ACTIONS, **kwargs)
    image_buffer = image_class(23 * n_envs, space, ACTIONS, frame_stack=frame_stack, **kwargs)
    episodes = FrameStackedEpisodes(frame_stack, n_envs, [7, 1, 11, 2, 1, 5, 3], padding)
    for step in range(80):
        obs, next_obs, actions, rewards, dones, infos, means, stds = episodes.step()
        for buffer in (reference, image_buffer):
            buffer.add(obs, next_obs, actions, rewards, dones, infos, planner_mean=means, planner_std=stds)
        assert image_buffer.n_valid_windows == reference.n_valid_windows
        if step % 9 == 8 and reference.can_sample():
            assert_same_batches(reference, image_buffer)
    assert image_buffer.full and image_buffer.n_adds == 80
    # every valid stored window rebuilt, not only those drawn
    starts = (np.arange(reference.buffer_size - horizon + 1) + reference.pos) % reference.buffer_size
    for env in range(n_envs):
        rows = starts[reference.segment_lengths[(starts + horizon - 1) % reference.buffer_size, env] >= horizon]
        env_indices = np.full(len(rows), env)
        expected = reference._get_samples(rows, env_indices=env_indices).observations
        assert th.equal(image_buffer._get_samples(rows, env_indices=env_indices).observations, expected)


def test_truncated_episodes_and_reset_start_new_stacks():
    space = image_space(3)
    reference = SequenceReplayBuffer(40, space, ACTIONS, horizon=2)
    image_buffer = ImageSequenceReplayBuffer(40, space, ACTIONS, horizon=2)
    episodes = FrameStackedEpisodes(3, 1, [50])
    for step in range(12):
        if step == 6:
            # a new learn() resets the env: the stored episode is cut, the next transitions start a new one
            for buffer in (reference, image_buffer):
                buffer.truncate_last_episodes()
            episodes.stacks = [episodes._reset_stack()]
        transition = episodes.step()
        for buffer in (reference, image_buffer):
            buffer.add(*transition[:6])
    assert_same_batches(reference, image_buffer)
    image_buffer.reset()
    assert image_buffer.n_adds == 0 and not image_buffer.episode_start_stacks and not image_buffer.can_sample()


def test_each_frame_is_stored_once():
    space = image_space(3, size=16)
    buffer = ImageSequenceReplayBuffer(60, space, ACTIONS, n_envs=2, horizon=3)
    assert buffer.frame_stack == 3 and buffer.frames.shape == (30 + 3, 2, 3, 16, 16)
    assert not hasattr(buffer, "observations") and not hasattr(buffer, "next_observations")
    episodes = FrameStackedEpisodes(3, 2, [10], size=16)
    for _ in range(20):
        buffer.add(*episodes.step()[:6])
    # 2 episodes per column so far: one stored first observation each
    assert sorted(buffer.episode_start_stacks) == [(0, 0), (0, 1), (10, 0), (10, 1)]
    allocated, start_bytes = image_sequence_buffer_nbytes(60, space, ACTIONS, n_envs=2)
    assert buffer.nbytes == allocated + 4 * start_bytes and start_bytes == 9 * 16 * 16
    # frames of the episodes overwritten long ago are dropped with them
    for _ in range(60):
        buffer.add(*episodes.step()[:6])
    assert min(number for number, _ in buffer.episode_start_stacks) >= 80 - 30 - 3 + 1


def test_bytes_per_transition_of_a_million_pixel_transitions():
    """1M transitions of 3 stacked 64x64 RGB frames with 6-d actions: 73.8 GB before, 12.4 GB after."""
    space, actions = image_space(3, size=64), spaces.Box(-1, 1, (6,), np.float32)
    before = sequence_buffer_nbytes(1_000_000, space, actions)
    after, start_bytes = image_sequence_buffer_nbytes(1_000_000, space, actions)
    assert before == 1_000_000 * (2 * 9 * 64 * 64 + 3 * 4 * 6 + 3 * 4 + 4) == 73_816_000_000
    assert after == (1_000_000 + 3) * 3 * 64 * 64 + 1_000_000 * (3 * 4 * 6 + 3 * 4 + 2 * 4)
    assert round(after / 1_000_000) == 12_380 and start_bytes == 36_864  # + 74 B per transition at 500-step episodes
    assert before / after > 5.9


@pytest.mark.parametrize(
    ("space", "kwargs", "message"),
    [
        (spaces.Box(-1, 1, (9, 12, 12), np.float32), {}, r"stores uint8 images.*Use SequenceReplayBuffer"),
        (spaces.Box(-1, 1, (5,), np.float32), {}, r"stores uint8 images.*Use SequenceReplayBuffer"),
        (spaces.Box(0, 255, (12, 12, 9), np.uint8), {}, r"channel-first images.*VecTransposeImage"),
        (image_space(3), {"frame_stack": 2}, r"9 channels, which is not a multiple of frame_stack=2: set frame_stack"),
        (image_space(3), {"frame_stack": 0}, r"frame_stack must be 'auto' or an integer >= 1"),
        (image_space(3), {"optimize_memory_usage": True}, r"does not support optimize_memory_usage=True"),
    ],
)
def test_bad_spaces_and_settings_are_named(space, kwargs, message):
    with pytest.raises(ValueError, match=message):
        ImageSequenceReplayBuffer(20, space, ACTIONS, **kwargs)


def test_auto_frame_stack():
    assert ImageSequenceReplayBuffer(20, image_space(3), ACTIONS).frame_stack == 3
    assert ImageSequenceReplayBuffer(20, spaces.Box(0, 255, (4, 12, 12), np.uint8), ACTIONS).frame_stack == 4
    assert ImageSequenceReplayBuffer(20, image_space(1, size=40), ACTIONS).frame_stack == 1


def test_observations_that_are_not_frame_stacks_are_refused_before_writing():
    buffer = ImageSequenceReplayBuffer(20, image_space(3), ACTIONS, horizon=2)
    # a 9-channel observation whose frames do not shift by one per step (a wrong frame count)
    rng = np.random.default_rng(0)
    obs, next_obs = (rng.integers(0, 256, (1, 9, 12, 12), dtype=np.uint8) for _ in range(2))
    with pytest.raises(ValueError, match=r"does not continue the frame stack of obs: with frame_stack=3.*set frame_stack"):
        buffer.add(obs, next_obs, np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    assert buffer.pos == 0 and buffer.n_adds == 0 and not buffer.episode_start_stacks
    # a transition that does not continue the previous one of its column, though no episode ended
    episodes = FrameStackedEpisodes(3, 1, [10])
    buffer.add(*episodes.step()[:6])
    unrelated = FrameStackedEpisodes(3, 1, [10], seed=1).step()
    with pytest.raises(ValueError, match=r"obs of env column\(s\) \[0\] is not the next_obs of the previous add\(\)"):
        buffer.add(*unrelated[:6])
    assert buffer.pos == 1 and buffer.n_adds == 1
    buffer.truncate_last_episodes()
    buffer.add(*unrelated[:6])  # a new episode may start anywhere
    assert buffer.pos == 2


def test_pickle_round_trip_samples_the_same():
    buffer = ImageSequenceReplayBuffer(30, image_space(3), ACTIONS, horizon=3)
    episodes = FrameStackedEpisodes(3, 1, [4, 9])
    for _ in range(40):
        buffer.add(*episodes.step()[:6])
    assert_same_batches(buffer, pickle.loads(pickle.dumps(buffer)))


class StackedImageEnv(gym.Wrapper):
    """conftest's ImageObsEnv with PixelObservation's frame stacking of its (40, 40, 3) frames."""

    def __init__(self, frame_stack: int = 3):
        env = ImageObsEnv()
        env.render_mode = "rgb_array"
        env.render = env._obs
        env.spec = gym.envs.registration.EnvSpec("StackedImage-v0", max_episode_steps=25)  # its episodes' length
        env.reset(seed=0)
        super().__init__(PixelObservation(env, frame_stack))


def test_algorithms_choose_the_image_buffer_and_keep_the_others(capsys):
    model = TDMPC2("CnnPolicy", StackedImageEnv(), verbose=1, **small_kwargs(buffer_size=100))
    assert type(model.replay_buffer) is ImageSequenceReplayBuffer and model.replay_buffer.frame_stack == 3
    # the printed size is the allocated one
    allocated = model.replay_buffer.nbytes
    printed = f"needs about {allocated / 2**30:.2f} GiB (ImageSequenceReplayBuffer; plus 14 KiB per episode"
    assert printed in capsys.readouterr().out
    tdmpc = TDMPC("CnnPolicy", StackedImageEnv(), **small_tdmpc_kwargs(buffer_size=100))
    assert type(tdmpc.replay_buffer) is PrioritizedImageSequenceReplayBuffer
    assert type(TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs()).replay_buffer) is SequenceReplayBuffer
    explicit = TDMPC2("CnnPolicy", StackedImageEnv(), replay_buffer_class=SequenceReplayBuffer, **small_kwargs())
    assert type(explicit.replay_buffer) is SequenceReplayBuffer
    with pytest.raises(ValueError, match=r"stores uint8 images.*Use SequenceReplayBuffer"):
        TDMPC2("MlpPolicy", "Pendulum-v1", replay_buffer_class=ImageSequenceReplayBuffer, **small_kwargs())
    with pytest.raises(ValueError, match=r"not a multiple of frame_stack=2"):
        TDMPC2("CnnPolicy", StackedImageEnv(), replay_buffer_kwargs=dict(frame_stack=2), **small_kwargs())


def test_learn_save_and_load_replay_buffer(tmp_path):
    model = TDMPC2(
        "CnnPolicy",
        StackedImageEnv(),
        seed=0,
        **small_kwargs(
            learning_starts=30,
            buffer_size=200,
            policy_kwargs=dict(model_size=1, latent_dim=16, mlp_dim=32, num_q=2, num_channels=4),
        ),
    )
    model.learn(45)
    assert model.replay_buffer.n_adds == 45 and model._n_updates > 0
    model.save_replay_buffer(tmp_path / "buffer")
    fresh = TDMPC2("CnnPolicy", StackedImageEnv(), **small_kwargs(buffer_size=200, policy_kwargs=dict(num_channels=4)))
    fresh.load_replay_buffer(tmp_path / "buffer")
    assert type(fresh.replay_buffer) is ImageSequenceReplayBuffer
    assert_same_batches(model.replay_buffer, fresh.replay_buffer)
    fresh.learn(10, reset_num_timesteps=False)  # continues after a cut of the stored episode
    # a buffer of other observations, and a buffer of the plain class, are refused with the fix
    other_shape = TDMPC2("CnnPolicy", StackedImageEnv(frame_stack=2), **small_kwargs(buffer_size=200))
    with pytest.raises(ValueError, match=r"stores observations of Box\(0, 255, \(9, 40, 40\).*\(6, 40, 40\)"):
        other_shape.load_replay_buffer(tmp_path / "buffer")
    plain = SequenceReplayBuffer(200, model.observation_space, model.action_space, horizon=3)
    saved = io.BytesIO()
    pickle.dump(plain, saved)
    (tmp_path / "plain.pkl").write_bytes(saved.getvalue())
    with pytest.raises(ValueError, match=r"it is a SequenceReplayBuffer but the model uses replay_buffer_class=Image"):
        fresh.load_replay_buffer(tmp_path / "plain.pkl")
    assert type(fresh.replay_buffer) is ImageSequenceReplayBuffer
