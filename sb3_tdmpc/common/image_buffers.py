"""
The replay buffer of stacked image observations: each frame stored once, the stacks rebuilt when a window is sampled
(:class:`ImageSequenceReplayBuffer`), with the windows and batches of :class:`~sb3_tdmpc.common.buffers.SequenceReplayBuffer`.
"""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.preprocessing import (
    get_action_dim,
    get_obs_shape,
    is_image_space,
    is_image_space_channels_first,
)
from stable_baselines3.common.vec_env import VecNormalize

from sb3_tdmpc.common.buffers import (
    SequenceReplayBuffer,
    SequenceReplayBufferSamples,
    _check_buffer_args,
    _checked_array,
)


def image_frame_stack(observation_space: spaces.Space, frame_stack: int | str, cls_name: str) -> int:
    """
    Check that an observation space holds channel-first uint8 images of ``frame_stack`` stacked frames.

    :param observation_space: the observation space
    :param frame_stack: frames per observation, or "auto": RGB frames (3 channels each) when the channel count is a
        multiple of 3, else single-channel frames
    :param cls_name: name of the buffer class, for error messages
    :return: the number of frames per observation
    """
    if not (isinstance(observation_space, spaces.Box) and is_image_space(observation_space, check_channels=False)):
        raise ValueError(
            f"{cls_name} stores uint8 images of shape (channels, height, width) with values in [0, 255], one frame at "
            f"a time; got {observation_space}. Use SequenceReplayBuffer for other Box observations (and "
            "DictSequenceReplayBuffer for Dict ones)."
        )
    if not is_image_space_channels_first(observation_space):
        raise ValueError(
            f"{cls_name} needs channel-first images, got shape {observation_space.shape}: wrap the env in SB3's "
            "VecTransposeImage (the algorithms do this themselves for channel-last images)."
        )
    channels = observation_space.shape[0]
    if frame_stack == "auto":
        return channels // 3 if channels % 3 == 0 else channels
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int | np.integer) or frame_stack < 1:
        raise ValueError(f"{cls_name}: frame_stack must be 'auto' or an integer >= 1, got {frame_stack!r}.")
    if channels % frame_stack != 0:
        raise ValueError(
            f"{cls_name}: the observations have {channels} channels, which is not a multiple of frame_stack="
            f"{frame_stack}: set frame_stack to the number of frames the env stacks (3 for the dmc/...-pixels-v0 ids), "
            "or 1 to store each observation whole."
        )
    return int(frame_stack)


