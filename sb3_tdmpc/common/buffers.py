"""
Sequence ("model-rollout") replay buffers for TD-MPC2.

They keep Stable-Baselines3's ``ReplayBuffer`` / ``DictReplayBuffer`` storage layout
(arrays of shape ``(buffer_size // n_envs, n_envs, ...)`` with ``pos`` / ``full``),
and sample windows of ``horizon`` consecutive transitions of one environment instead of
single transitions, as needed to train a latent dynamics model with multi-step rollouts.
"""

import math
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.vec_env import VecNormalize


class SequenceReplayBufferSamples(NamedTuple):
    """
    A batch of ``B`` windows of ``H`` consecutive transitions (time-major).

    :param observations: ``(H + 1, B, *obs_shape)``, ``obs_t .. obs_{t+H}``
        (the last one is the true final observation when the window ends an episode)
    :param actions: ``(H, B, action_dim)``, as stored
    :param rewards: ``(H, B, 1)``
    :param terminations: ``(H, B, 1)``, 1.0 where the episode terminated (done and not a timeout)
    :param planner_means: ``(H, B, action_dim)``, planner's action mean at the first planning step
    :param planner_stds: ``(H, B, action_dim)``, planner's action std at the first planning step
    """

    observations: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    terminations: th.Tensor
    planner_means: th.Tensor
    planner_stds: th.Tensor


class DictSequenceReplayBufferSamples(NamedTuple):
    """
    Same as :class:`SequenceReplayBufferSamples` for ``Dict`` observation spaces:
    ``observations[key]`` has shape ``(H + 1, B, *obs_shape[key])``.
    """

    observations: dict[str, th.Tensor]
    actions: th.Tensor
    rewards: th.Tensor
    terminations: th.Tensor
    planner_means: th.Tensor
    planner_stds: th.Tensor


def _check_buffer_args(
    cls_name: str,
    buffer_size: int,
    n_envs: int,
    optimize_memory_usage: bool,
    horizon: int,
    random_action_std: float,
) -> None:
    """
    Validate the constructor arguments shared by the sequence buffers (before any allocation).

    :param cls_name: Name of the buffer class, for error messages
    :param buffer_size: Total number of transitions (all envs together)
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Must be False
    :param horizon: Number of transitions per sampled window
    :param random_action_std: Planner std stored for transitions added without planner statistics
    """
    if optimize_memory_usage:
        raise ValueError(
            f"{cls_name} does not support optimize_memory_usage=True "
            "(windows read observations and next_observations separately); use optimize_memory_usage=False."
        )
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(f"{cls_name}: horizon must be an integer >= 1, got {horizon!r}.")
    if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise ValueError(f"{cls_name}: n_envs must be an integer >= 1, got {n_envs!r}.")
    if buffer_size // n_envs < horizon:
        raise ValueError(
            f"{cls_name}: buffer_size // n_envs = {buffer_size} // {n_envs} = {buffer_size // n_envs} transitions per env, "
            f"which is less than horizon={horizon}, so no window could ever be stored. "
            f"Use buffer_size >= horizon * n_envs = {horizon * n_envs}, or a smaller horizon or fewer envs."
        )
    if not (math.isfinite(random_action_std) and random_action_std > 0):
        raise ValueError(f"{cls_name}: random_action_std must be finite and > 0, got {random_action_std!r}.")


