"""
Prioritized replay of sequence windows: the segment trees, the priorities of new and updated windows, the sampling
distribution and the importance weights, the window rules of the plain buffer, and its use by TDMPC2.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from scipy import stats
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.buffers import SequenceReplayBufferSamples
from sb3_tdmpc.common.prioritized import (
    DictPrioritizedSequenceReplayBuffer,
    PrioritizedSequenceReplayBuffer,
    PrioritizedSequenceReplayBufferSamples,
    SegmentTree,
)
from tests.conftest import small_kwargs
from tests.test_buffers import (
    ACTION_SPACE,
    DICT_OBS_SPACE,
    OBS_SPACE,
    Ends,
    check_and_decode,
    expected_windows,
    fill,
    transition,
)


def make_buffer(buffer_size: int, n_envs: int = 1, horizon: int = 3, **kwargs) -> PrioritizedSequenceReplayBuffer:
    return PrioritizedSequenceReplayBuffer(
        buffer_size, OBS_SPACE, ACTION_SPACE, device="cpu", n_envs=n_envs, horizon=horizon, **kwargs
    )


def window_id(buffer: PrioritizedSequenceReplayBuffer, step: int, env: int = 0) -> int:
    """Id of the window starting at global step ``step`` of env ``env`` (row = step % buffer_size)."""
    return (step % buffer.buffer_size) * buffer.n_envs + env


def test_segment_tree_sums_maxima_and_prefix_search():
    sums, maxima = SegmentTree(5, np.add), SegmentTree(5, np.maximum)
    assert sums.capacity == 8
    values = np.array([1.0, 0.0, 2.0, 0.5, 0.0])
    sums[np.arange(5)] = values
    maxima[np.arange(5)] = values
    assert sums.root == 3.5 and maxima.root == 2.0
    # masses in [0, 1) -> leaf 0, [1, 3) -> leaf 2 (leaf 1 is empty), [3, 3.5) -> leaf 3; never an empty leaf
    masses = np.array([0.0, 0.99, 1.0, 2.99, 3.0, 3.4999])
    np.testing.assert_array_equal(sums.find_prefix_sum(masses), [0, 0, 2, 2, 3, 3])
    # rounding past the total does not reach the empty leaves after the last positive one
    np.testing.assert_array_equal(sums.find_prefix_sum(np.array([3.5, 4.0])), [3, 3])
    sums[np.array([2, 2])] = np.array([7.0, 4.0])  # of repeated leaves, the last value counts
    maxima[np.array([2])] = np.array([0.1])
    assert sums.root == 5.5 and maxima.root == 1.0
    np.testing.assert_array_equal(sums[np.array([0, 2])], [1.0, 4.0])


def test_new_windows_get_the_largest_stored_priority():
    horizon, eps = 2, PrioritizedSequenceReplayBuffer.priority_epsilon
    buffer = make_buffer(6, horizon=horizon)
    fill(buffer, 0, 4, {})
    # windows start at steps 0, 1, 2 (step 3's window is not complete): priority 1 in a fresh buffer
    np.testing.assert_array_equal(buffer.priorities[np.arange(6)], [1, 1, 1, 0, 0, 0])
    buffer.update_priorities(np.array([window_id(buffer, 1)]), np.array([5.0]))
    assert buffer.max_priority() == pytest.approx(5.0 + eps)
    fill(buffer, 4, 5, {})  # completes the window of step 3, at the largest priority
    assert buffer.priorities[np.array([window_id(buffer, 3)])][0] == pytest.approx(5.0 + eps)
    assert buffer.sampling_masses.root == pytest.approx(2 + 2 * (5.0 + eps) ** 0.6)
    # the windows of steps 3, 4, 5 enter at 5 and are lowered at once: step 1's window alone keeps 5
    buffer.update_priorities(np.array([window_id(buffer, 3)]), np.array([0.5]))
    for step in (4, 5):
        fill(buffer, step + 1, step + 2, {})  # completes the window of `step`
        assert buffer.priorities[np.array([window_id(buffer, step)])][0] == pytest.approx(5.0 + eps)
        buffer.update_priorities(np.array([window_id(buffer, step)]), np.array([0.5]))
    assert buffer.full and buffer.n_valid_windows == 5  # steps 1..6 stored, windows of steps 1..5
    # step 7 overwrites step 1's row: its window leaves, and the new window gets the largest priority still stored
    fill(buffer, 7, 8, {})
    assert buffer.max_priority() == 1.0  # step 2's window (not a running maximum of every priority ever set)
    assert buffer.priorities[np.array([window_id(buffer, 6)])][0] == 1.0
    assert buffer.priorities[np.array([window_id(buffer, 7)])][0] == 0  # the newest row starts no window yet


def test_updated_priorities_add_epsilon_so_that_a_zero_error_window_is_still_drawn():
    np.random.seed(3)
    eps = PrioritizedSequenceReplayBuffer.priority_epsilon
    buffer = make_buffer(10, horizon=2)
    fill(buffer, 0, 6, {})  # windows of steps 0..4
    ids = np.array([window_id(buffer, t) for t in range(5)])
    buffer.update_priorities(ids, np.array([0.0, 0.25, 0.25, 0.25, 0.25]))
    np.testing.assert_array_equal(buffer.priorities[ids], [eps, 0.25 + eps, 0.25 + eps, 0.25 + eps, 0.25 + eps])
    assert buffer.sampling_masses[ids[:1]][0] == eps**0.6 > 0
    # new windows enter at the largest stored priority, also when it is below 1
    assert buffer.max_priority() == 0.25 + eps
    fill(buffer, 6, 7, {})  # completes the window of step 5
    assert buffer.priorities[np.array([window_id(buffer, 5)])][0] == 0.25 + eps
    # negative value errors are refused (with finite ones beside them), and nothing is written
    before = buffer.priorities[ids].copy()
    with pytest.raises(ValueError, match="finite and >= 0"):
        buffer.update_priorities(ids[:2], np.array([-0.5, 1.0]))
    np.testing.assert_array_equal(buffer.priorities[ids], before)


def test_a_batch_of_one_window():
    np.random.seed(4)
    buffer = make_buffer(10, horizon=3)
    fill(buffer, 0, 8, {})
    buffer.update_priorities(np.array([window_id(buffer, 2)]), np.array([100.0]))
    samples = buffer.sample(1)
    assert samples.observations.shape == (4, 1, 3) and samples.indices.shape == (1,)
    assert samples.weights.tolist() == [[1.0]]  # normalised by the largest weight of the batch
    check_and_decode(SequenceReplayBufferSamples(*samples[:6]), 3, {})


def test_sampling_distribution_follows_the_updated_priorities():
    """A chi-square test of the draw frequencies against p^alpha / sum(p^alpha) after a priority update."""
    np.random.seed(0)
    buffer = make_buffer(12, horizon=3, alpha=0.6)
    fill(buffer, 0, 12, {})
    ids = np.array([window_id(buffer, t) for t in range(10)])
    priorities = np.arange(1.0, 11.0) ** 2  # 1 .. 100: p^0.6 from 1 to 15.8
    buffer.update_priorities(ids, priorities)
    n_draws = 20_000
    counts = np.bincount(np.concatenate([buffer.sample(1000).indices for _ in range(n_draws // 1000)]), minlength=12)
    observed = counts[ids]
    assert observed.sum() == n_draws  # only valid windows are drawn
    masses = (priorities + 1e-6) ** 0.6
    assert stats.chisquare(observed, n_draws * masses / masses.sum()).pvalue > 1e-3
    # the test can fail: frequencies of p (a missing alpha) or of uniform draws are rejected
    assert stats.chisquare(observed, n_draws * priorities / priorities.sum()).pvalue < 1e-6
    assert stats.chisquare(observed, np.full(10, n_draws / 10)).pvalue < 1e-6


def test_importance_weights():
    np.random.seed(1)
    buffer = make_buffer(10, horizon=2, alpha=0.6, beta=0.4)
    fill(buffer, 0, 10, {})
    ids = np.array([window_id(buffer, t) for t in range(9)])
    priorities = np.linspace(0.5, 8.0, 9)
    buffer.update_priorities(ids, priorities)
    samples = buffer.sample(64)
    assert isinstance(samples, PrioritizedSequenceReplayBufferSamples)
    assert samples.weights.shape == (64, 1) and samples.weights.dtype == th.float32
    masses = (priorities + 1e-6) ** 0.6
    probability = dict(zip(ids.tolist(), masses / masses.sum(), strict=True))
    raw = np.array([(9 * probability[i]) ** -0.4 for i in samples.indices.tolist()])
    np.testing.assert_allclose(samples.weights[:, 0].numpy(), raw / raw.max(), rtol=1e-6)
    assert samples.weights.max().item() == 1.0
    # rarely drawn windows (low priority) get the largest weights
    low, high = window_id(buffer, 0), window_id(buffer, 8)
    if {low, high} <= set(samples.indices.tolist()):
        weights = dict(zip(samples.indices.tolist(), samples.weights[:, 0].tolist(), strict=True))
        assert weights[low] > weights[high]


@pytest.mark.parametrize("n_envs", [1, 2])
def test_windows_follow_the_sequence_buffer_rules(n_envs):
    """Episode ends, timeouts, wrap-around and env columns: every drawn window is one a plain buffer could draw."""
    np.random.seed(2)
    horizon, length = 3, 9
    ends: Ends = {(4, 0): "term", (9, 0): "trunc", (12, 1): "term", (15, 0): "term"}
    buffer = make_buffer(length * n_envs, n_envs=n_envs, horizon=horizon)
    for n_added in range(1, 21):
        fill(buffer, n_added - 1, n_added, ends)
        expected = expected_windows(n_added, length, n_envs, horizon, ends)
        assert buffer.n_valid_windows == len(expected)
        assert np.count_nonzero(buffer.priorities[np.arange(length * n_envs)]) == len(expected)
        if not expected:
            with pytest.raises(RuntimeError, match="no window of horizon=3"):
                buffer.sample(4)
            continue
        seen: set[tuple[int, int]] = set()
        for _ in range(8):
            samples = buffer.sample(32)
            seen |= check_and_decode(SequenceReplayBufferSamples(*samples[:6]), horizon, ends)
            buffer.update_priorities(samples.indices, np.random.uniform(0.1, 3.0, size=32))
        assert seen == expected, n_added


def test_priorities_of_windows_that_left_are_not_restored():
    np.random.seed(3)
    buffer = make_buffer(6, horizon=2)
    fill(buffer, 0, 6, {})
    samples = buffer.sample(16)
    assert window_id(buffer, 2) in samples.indices
    fill(buffer, 6, 9, {})  # overwrites steps 0..2: rows 0 and 1 start new windows, row 2 (the newest) none
    buffer.update_priorities(samples.indices, np.full(16, 4.0))
    assert buffer.priorities[np.array([window_id(buffer, 2)])][0] == 0
    assert np.count_nonzero(buffer.priorities[np.arange(6)]) == buffer.n_valid_windows == 5
    assert buffer.sampling_masses.root == pytest.approx(sum(buffer.sampling_masses[np.arange(6)]))


def test_pickle_round_trip_reset_and_vecnormalize(tmp_path):
    buffer = make_buffer(10, horizon=2)
    fill(buffer, 0, 10, {})
    buffer.update_priorities(np.array([window_id(buffer, 3)]), np.array([9.0]))
    save_to_pkl(tmp_path / "buffer.pkl", buffer)
    loaded = load_from_pkl(tmp_path / "buffer.pkl")
    np.random.seed(4)
    a = buffer.sample(16)
    np.random.seed(4)
    b = loaded.sample(16)
    np.testing.assert_array_equal(a.indices, b.indices)
    assert th.equal(a.observations, b.observations) and th.equal(a.weights, b.weights)
    # VecNormalize's observation and reward normalisation, as the plain buffer
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=True, norm_reward=False)
    env.obs_rms.mean, env.obs_rms.var = np.zeros(3), np.full(3, 4.0)
    normalized = buffer.sample(8, env=env)
    raw = buffer._get_samples(normalized.indices // buffer.n_envs, env_indices=normalized.indices % buffer.n_envs)
    th.testing.assert_close(normalized.observations, (raw.observations / np.sqrt(4.0 + env.epsilon)).clamp(-10, 10))
    loaded.reset()
    assert not loaded.can_sample() and loaded.priorities.root == 0 and loaded.sampling_masses.root == 0
    fill(loaded, 0, 3, {})
    assert loaded.max_priority() == 1.0  # a reset buffer starts from priority 1 again


def test_dict_buffer():
    np.random.seed(5)
    buffer = DictPrioritizedSequenceReplayBuffer(10, DICT_OBS_SPACE, ACTION_SPACE, device="cpu", horizon=2)
    for t in range(6):
        step = transition(t, 1, {})
        image = np.full((1, 1, 2, 2), t, np.uint8)
        step["obs"] = {"state": step["obs"], "image": image}
        step["next_obs"] = {"state": step["next_obs"], "image": image + 1}
        buffer.add(**step)
    samples = buffer.sample(8)
    assert set(samples.observations) == {"state", "image"} and samples.observations["image"].shape == (3, 8, 1, 2, 2)
    starts = samples.observations["state"][0, :, 0].numpy().astype(int)
    np.testing.assert_array_equal(samples.indices, starts)  # one env: window id = start row = start step
    buffer.update_priorities(samples.indices, np.ones(8))


def test_argument_errors():
    with pytest.raises(ValueError, match="alpha must be a finite number >= 0"):
        make_buffer(10, alpha=-0.1)
    with pytest.raises(ValueError, match="beta must be a finite number >= 0"):
        make_buffer(10, beta=float("nan"))
    buffer = make_buffer(10, horizon=2)
    fill(buffer, 0, 4, {})
    with pytest.raises(ValueError, match="finite and >= 0"):
        buffer.update_priorities(np.array([0, 1]), np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="3 priorities for 2 windows"):
        buffer.update_priorities(np.array([0, 1]), np.ones(3))
    # alpha = 0 is uniform replay: windows that cannot be sampled keep mass 0 (0^0 is not 1)
    uniform = make_buffer(10, horizon=2, alpha=0.0)
    fill(uniform, 0, 4, {})
    assert uniform.sampling_masses.root == 3.0


def test_tdmpc2_learns_with_the_prioritized_buffer(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, replay_buffer_class=PrioritizedSequenceReplayBuffer, **small_kwargs())
    model.learn(80)
    buffer = model.replay_buffer
    assert isinstance(buffer, PrioritizedSequenceReplayBuffer) and model._n_updates == 50 + 29
    stored = buffer.priorities[np.arange(buffer.buffer_size)][: buffer.pos - 2]
    assert np.all(stored > 0) and len(np.unique(stored)) > 10  # updated from the value errors, not all 1
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = TDMPC2.load(tmp_path / "model", env=model.get_env())
    assert loaded.replay_buffer_class is PrioritizedSequenceReplayBuffer
    loaded.load_replay_buffer(tmp_path / "buffer")
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded._n_updates == model._n_updates + 10