def image_sequence_buffer_nbytes(
    buffer_size: int,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    n_envs: int = 1,
    frame_stack: int | str = "auto",
) -> tuple[int, int]:
    """
    Memory of a full :class:`ImageSequenceReplayBuffer`, computed before allocating it.

    :param buffer_size: transitions, all envs together
    :param observation_space: channel-first uint8 image space of ``frame_stack`` stacked frames
    :param action_space: action space
    :param n_envs: number of envs
    :param frame_stack: frames per observation (see :func:`image_frame_stack`)
    :return: ``(allocated bytes, bytes of each episode start's stack)``: each frame once (and ``frame_stack`` more
        per env column), the transition fields and the window bookkeeping; an episode start adds its first observation
    """
    frames = image_frame_stack(observation_space, frame_stack, "ImageSequenceReplayBuffer")
    rows = max(buffer_size // n_envs, 1)
    obs_bytes = int(np.prod(get_obs_shape(observation_space)))
    frame_bytes = obs_bytes // frames
    action_dim = get_action_dim(action_space)
    # actions (float32), planner means and stds; rewards, dones, timeouts; segment lengths and stack depths
    per_transition = 3 * 4 * action_dim + 3 * 4 + 2 * 4
    return (rows + frames) * n_envs * frame_bytes + rows * n_envs * per_transition, obs_bytes


class ImageSequenceReplayBuffer(SequenceReplayBuffer):
    """
    :class:`SequenceReplayBuffer` for image observations that are stacks of the last ``frame_stack`` frames (as the
    ``dmc/<task>-pixels-v0`` ids and SB3's ``VecFrameStack`` make them), storing each frame once: per transition only
    the newest frame of the next observation, plus the first observation of each episode. The stacks are rebuilt when
    a window is sampled, from the frames of the window's own episode (never across an episode start). Windows, their
    rules and the sampled batches are those of :class:`SequenceReplayBuffer` on the same transitions (same random
    draws); 1M transitions of 3 stacked 64x64 RGB frames take about 12 GB instead of 74 GB.

    ``add`` checks that the transitions are frame stacks: the next observation's older ``frame_stack - 1`` frames are
    the observation's newer ones, and an observation that does not start an episode is the previous next observation
    of its env column.

    :param buffer_size: Max number of transitions in the buffer (all envs together)
    :param observation_space: uint8 images of shape ``(frame_stack * channels, height, width)`` (channel-first)
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported, must be False (this buffer is the memory-lean one)
    :param handle_timeout_termination: Handle timeout termination (due to timelimit)
        separately: a timeout ends a window but is not a termination.
        When False, every done is a termination.
    :param horizon: Number of transitions per window (``H``)
    :param random_action_std: Planner std stored for transitions added without planner statistics
        (e.g. random actions of the seeding phase); their planner mean is the action itself.
    :param frame_stack: Frames per observation; "auto": 3-channel (RGB) frames when the channel count is a multiple
        of 3, else 1-channel frames. 1 stores each observation whole (still once per transition).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        horizon: int = 3,
        random_action_std: float = 2.0,
        frame_stack: int | str = "auto",
    ):
        name = type(self).__name__
        _check_buffer_args(name, buffer_size, n_envs, optimize_memory_usage, horizon, random_action_std)
        self.frame_stack = image_frame_stack(observation_space, frame_stack, name)
        # SB3's ReplayBuffer constructor would allocate observations and next observations: only its other fields here.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.actions = np.zeros(
            (self.buffer_size, self.n_envs, self.action_dim), dtype=self._maybe_cast_dtype(action_space.dtype)
        )
        self.rewards = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.dones = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.timeouts = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self._init_sequence_storage(horizon, random_action_std)
        channels, height, width = self.obs_shape
        self.frame_shape = (channels // self.frame_stack, height, width)
        # frames[n % len(frames)]: the newest frame of the next observation of add() number n; `frame_stack` more
        # than rows, so that the frames before the oldest stored observation are still there
        self.frames = np.zeros((self.buffer_size + self.frame_stack, self.n_envs, *self.frame_shape), dtype=np.uint8)
        # min(frame_stack, number of transitions of the episode before this one in its env column)
        self.stack_depths = np.zeros((self.buffer_size, self.n_envs), dtype=np.int32)
        # (add number, env) -> first observation of an episode as (frame_stack, *frame_shape)
        self.episode_start_stacks: dict[tuple[int, int], np.ndarray] = {}
        self.n_adds = 0

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays, the stored first observations of the episodes included."""
        arrays = [self.frames, self.actions, self.rewards, self.dones, self.timeouts, self.planner_means, self.planner_stds]
        arrays += [self.segment_lengths, self.stack_depths]
        return sum(array.nbytes for array in arrays) + sum(stack.nbytes for stack in self.episode_start_stacks.values())

    def reset(self) -> None:
        """
        Reset the buffer (forget all stored transitions).
        """
        super().reset()
        self.episode_start_stacks = {}
        self.n_adds = 0

    def _checked_obs(self, obs: np.ndarray, name: str) -> np.ndarray:
        """Validate one observation batch of ``add()`` (shape ``(n_envs, *obs_shape)``), as stored (uint8)."""
        return _checked_array(obs, (self.n_envs, *self.obs_shape), name).astype(np.uint8, copy=False)

    def _add_numbers(self, rows: np.ndarray) -> np.ndarray:
        """:return: the add() number that wrote each stored row (the newest row is ``n_adds - 1``)"""
        return self.n_adds - 1 - (self.pos - 1 - np.asarray(rows)) % self.buffer_size

    def _episode_starts(self) -> np.ndarray:
        """:return: ``(n_envs,)`` whether the next add() starts an episode in each env column"""
        if self.pos == 0 and not self.full:
            return np.ones(self.n_envs, dtype=bool)
        return self.dones[(self.pos - 1) % self.buffer_size] != 0

    def _frame_sequences(self, start_rows: np.ndarray, env_indices: np.ndarray, length: int) -> np.ndarray:
        """
        The frames of the observations from ``start_rows`` on: frame ``m`` is the ``m``-th frame of the first
        observation's stack, oldest first, for ``m < frame_stack``, then the newest frame of the next observation of
        row ``start + m - frame_stack``; frames before the episode's start come from its first observation.

        :param start_rows: First row of each sequence, shape ``(B,)``
        :param env_indices: Env column of each sequence, shape ``(B,)``
        :param length: Frames per sequence
        :return: ``(length, B, *frame_shape)``
        """
        first_adds = self._add_numbers(start_rows)
        depths = self.stack_depths[start_rows, env_indices]
        slots = (first_adds[None, :] + np.arange(length)[:, None] - self.frame_stack) % len(self.frames)
        frames = self.frames[slots, env_indices[None, :]]
        for window in np.flatnonzero(depths < self.frame_stack):
            depth = int(depths[window])
            stack = self.episode_start_stacks[(int(first_adds[window]) - depth, int(env_indices[window]))]
            from_stack = min(self.frame_stack - depth, length)
            frames[:from_stack, window] = stack[depth : depth + from_stack]
        return frames

    def _stacked(self, frames: np.ndarray) -> np.ndarray:
        """:param frames: ``(T + frame_stack - 1, B, *frame_shape)`` :return: the ``(T, B, *obs_shape)`` observations"""
        windows = np.lib.stride_tricks.sliding_window_view(frames, self.frame_stack, axis=0)  # (T, B, C, H, W, stack)
        return np.moveaxis(windows, -1, 2).reshape(windows.shape[0], windows.shape[1], *self.obs_shape)

    def _check_frame_stacks(self, obs: np.ndarray, next_obs: np.ndarray, starts: np.ndarray) -> None:
        """Refuse transitions whose observations are not the frame stacks this buffer rebuilds (see the class)."""
        name, channels = type(self).__name__, self.frame_shape[0]
        if self.frame_stack > 1:
            broken = np.flatnonzero((next_obs[:, :-channels] != obs[:, channels:]).reshape(self.n_envs, -1).any(axis=1))
            if len(broken):
                raise ValueError(
                    f"add(): next_obs of env column(s) {broken.tolist()} does not continue the frame stack of obs: with "
                    f"frame_stack={self.frame_stack} (frames of {channels} channels), its first "
                    f"{(self.frame_stack - 1) * channels} channels must be the last ones of obs. {name} stores each "
                    "frame once and needs observations that stack the last frames, oldest first: set frame_stack to the "
                    "number of frames the env stacks (1 stores each observation whole), or use SequenceReplayBuffer. "
                    "Nothing was written."
                )
        continuing = np.flatnonzero(~starts)
        if len(continuing):
            previous = np.full(len(continuing), (self.pos - 1) % self.buffer_size)
            previous_next_obs = self._stacked(self._frame_sequences(previous, continuing, self.frame_stack + 1)[1:])[0]
            differs = (previous_next_obs != obs[continuing]).reshape(len(continuing), -1).any(axis=1)
            if differs.any():
                raise ValueError(
                    f"add(): obs of env column(s) {continuing[differs].tolist()} is not the next_obs of the previous "
                    f"add() in that column, whose transition did not end its episode (done=False). {name} rebuilds "
                    "each observation from the frames stored before it: add the transitions of each env in order with "
                    "done=True at episode ends (as SB3's collect_rollouts does), call truncate_last_episodes() before "
                    "adding transitions that do not continue the stored ones, or use SequenceReplayBuffer. "
                    "Nothing was written."
                )

    def add(  # type: ignore[override]
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        planner_mean: np.ndarray | th.Tensor | None = None,
        planner_std: np.ndarray | th.Tensor | None = None,
    ) -> None:
        """
        Add one transition per env: the newest frame of ``next_obs``, and ``obs`` whole where it starts an episode.
        Everything is validated before anything is written.

        :param obs: Observations, shape ``(n_envs, *obs_shape)``
        :param next_obs: Next observations (the true final observation at episode ends)
        :param action: Actions as they should be stored, shape ``(n_envs, action_dim)``
        :param reward: Rewards, shape ``(n_envs,)``
        :param done: Episode ends (terminations and timeouts), shape ``(n_envs,)``
        :param infos: One info dict per env (``"TimeLimit.truncated"`` marks timeouts)
        :param planner_mean: Planner's action mean at the first planning step, shape ``(n_envs, action_dim)``;
            None stores the action itself
        :param planner_std: Planner's action std at the first planning step, shape ``(n_envs, action_dim)``;
            None stores ``random_action_std``
        """
        obs = self._checked_obs(obs, "obs")
        next_obs = self._checked_obs(next_obs, "next_obs")
        action, reward, done, planner_mean, planner_std = self._check_transition(
            action, reward, done, infos, planner_mean, planner_std
        )
        starts = self._episode_starts()
        self._check_frame_stacks(obs, next_obs, starts)
        row, was_full, number = self.pos, self.full, self.n_adds
        stacks = obs.reshape(self.n_envs, self.frame_stack, *self.frame_shape)
        for env in range(self.n_envs):
            # no stored observation reaches back to this episode start any more
            self.episode_start_stacks.pop((number - self.buffer_size - self.frame_stack + 1, env), None)
            if starts[env]:
                self.episode_start_stacks[(number, env)] = stacks[env].copy()
        self.frames[number % len(self.frames)] = next_obs[:, -self.frame_shape[0] :]
        continued = np.minimum(self.stack_depths[(row - 1) % self.buffer_size] + 1, self.frame_stack)
        self.stack_depths[row] = np.where(starts, 0, continued)
        self.actions[row] = action
        self.rewards[row] = reward
        self.dones[row] = done
        if self.handle_timeout_termination:
            self.timeouts[row] = np.array([info.get("TimeLimit.truncated", False) for info in infos])
        self.n_adds += 1
        self.pos = (self.pos + 1) % self.buffer_size
        self.full = self.full or self.pos == 0
        self._record_transition(row, was_full, planner_mean, planner_std)

    def _get_samples(  # type: ignore[override]
        self,
        batch_inds: np.ndarray,
        env: VecNormalize | None = None,
        env_indices: np.ndarray | None = None,
    ) -> SequenceReplayBufferSamples:
        """
        :param batch_inds: Start row of each (valid) window, shape ``(B,)``
        :param env: associated VecNormalize to normalize the observations/rewards
        :param env_indices: Env column of each window, shape ``(B,)``
        :return: Time-major samples, as :class:`SequenceReplayBuffer` returns them
        """
        rows, env_indices = self._window_rows(batch_inds, env_indices)
        frames = self._frame_sequences(rows[0], env_indices, self.horizon + self.frame_stack)
        observations = self._normalize_obs(self._stacked(frames), env)
        return SequenceReplayBufferSamples(self.to_torch(observations), *self._gather_transitions(rows, env_indices, env))
