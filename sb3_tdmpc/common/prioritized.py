"""
Prioritized replay of sequence windows (Schaul et al., 2016, "Prioritized Experience Replay"), as TD-MPC trains with it.

A window (``horizon`` consecutive transitions of one env, :class:`~sb3_tdmpc.common.buffers.SequenceReplayBuffer`'s
rules) is drawn with probability ``P(i) = p_i^alpha / sum_k p_k^alpha`` over the valid windows, where ``p_i`` is the
value error of its last update (the algorithm calls :meth:`update_priorities`), and a window that becomes valid gets
the largest priority currently stored (1 in an empty buffer). Samples carry the importance weights
``w_i = (N P(i))^-beta / max_j w_j`` (over the batch), which the algorithm multiplies into its per-window losses.

Both the sampling mass and the largest priority live in segment trees over the (row, env) windows, so an ``add``,
a batch of priority updates and a batch draw cost ``O(log buffer_size)`` per window.
"""

import math
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecNormalize

from sb3_tdmpc.common.buffers import DictSequenceReplayBuffer, SequenceReplayBuffer
from sb3_tdmpc.common.image_buffers import ImageSequenceReplayBuffer


class PrioritizedSequenceReplayBufferSamples(NamedTuple):
    """
    Windows as :class:`~sb3_tdmpc.common.buffers.SequenceReplayBufferSamples` (or its Dict variant), with what
    prioritized replay adds.

    :param observations: ``(H + 1, B, *obs_shape)`` (a dict of them for Dict observations)
    :param actions: ``(H, B, action_dim)``
    :param rewards: ``(H, B, 1)``
    :param terminations: ``(H, B, 1)``
    :param planner_means: ``(H, B, action_dim)``
    :param planner_stds: ``(H, B, action_dim)``
    :param weights: ``(B, 1)`` importance weights, the largest of the batch 1
    :param indices: ``(B,)`` ids of the windows, for :meth:`PrioritizedSequenceReplayBuffer.update_priorities`
    """

    observations: th.Tensor | dict[str, th.Tensor]
    actions: th.Tensor
    rewards: th.Tensor
    terminations: th.Tensor
    planner_means: th.Tensor
    planner_stds: th.Tensor
    weights: th.Tensor
    indices: np.ndarray