def sequence_buffer_nbytes(
    buffer_size: int, observation_space: spaces.Space, action_space: spaces.Space, n_envs: int = 1
) -> int:
    """
    Memory of a full sequence replay buffer (SB3's storage, with separate next observations, plus the planner
    statistics and the window bookkeeping), computed before allocating it. NumPy allocates lazily, so a too large buffer
    would only fail once it fills up, hours into training.

    :param buffer_size: transitions, all envs together
    :param observation_space: observation space (Box, Dict, Discrete...; stored in its own dtype)
    :param action_space: action space
    :param n_envs: number of envs
    :return: bytes
    """
    rows = max(buffer_size // n_envs, 1) * n_envs
    obs_spaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
    obs_bytes = sum(int(np.prod(get_obs_shape(space))) * np.dtype(space.dtype).itemsize for space in obs_spaces)  # type: ignore[arg-type]
    action_dim = get_action_dim(action_space)
    # observations + next observations; actions (float32), planner means and stds; rewards, dones, timeouts; segments
    per_transition = 2 * obs_bytes + 3 * 4 * action_dim + 3 * 4 + 4
    return rows * per_transition


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation (``MemAvailable`` of ``/proc/meminfo``, or psutil), None if unknown."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        pass
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _checked_array(value: Any, shape: tuple[int, ...], name: str, reshape: bool = False) -> np.ndarray:
    """
    Convert an input of ``add()`` to a numpy array of the given shape, refusing non-finite values.

    :param value: Array-like (numpy array, list, scalar or torch tensor)
    :param shape: Expected shape, starting with ``n_envs``
    :param name: Name of the field, for error messages
    :param reshape: Reshape (as SB3 does for actions and discrete observations) instead of broadcasting
    :return: A new array (a copy, never a view on the input)
    """
    if isinstance(value, th.Tensor):
        value = value.detach().cpu().numpy()
    array = np.asarray(value)
    try:
        array = array.reshape(shape) if reshape else np.broadcast_to(array, shape)
    except ValueError as error:
        raise ValueError(
            f"add(): {name} has shape {array.shape}, expected {shape} (n_envs first); nothing was written."
        ) from error
    if array.dtype.kind in "fc" and not np.all(np.isfinite(array)):
        raise ValueError(f"add(): {name} contains non-finite values (NaN or inf); nothing was written to the buffer.")
    return np.array(array)


def _gather_observation_sequence(
    observations: np.ndarray, next_observations: np.ndarray, rows: np.ndarray, env_indices: np.ndarray
) -> np.ndarray:
    """
    Gather ``[observations[rows[0]], next_observations[rows[0]], ..., next_observations[rows[-1]]]``.

    :param observations: Storage of shape ``(buffer_size, n_envs, *obs_shape)``
    :param next_observations: Storage of shape ``(buffer_size, n_envs, *obs_shape)``
    :param rows: Row indices of the windows, shape ``(H, B)``
    :param env_indices: Env column of each window, shape ``(B,)``
    :return: Array of shape ``(H + 1, B, *obs_shape)``
    """
    first = observations[rows[0], env_indices][None]
    rest = next_observations[rows, env_indices[None, :]]
    return np.concatenate([first, rest], axis=0)


class _SequenceWindowMixin:
    """
    Window bookkeeping and sampling shared by :class:`SequenceReplayBuffer` and :class:`DictSequenceReplayBuffer`.

    Besides SB3's storage it keeps, per row and env column:

    - ``planner_means`` / ``planner_stds``: planner statistics, shape ``(buffer_size, n_envs, action_dim)``
    - ``segment_lengths``: number of consecutive transitions ending at this row with no episode end
      (done, timeouts included) before this row, clipped at ``horizon``. The window whose last transition is
      row ``r`` is valid iff ``segment_lengths[r] == horizon`` and its first row has not been overwritten.
    - ``n_valid_windows``: number of valid windows currently stored (kept up to date by ``add``)

    A window is identified by its start row; with ``size`` stored rows per column and the oldest row
    ``oldest`` (``pos`` once full, else 0), the candidate starts are ``(oldest + s) % buffer_size``
    for ``s in [0, size - horizon]``, which are exactly the windows that are chronologically contiguous
    and do not span the write head.
    """

    # Attributes provided by SB3's (Dict)ReplayBuffer
    buffer_size: int
    n_envs: int
    action_dim: int
    pos: int
    full: bool
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray
    handle_timeout_termination: bool
    to_torch: Any
    _normalize_reward: Any

    # Attributes added here
    horizon: int
    random_action_std: float
    planner_means: np.ndarray
    planner_stds: np.ndarray
    segment_lengths: np.ndarray
    n_valid_windows: int

    # Rejection rounds before falling back to enumerating the valid windows (a shortfall after one round is rare)
    _max_rejection_rounds = 4

    def _init_sequence_storage(self, horizon: int, random_action_std: float) -> None:
        """
        Allocate the extra storage (call after SB3's constructor).

        :param horizon: Number of transitions per window
        :param random_action_std: Planner std stored for transitions added without planner statistics
        """
        self.horizon = int(horizon)
        self.random_action_std = float(random_action_std)
        self.planner_means = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)
        self.planner_stds = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)
        self.segment_lengths = np.zeros((self.buffer_size, self.n_envs), dtype=np.int32)
        self.n_valid_windows = 0

    def reset(self) -> None:
        """
        Reset the buffer (forget all stored transitions).
        """
        super().reset()  # type: ignore[misc]
        self.n_valid_windows = 0

    def _check_transition(
        self,
        action: Any,
        reward: Any,
        done: Any,
        infos: list[dict[str, Any]],
        planner_mean: Any,
        planner_std: Any,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Validate the non-observation inputs of ``add()`` and fill in the planner statistics defaults.

        :return: ``(action, reward, done, planner_mean, planner_std)`` as arrays of the storage shapes
        """
        action_shape = (self.n_envs, self.action_dim)
        action = _checked_array(action, action_shape, "action", reshape=True)
        reward = _checked_array(reward, (self.n_envs,), "reward")
        done = _checked_array(done, (self.n_envs,), "done")
        if self.handle_timeout_termination and len(infos) != self.n_envs:
            raise ValueError(f"add(): infos has {len(infos)} entries, expected n_envs={self.n_envs}; nothing was written.")
        if planner_mean is None:
            planner_mean = action.astype(np.float32)
        else:
            planner_mean = _checked_array(planner_mean, action_shape, "planner_mean", reshape=True)
        if planner_std is None:
            planner_std = np.full(action_shape, self.random_action_std, dtype=np.float32)
        else:
            planner_std = _checked_array(planner_std, action_shape, "planner_std", reshape=True)
        return action, reward, done, planner_mean, planner_std

    def add(  # type: ignore[no-untyped-def]
        self,
        obs,
        next_obs,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        planner_mean: np.ndarray | th.Tensor | None = None,
        planner_std: np.ndarray | th.Tensor | None = None,
    ) -> None:
        """
        Add one transition per env. Everything is validated before anything is written.

        :param obs: Observations, shape ``(n_envs, *obs_shape)`` (a dict of them for Dict spaces)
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
        obs = self._checked_obs(obs, "obs")  # type: ignore[attr-defined]
        next_obs = self._checked_obs(next_obs, "next_obs")  # type: ignore[attr-defined]
        action, reward, done, planner_mean, planner_std = self._check_transition(
            action, reward, done, infos, planner_mean, planner_std
        )
        row, was_full = self.pos, self.full
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]
        self._record_transition(row, was_full, planner_mean, planner_std)

    def _record_transition(self, row: int, was_full: bool, planner_mean: np.ndarray, planner_std: np.ndarray) -> None:
        """
        Update the sequence bookkeeping after SB3's ``add()`` wrote row ``row``.

        :param row: Row that was written (``pos`` before the write)
        :param was_full: ``full`` before the write
        :param planner_mean: Planner means, shape ``(n_envs, action_dim)``
        :param planner_std: Planner stds, shape ``(n_envs, action_dim)``
        """
        horizon, length = self.horizon, self.buffer_size
        if was_full:
            # The oldest row is overwritten: the oldest window (start `row`, last row `row + horizon - 1`) disappears.
            # Read before `segment_lengths[row]` is rewritten (horizon == 1).
            removed_last = (row + horizon - 1) % length
            self.n_valid_windows -= int(np.count_nonzero(self.segment_lengths[removed_last] >= horizon))
        if row == 0 and not was_full:
            segment = np.ones(self.n_envs, dtype=np.int32)
        else:
            previous = (row - 1) % length
            continued = np.minimum(self.segment_lengths[previous] + 1, horizon)
            segment = np.where(self.dones[previous] != 0, 1, continued).astype(np.int32)
        self.segment_lengths[row] = segment
        self.n_valid_windows += int(np.count_nonzero(segment >= horizon))
        if not self.handle_timeout_termination:
            # SB3's add() writes timeouts only with timeout handling: clear the mark a cut
            # (truncate_last_episodes) may have left in this row, so that a termination stored here stays one
            self.timeouts[row] = 0.0
        self.planner_means[row] = planner_mean
        self.planner_stds[row] = planner_std

    def set_last_planner_stats(self, planner_mean: np.ndarray, planner_std: np.ndarray) -> None:
        """
        Record the planner statistics of the transitions written by the last ``add()`` (the algorithm calls SB3's
        ``_store_transition``, which adds without them).

        :param planner_mean: Planner means, shape ``(n_envs, action_dim)``
        :param planner_std: Planner stds, shape ``(n_envs, action_dim)``
        """
        shape = (self.n_envs, self.action_dim)
        row = (self.pos - 1) % self.buffer_size
        # both checked before either is written: a refused call leaves the row as it was
        means = _checked_array(planner_mean, shape, "planner_mean", reshape=True)
        stds = _checked_array(planner_std, shape, "planner_std", reshape=True)
        self.planner_means[row], self.planner_stds[row] = means, stds

    def truncate_last_episodes(self) -> None:
        """
        Mark the newest transition of every env column as a time-limit end, so that transitions added after an
        environment reset (e.g. a new ``learn()`` call) never form a window with the interrupted episode.
        A newest transition that already ends its episode is left as it is (a termination stays a termination).
        """
        if self.pos == 0 and not self.full:
            return
        row = (self.pos - 1) % self.buffer_size
        running = self.dones[row] == 0
        self.timeouts[row, running] = 1.0
        self.dones[row, running] = 1.0

    def can_sample(self) -> bool:
        """
        :return: Whether at least one valid window of ``horizon`` transitions is stored.
        """
        return self.n_valid_windows > 0

    def _no_window_message(self) -> str:
        stored = self.buffer_size if self.full else self.pos
        if stored < self.horizon:
            return (
                f"{type(self).__name__}.sample(): no window of horizon={self.horizon} transitions can be sampled yet: "
                f"{stored} transition(s) stored per env, at least {self.horizon} consecutive ones are needed "
                f"({self.horizon - stored} more add() call(s), i.e. {self.horizon * self.n_envs} transitions "
                f"in total with n_envs={self.n_envs}). Check can_sample() before sampling."
            )
        return (
            f"{type(self).__name__}.sample(): no window of horizon={self.horizon} transitions can be sampled: "
            f"a window needs {self.horizon} consecutive transitions of one env with no episode end (done or timeout) "
            "before its last transition, and every stored episode segment is shorter. Check can_sample() before sampling."
        )

    def _sample_window_starts(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Draw ``batch_size`` valid windows uniformly (with replacement) among all valid windows.

        Candidates ``(start, env)`` are drawn uniformly and the invalid ones rejected (expected cost
        ``O(batch_size / acceptance rate)``); when that would cost more than enumerating all candidates
        (episodes mostly shorter than the horizon), the valid windows are enumerated instead.

        :param batch_size: Number of windows
        :return: ``(start_rows, env_indices)``, each of shape ``(batch_size,)``
        """
        if batch_size < 1:
            raise ValueError(f"sample(): batch_size must be >= 1, got {batch_size}.")
        if not self.can_sample():
            raise RuntimeError(self._no_window_message())
        horizon, length, n_envs = self.horizon, self.buffer_size, self.n_envs
        size = length if self.full else self.pos
        oldest = self.pos if self.full else 0
        n_starts = size - horizon + 1
        n_candidates = n_starts * n_envs
        acceptance = self.n_valid_windows / n_candidates

        starts: list[np.ndarray] = []
        envs: list[np.ndarray] = []
        n_missing = batch_size
        if batch_size / acceptance < n_candidates:
            for _ in range(self._max_rejection_rounds):
                n_draw = math.ceil(1.2 * n_missing / acceptance) + 8
                candidates = np.random.randint(0, n_candidates, size=n_draw)
                start_rows = (oldest + candidates // n_envs) % length
                env_indices = candidates % n_envs
                valid = self.segment_lengths[(start_rows + horizon - 1) % length, env_indices] >= horizon
                start_rows, env_indices = start_rows[valid][:n_missing], env_indices[valid][:n_missing]
                starts.append(start_rows)
                envs.append(env_indices)
                n_missing -= len(start_rows)
                if n_missing == 0:
                    break
        if n_missing > 0:
            all_starts = (oldest + np.arange(n_starts)) % length
            valid_flat = np.flatnonzero(self.segment_lengths[(all_starts + horizon - 1) % length] >= horizon)
            if len(valid_flat) != self.n_valid_windows:  # pragma: no cover - internal consistency check
                raise RuntimeError(
                    f"Internal error: {len(valid_flat)} valid windows found but n_valid_windows={self.n_valid_windows}."
                )
            picked = valid_flat[np.random.randint(0, len(valid_flat), size=n_missing)]
            starts.append(all_starts[picked // n_envs])
            envs.append(picked % n_envs)
        return np.concatenate(starts), np.concatenate(envs)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> Any:
        """
        Sample windows of ``horizon`` consecutive transitions, uniformly among all valid windows.

        :param batch_size: Number of windows ``B``
        :param env: associated VecNormalize to normalize the observations/rewards when sampling
        :return: Time-major samples (:class:`SequenceReplayBufferSamples`, or :class:`DictSequenceReplayBufferSamples`
            for Dict observations)
        """
        start_rows, env_indices = self._sample_window_starts(batch_size)
        return self._get_samples(start_rows, env=env, env_indices=env_indices)  # type: ignore[attr-defined]

    def _window_rows(self, start_rows: np.ndarray, env_indices: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """
        :param start_rows: First row of each window, shape ``(B,)``
        :param env_indices: Env column of each window, shape ``(B,)``
        :return: ``(rows, env_indices)`` with rows of shape ``(H, B)`` (wrapping around the storage)
        """
        if env_indices is None:
            raise ValueError("_get_samples() needs env_indices: sample windows with sample().")
        start_rows = np.asarray(start_rows)
        rows = (start_rows[None, :] + np.arange(self.horizon)[:, None]) % self.buffer_size
        return rows, np.asarray(env_indices)

    def _stored_rewards_and_terminations(self, rows: np.ndarray, env_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param rows: Row indices of the windows, shape ``(H, B)``
        :param env_indices: Env column of each window, shape ``(B,)``
        :return: ``(rewards, terminations)`` as stored (not normalized), each of shape ``(H, B)``
        """
        columns = env_indices[None, :]
        # Only dones that are not due to timeouts are terminations (timeouts stay 0 without handle_timeout_termination)
        terminations = self.dones[rows, columns] * (1 - self.timeouts[rows, columns])
        return self.rewards[rows, columns], terminations

    def _gather_transitions(
        self,
        rows: np.ndarray,
        env_indices: np.ndarray,
        env: VecNormalize | None,
        rewards_and_terminations: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        :param rows: Row indices of the windows, shape ``(H, B)``
        :param env_indices: Env column of each window, shape ``(B,)``
        :param env: associated VecNormalize to normalize the rewards
        :param rewards_and_terminations: raw ``(rewards, terminations)`` of shape ``(H, B)`` to use instead of the
            stored ones (e.g. recomputed for relabeled goals); None reads them from the storage
        :return: ``(actions, rewards, terminations, planner_means, planner_stds)``, time-major tensors
        """
        columns = env_indices[None, :]
        raw_rewards, terminations = rewards_and_terminations or self._stored_rewards_and_terminations(rows, env_indices)
        rewards = self._normalize_reward(raw_rewards, env)[..., None]
        return (
            self.to_torch(self.actions[rows, columns]),
            self.to_torch(rewards.astype(np.float32)),
            self.to_torch(terminations[..., None].astype(np.float32)),
            self.to_torch(self.planner_means[rows, columns]),
            self.to_torch(self.planner_stds[rows, columns]),
        )


class SequenceReplayBuffer(_SequenceWindowMixin, ReplayBuffer):
    """
    Replay buffer sampling windows of ``horizon`` consecutive transitions of one env (for TD-MPC2).

    Uses SB3's ``ReplayBuffer`` storage. A window is ``horizon`` consecutive transitions ``i .. i + H - 1``
    of one env column, with observations ``[obs_i, next_obs_i, ..., next_obs_{i+H-1}]``; it never crosses an
    episode end (done, timeouts included) except at its last transition, and never spans the write head.

    :param buffer_size: Max number of transitions in the buffer (all envs together)
    :param observation_space: Observation space (not ``Dict``, see :class:`DictSequenceReplayBuffer`)
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported, must be False
    :param handle_timeout_termination: Handle timeout termination (due to timelimit)
        separately: a timeout ends a window but is not a termination.
        When False, every done is a termination.
    :param horizon: Number of transitions per window (``H``)
    :param random_action_std: Planner std stored for transitions added without planner statistics
        (e.g. random actions of the seeding phase); their planner mean is the action itself.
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
    ):
        _check_buffer_args(type(self).__name__, buffer_size, n_envs, optimize_memory_usage, horizon, random_action_std)
        if isinstance(observation_space, spaces.Dict):
            raise ValueError(f"{type(self).__name__} does not support Dict observation spaces, use DictSequenceReplayBuffer.")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self._init_sequence_storage(horizon, random_action_std)

    def _checked_obs(self, obs: np.ndarray, name: str) -> np.ndarray:
        """Validate one observation batch of ``add()`` (shape ``(n_envs, *obs_shape)``, finite values)."""
        discrete = isinstance(self.observation_space, spaces.Discrete)
        return _checked_array(obs, (self.n_envs, *self.obs_shape), name, reshape=discrete)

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
        :return: Time-major samples
        """
        rows, env_indices = self._window_rows(batch_inds, env_indices)
        observations = _gather_observation_sequence(self.observations, self.next_observations, rows, env_indices)
        observations = self._normalize_obs(observations, env)
        return SequenceReplayBufferSamples(self.to_torch(observations), *self._gather_transitions(rows, env_indices, env))


class DictSequenceReplayBuffer(_SequenceWindowMixin, DictReplayBuffer):
    """
    :class:`SequenceReplayBuffer` for ``Dict`` observation spaces (SB3's ``DictReplayBuffer`` storage).

    :param buffer_size: Max number of transitions in the buffer (all envs together)
    :param observation_space: Dict observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported, must be False
    :param handle_timeout_termination: Handle timeout termination (due to timelimit)
        separately: a timeout ends a window but is not a termination.
        When False, every done is a termination.
    :param horizon: Number of transitions per window (``H``)
    :param random_action_std: Planner std stored for transitions added without planner statistics
        (e.g. random actions of the seeding phase); their planner mean is the action itself.
    """

    observation_space: spaces.Dict
    obs_shape: dict[str, tuple[int, ...]]  # type: ignore[assignment]
    observations: dict[str, np.ndarray]  # type: ignore[assignment]
    next_observations: dict[str, np.ndarray]  # type: ignore[assignment]

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        horizon: int = 3,
        random_action_std: float = 2.0,
    ):
        _check_buffer_args(type(self).__name__, buffer_size, n_envs, optimize_memory_usage, horizon, random_action_std)
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"{type(self).__name__} needs a Dict observation space, got {observation_space}; use SequenceReplayBuffer."
            )
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self._init_sequence_storage(horizon, random_action_std)

    def _checked_obs(self, obs: dict[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
        if not isinstance(obs, dict) or set(obs) != set(self.obs_shape):
            keys = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
            raise ValueError(
                f"add(): {name} must be a dict with keys {sorted(self.obs_shape)}, got {keys}; nothing was written."
            )
        return {
            key: _checked_array(
                obs[key],
                (self.n_envs, *shape),
                f"{name}[{key!r}]",
                reshape=isinstance(self.observation_space.spaces[key], spaces.Discrete),
            )
            for key, shape in self.obs_shape.items()
        }

    def _get_samples(  # type: ignore[override]
        self,
        batch_inds: np.ndarray,
        env: VecNormalize | None = None,
        env_indices: np.ndarray | None = None,
    ) -> DictSequenceReplayBufferSamples:
        """
        :param batch_inds: Start row of each (valid) window, shape ``(B,)``
        :param env: associated VecNormalize to normalize the observations/rewards
        :param env_indices: Env column of each window, shape ``(B,)``
        :return: Time-major samples
        """
        rows, env_indices = self._window_rows(batch_inds, env_indices)
        observations = {
            key: _gather_observation_sequence(self.observations[key], self.next_observations[key], rows, env_indices)
            for key in self.observations
        }
        rewards_and_terminations = self._relabel_windows(observations, rows, env_indices)
        normalized = self._normalize_obs(observations, env)
        assert isinstance(normalized, dict)
        return DictSequenceReplayBufferSamples(
            {key: self.to_torch(value) for key, value in normalized.items()},
            *self._gather_transitions(rows, env_indices, env, rewards_and_terminations),
        )

    def _relabel_windows(
        self, observations: dict[str, np.ndarray], rows: np.ndarray, env_indices: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """
        Hook for relabeling sampled windows before normalization (hindsight goals, see
        :class:`~sb3_tdmpc.common.her.HerSequenceReplayBuffer`); here windows are returned as stored.

        :param observations: raw window observations ``(H + 1, B, ...)`` per key, changed in place by a relabeling
        :param rows: ``(H, B)`` rows of the windows
        :param env_indices: ``(B,)`` env columns of the windows
        :return: raw ``(rewards, terminations)`` of shape ``(H, B)`` replacing the stored ones, or None
        """
        return None