class SegmentTree:
    """
    A complete binary tree over ``capacity`` leaves in which every node holds ``operation`` of its two children
    (``np.add``: subtree sums, ``np.maximum``: subtree maxima); leaves are written and read a batch at a time.

    :param capacity: number of leaves (rounded up to a power of two; the extra leaves stay 0)
    :param operation: ``np.add`` or ``np.maximum``
    """

    def __init__(self, capacity: int, operation: np.ufunc):
        self.capacity = 1 << max(0, (capacity - 1).bit_length())
        self.operation = operation
        self.nodes = np.zeros(2 * self.capacity, dtype=np.float64)

    @property
    def root(self) -> float:
        """``operation`` over all leaves."""
        return float(self.nodes[1])

    def __getitem__(self, leaves: np.ndarray) -> np.ndarray:
        return self.nodes[np.asarray(leaves) + self.capacity]

    def __setitem__(self, leaves: np.ndarray, values: np.ndarray) -> None:
        nodes = np.asarray(leaves, dtype=np.int64).reshape(-1) + self.capacity
        self.nodes[nodes] = values
        # All leaves are at the same depth: recompute their ancestors one level at a time, up to the root (node 1).
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            self.nodes[nodes] = self.operation(self.nodes[2 * nodes], self.nodes[2 * nodes + 1])
            nodes = np.unique(nodes // 2)

    def clear(self) -> None:
        """Set every leaf (and node) to 0."""
        self.nodes[:] = 0.0

    def find_prefix_sum(self, masses: np.ndarray) -> np.ndarray:
        """
        For a sum tree: the leaf where the running sum of the leaves passes each mass, i.e. leaf ``i`` for masses in
        ``[sum(leaves[:i]), sum(leaves[:i + 1]))``. Only leaves with a positive value are returned (a mass rounded onto
        the edge of an empty subtree goes to its non-empty sibling).

        :param masses: values in ``[0, root)``
        :return: leaf indices, same shape
        """
        masses = np.array(masses, dtype=np.float64)
        nodes = np.ones(masses.shape, dtype=np.int64)
        while nodes.size and nodes.flat[0] < self.capacity:
            left = 2 * nodes
            left_mass = self.nodes[left]
            go_right = (masses >= left_mass) & (self.nodes[left + 1] > 0)
            masses = np.where(go_right, masses - left_mass, masses)
            nodes = left + go_right
        return nodes - self.capacity


class _PrioritizedWindowMixin:
    """
    Prioritized sampling of the windows of a sequence replay buffer (:class:`PrioritizedSequenceReplayBuffer`,
    :class:`DictPrioritizedSequenceReplayBuffer`); the window rules, storage, ``add`` and ``_get_samples`` are the
    plain buffer's. A window's id is ``start_row * n_envs + env``.
    """

    # Attributes provided by the sequence replay buffers
    buffer_size: int
    n_envs: int
    horizon: int
    segment_lengths: np.ndarray
    n_valid_windows: int
    to_torch: Any
    can_sample: Any
    _no_window_message: Any
    _get_samples: Any

    # Added to every priority so that no valid window gets probability 0 (the official TD-MPC code's epsilon).
    priority_epsilon = 1e-6
    # Memory of the two trees: 2 float64 nodes per window each, the leaves rounded up to a power of two.
    extra_nbytes_per_transition = 2 * 2 * 8 * 2

    def __init__(self, *args: Any, alpha: float = 0.6, beta: float = 0.4, **kwargs: Any):
        for name, value in (("alpha", alpha), ("beta", beta)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{type(self).__name__}: {name} must be a finite number >= 0, got {value!r}.")
        super().__init__(*args, **kwargs)
        self.alpha = float(alpha)
        self.beta = float(beta)
        n_windows = self.buffer_size * self.n_envs
        # Leaves: p^alpha of every valid window (the sampling mass), and p itself (its maximum is a new window's p).
        self.sampling_masses = SegmentTree(n_windows, np.add)
        self.priorities = SegmentTree(n_windows, np.maximum)

    def reset(self) -> None:
        """Reset the buffer (forget all stored transitions and their priorities)."""
        super().reset()  # type: ignore[misc]
        if hasattr(self, "priorities"):
            self.sampling_masses.clear()
            self.priorities.clear()

    def max_priority(self) -> float:
        """The largest priority of the stored windows (1 when there is none), which new windows get."""
        largest = self.priorities.root
        return largest if largest > 0 else 1.0

    def _set_priorities(self, window_ids: np.ndarray, priorities: np.ndarray) -> None:
        """Priorities of windows, 0 for those that cannot be sampled (whatever alpha, 0^0 included)."""
        self.priorities[window_ids] = priorities
        self.sampling_masses[window_ids] = np.where(priorities > 0, priorities**self.alpha, 0.0)

    def _record_transition(self, row: int, was_full: bool, planner_mean: np.ndarray, planner_std: np.ndarray) -> None:
        """
        After writing row ``row``: the window starting there now spans the write head (its rows hold the newest and the
        oldest data) and leaves the draw; the window ending there enters it at the largest priority, if it lies in one
        episode segment.
        """
        super()._record_transition(row, was_full, planner_mean, planner_std)  # type: ignore[misc]
        envs = np.arange(self.n_envs)
        self._set_priorities(row * self.n_envs + envs, np.zeros(self.n_envs))
        complete = self.segment_lengths[row] >= self.horizon
        start = (row - self.horizon + 1) % self.buffer_size
        self._set_priorities(start * self.n_envs + envs, np.where(complete, self.max_priority(), 0.0))

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> PrioritizedSequenceReplayBufferSamples:
        """
        Sample windows with probability ``p^alpha / sum(p^alpha)`` (with replacement), with their importance weights.

        :param batch_size: Number of windows ``B``
        :param env: associated VecNormalize to normalize the observations/rewards when sampling
        :return: Time-major samples with ``weights`` and ``indices``
        """
        if batch_size < 1:
            raise ValueError(f"sample(): batch_size must be >= 1, got {batch_size}.")
        if not self.can_sample():
            raise RuntimeError(self._no_window_message())
        total_mass = self.sampling_masses.root
        window_ids = self.sampling_masses.find_prefix_sum(np.random.random(batch_size) * total_mass)
        probabilities = self.sampling_masses[window_ids] / total_mass
        weights = (self.n_valid_windows * probabilities) ** -self.beta
        samples = self._get_samples(window_ids // self.n_envs, env=env, env_indices=window_ids % self.n_envs)
        importance = self.to_torch((weights / weights.max()).astype(np.float32)[:, None])
        return PrioritizedSequenceReplayBufferSamples(*samples, weights=importance, indices=window_ids)

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray | th.Tensor) -> None:
        """
        Set the priorities of sampled windows to their new value errors (plus :attr:`priority_epsilon`). Windows that
        left the buffer since they were sampled are skipped while no new window has taken their index (a window's
        index is its start row and env column: a new window takes it ``horizon`` adds after the overwrite, or at once
        for ``horizon=1``), so priorities are meant to be set right after the update of the sample, as the algorithms
        do; of a window sampled several times, the last value counts.

        :param indices: the ``indices`` of a sample, shape ``(B,)``
        :param priorities: value errors, ``B`` finite values >= 0
        """
        if isinstance(priorities, th.Tensor):
            priorities = priorities.detach().float().cpu().numpy()
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        priorities = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if priorities.shape != indices.shape:
            raise ValueError(f"update_priorities(): {priorities.size} priorities for {indices.size} windows.")
        if not (np.all(np.isfinite(priorities)) and np.all(priorities >= 0)):
            raise ValueError("update_priorities(): priorities must be finite and >= 0 (value errors).")
        still_valid = self.priorities[indices] > 0
        if not still_valid.any():
            return  # every window left (or an empty batch): nothing to set
        self._set_priorities(indices[still_valid], priorities[still_valid] + self.priority_epsilon)


class PrioritizedSequenceReplayBuffer(_PrioritizedWindowMixin, SequenceReplayBuffer):
    """
    :class:`~sb3_tdmpc.common.buffers.SequenceReplayBuffer` with prioritized replay of its windows (see the module
    docstring); TD-MPC's default buffer, and usable by TDMPC2 with ``replay_buffer_class=PrioritizedSequenceReplayBuffer``.
    It takes the arguments of ``SequenceReplayBuffer`` (``buffer_size``, ``observation_space``, ``action_space``,
    ``device``, ``n_envs``, ``optimize_memory_usage``, ``handle_timeout_termination``, ``horizon``,
    ``random_action_std``), and:

    :param alpha: priority exponent (0: uniform sampling)
    :param beta: importance-weight exponent (0: no correction)
    """


class PrioritizedImageSequenceReplayBuffer(_PrioritizedWindowMixin, ImageSequenceReplayBuffer):
    """
    :class:`~sb3_tdmpc.common.image_buffers.ImageSequenceReplayBuffer` (each frame of stacked image observations stored
    once) with prioritized replay of its windows, TD-MPC's default for image observations: the arguments of
    ``ImageSequenceReplayBuffer`` (``frame_stack`` included), and ``alpha`` and ``beta`` as
    :class:`PrioritizedSequenceReplayBuffer`.
    """


class DictPrioritizedSequenceReplayBuffer(_PrioritizedWindowMixin, DictSequenceReplayBuffer):
    """
    :class:`~sb3_tdmpc.common.buffers.DictSequenceReplayBuffer` with prioritized replay of its windows: the arguments of
    ``DictSequenceReplayBuffer``, and ``alpha`` and ``beta`` as :class:`PrioritizedSequenceReplayBuffer`.
    """


def importance_weights(batch: Any) -> th.Tensor | None:
    """The importance weights ``(B, 1)`` of a prioritized sample, None for a uniformly drawn one."""
    return batch.weights if isinstance(batch, PrioritizedSequenceReplayBufferSamples) else None
