"""
Tests of the sequence replay buffers.

The buffers are filled with hand-made transitions whose values encode (global step t, env e):
obs_t = [t, e, 0], next_obs_t = [t + 1, e, is_episode_end], action_t = [t, e], reward_t = 1000 * e + t,
so every sampled window can be decoded and checked exactly against a brute-force list of valid windows.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy import stats
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_tdmpc.common.buffers import (
    DictSequenceReplayBuffer,
    DictSequenceReplayBufferSamples,
    SequenceReplayBuffer,
    SequenceReplayBufferSamples,
)

OBS_SPACE = spaces.Box(-1e6, 1e6, shape=(3,), dtype=np.float32)
ACTION_SPACE = spaces.Box(-1e6, 1e6, shape=(2,), dtype=np.float32)
DICT_OBS_SPACE = spaces.Dict(
    {
        "state": OBS_SPACE,
        "image": spaces.Box(0, 255, shape=(1, 2, 2), dtype=np.uint8),
    }
)

# (t, e) -> "term" (true termination) or "trunc" (timeout)
Ends = dict[tuple[int, int], str]


def make_buffer(buffer_size: int, n_envs: int = 1, horizon: int = 3, **kwargs) -> SequenceReplayBuffer:
    return SequenceReplayBuffer(buffer_size, OBS_SPACE, ACTION_SPACE, device="cpu", n_envs=n_envs, horizon=horizon, **kwargs)


def transition(t: int, n_envs: int, ends: Ends) -> dict:
    """The transition of global step t for every env (see module docstring)."""
    envs = np.arange(n_envs)
    done = np.array([(t, e) in ends for e in envs])
    return dict(
        obs=np.stack([np.full(n_envs, t), envs, np.zeros(n_envs)], axis=1).astype(np.float32),
        next_obs=np.stack([np.full(n_envs, t + 1), envs, done], axis=1).astype(np.float32),
        action=np.stack([np.full(n_envs, t), envs], axis=1).astype(np.float32),
        reward=(1000.0 * envs + t).astype(np.float32),
        done=done,
        infos=[{"TimeLimit.truncated": ends.get((t, e)) == "trunc"} for e in envs],
    )


def fill(buffer: SequenceReplayBuffer, start: int, stop: int, ends: Ends) -> None:
    for t in range(start, stop):
        buffer.add(**transition(t, buffer.n_envs, ends))


def expected_windows(n_added: int, length: int, n_envs: int, horizon: int, ends: Ends) -> set[tuple[int, int]]:
    """Brute force: (start step, env) of every window that is stored, contiguous and not crossing an episode end."""
    oldest = max(0, n_added - length)
    return {
        (t0, e)
        for e in range(n_envs)
        for t0 in range(oldest, n_added - horizon + 1)
        if all((t, e) not in ends for t in range(t0, t0 + horizon - 1))
    }


def check_and_decode(
    samples: SequenceReplayBufferSamples, horizon: int, ends: Ends, timeouts_are_terminations=False, keep_repeats=False
):
    """
    Assert that every window is a consistent sequence and return its (start step, env) pairs: a set, or with
    ``keep_repeats`` a list of one pair per window of the batch.
    """
    obs = samples.observations.numpy()
    batch_size = obs.shape[1]
    assert obs.shape == (horizon + 1, batch_size, 3)
    assert samples.actions.shape == (horizon, batch_size, 2)
    assert samples.rewards.shape == (horizon, batch_size, 1)
    assert samples.terminations.shape == (horizon, batch_size, 1)
    assert samples.planner_means.shape == (horizon, batch_size, 2)
    assert samples.planner_stds.shape == (horizon, batch_size, 2)
    for tensor in samples[1:]:
        assert tensor.dtype == th.float32
    starts = obs[0, :, 0].astype(int)
    envs = obs[0, :, 1].astype(int)
    steps = starts[None, :] + np.arange(horizon)[:, None]  # (H, B)
    # Consecutive steps of one env column
    np.testing.assert_array_equal(obs[:, :, 0], starts[None, :] + np.arange(horizon + 1)[:, None])
    np.testing.assert_array_equal(obs[:, :, 1], np.broadcast_to(envs, (horizon + 1, batch_size)))
    np.testing.assert_array_equal(samples.actions[..., 0].numpy(), steps)
    np.testing.assert_array_equal(samples.actions[..., 1].numpy(), np.broadcast_to(envs, (horizon, batch_size)))
    np.testing.assert_array_equal(samples.rewards[..., 0].numpy(), 1000.0 * envs[None, :] + steps)
    # Only the last observation may be a true final observation, and only if the last transition ends an episode
    np.testing.assert_array_equal(obs[:horizon, :, 2], 0)
    last_ends = np.array([(t, e) in ends for t, e in zip(steps[-1], envs, strict=True)])
    np.testing.assert_array_equal(obs[horizon, :, 2], last_ends)
    # Terminations: only true terminations (not timeouts)
    terminal_kinds = {"term", "trunc"} if timeouts_are_terminations else {"term"}
    expected_terms = np.array([[ends.get((t, e)) in terminal_kinds for t, e in zip(row, envs, strict=True)] for row in steps])
    np.testing.assert_array_equal(samples.terminations[..., 0].numpy(), expected_terms)
    pairs = list(zip(starts.tolist(), envs.tolist(), strict=True))
    return pairs if keep_repeats else set(pairs)


def sampled_windows(buffer, n_batches: int, batch_size: int, horizon: int, ends: Ends, **kwargs) -> set[tuple[int, int]]:
    seen: set[tuple[int, int]] = set()
    for _ in range(n_batches):
        seen |= check_and_decode(buffer.sample(batch_size), horizon, ends, **kwargs)
    return seen


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("horizon", [1, 3])
def test_shapes_and_consecutive_windows(n_envs, horizon):
    np.random.seed(0)
    buffer = make_buffer(20 * n_envs, n_envs=n_envs, horizon=horizon)
    assert buffer.buffer_size == 20
    ends: Ends = {}
    fill(buffer, 0, 12, ends)
    samples = buffer.sample(64)
    assert isinstance(samples, SequenceReplayBufferSamples)
    seen = check_and_decode(samples, horizon, ends)
    assert seen <= expected_windows(12, 20, n_envs, horizon, ends)
    assert sampled_windows(buffer, 30, 64, horizon, ends) == expected_windows(12, 20, n_envs, horizon, ends)


def test_windows_never_cross_episode_ends():
    np.random.seed(1)
    horizon = 3
    # Episodes of lengths 4 (terminated), 5 (truncated), 1 (terminated), 2 (truncated), 6 (terminated), then ongoing
    ends: Ends = {(3, 0): "term", (8, 0): "trunc", (9, 0): "term", (11, 0): "trunc", (17, 0): "term"}
    buffer = make_buffer(30, horizon=horizon)
    fill(buffer, 0, 22, ends)
    expected = expected_windows(22, 30, 1, horizon, ends)
    # Windows may end with an episode end, but never contain one earlier
    assert (1, 0) in expected and (2, 0) not in expected and (7, 0) not in expected and (9, 0) not in expected
    seen = sampled_windows(buffer, 40, 64, horizon, ends)
    assert seen == expected
    # A window ending in a true termination is sampled, with termination flag 1 only at its last step
    samples = buffer._get_samples(np.array([1, 6, 15]), env_indices=np.array([0, 0, 0]))
    check_and_decode(samples, horizon, ends)
    np.testing.assert_array_equal(samples.terminations[..., 0].numpy().T, [[0, 0, 1], [0, 0, 0], [0, 0, 1]])
    # The truncated window (steps 6..8) keeps the true final observation but is not a termination
    assert samples.observations[-1, 1].tolist() == [9.0, 0.0, 1.0]


def test_timeouts_are_terminations_without_timeout_handling():
    np.random.seed(2)
    ends: Ends = {(3, 0): "trunc", (7, 0): "term"}
    buffer = make_buffer(20, horizon=2, handle_timeout_termination=False)
    fill(buffer, 0, 12, ends)
    seen = sampled_windows(buffer, 20, 64, 2, ends, timeouts_are_terminations=True)
    assert seen == expected_windows(12, 20, 1, 2, ends)
    assert (2, 0) in seen and (6, 0) in seen


def test_wrap_around_and_write_head_tracked_after_every_add():
    np.random.seed(3)
    horizon, length = 3, 5
    ends: Ends = {(6, 0): "term", (13, 0): "trunc", (14, 0): "term"}
    buffer = make_buffer(length, horizon=horizon)
    for n_added in range(1, 24):
        fill(buffer, n_added - 1, n_added, ends)
        expected = expected_windows(n_added, length, 1, horizon, ends)
        assert buffer.full == (n_added >= length)
        assert buffer.pos == n_added % length
        assert buffer.n_valid_windows == len(expected)
        assert buffer.can_sample() == bool(expected)
        if not expected:
            with pytest.raises(RuntimeError, match="no window of horizon=3"):
                buffer.sample(4)
            continue
        seen = sampled_windows(buffer, 10, 32, horizon, ends)
        assert seen == expected, n_added
    # The last state: 23 steps added, rows hold steps 18..22, write head at row 3 (oldest step 18, newest step 22)
    assert expected == {(18, 0), (19, 0), (20, 0)}
    # Window (19, 0) occupies rows 4, 0, 1: it wraps around the end of the arrays
    assert [t % length for t in range(19, 22)] == [4, 0, 1]


def test_write_head_never_spanned_with_long_episode():
    np.random.seed(4)
    horizon, length = 4, 6
    buffer = make_buffer(length, horizon=horizon)
    fill(buffer, 0, 100, {})
    # Only steps 94..99 are stored: windows starting at 94, 95, 96 (a window starting at 97 would need step 100)
    seen = sampled_windows(buffer, 20, 32, horizon, {})
    assert seen == {(94, 0), (95, 0), (96, 0)}


def test_n_envs_columns_are_independent():
    np.random.seed(5)
    horizon = 3
    # env 0 has episodes of exactly 3 steps, env 1 one long episode
    ends: Ends = {(2, 0): "term", (5, 0): "term", (8, 0): "trunc"}
    buffer = make_buffer(2 * 12, n_envs=2, horizon=horizon)
    fill(buffer, 0, 10, ends)
    expected = expected_windows(10, 12, 2, horizon, ends)
    assert {t0 for t0, e in expected if e == 1} == set(range(8))
    assert {t0 for t0, e in expected if e == 0} == {0, 3, 6}
    assert buffer.n_valid_windows == len(expected) == 11
    counts: dict[tuple[int, int], int] = {}
    for _ in range(60):
        for window in zip(*(x.tolist() for x in buffer.sample(200).observations[0, :, :2].T.int()), strict=True):
            counts[window] = counts.get(window, 0) + 1
    assert set(counts) == expected
    # Uniform over valid windows: 12000 draws over 11 windows, about 1091 each in expectation
    assert min(counts.values()) > 950 and max(counts.values()) < 1250


def test_rejection_sampling_is_uniform_over_the_windows_of_every_env():
    np.random.seed(12)
    horizon, n_envs = 3, 3
    ends: Ends = {(7, 0): "term", (12, 1): "trunc", (20, 2): "term"}
    buffer = make_buffer(40 * n_envs, n_envs=n_envs, horizon=horizon)
    fill(buffer, 0, 30, ends)
    expected = sorted(expected_windows(30, 40, n_envs, horizon, ends))
    assert buffer.n_valid_windows == len(expected) == 78
    batch_size = 16  # 16 / acceptance (78 / 84) < 84 candidates: drawn by rejection, not enumerated
    counts = dict.fromkeys(expected, 0)
    for _ in range(800):
        samples = buffer.sample(batch_size)
        assert samples.observations.shape[1] == batch_size
        for window in check_and_decode(samples, horizon, ends, keep_repeats=True):
            counts[window] += 1
    assert len(counts) == len(expected)  # nothing else was drawn
    observed = np.array(list(counts.values()))
    assert observed.min() > 0  # the first window of each episode segment and of each env included
    assert stats.chisquare(observed).pvalue > 1e-3


def test_enumeration_alone_draws_exactly_the_batch():
    np.random.seed(13)
    buffer = make_buffer(2 * 20, n_envs=2, horizon=3)
    buffer._max_rejection_rounds = 0  # every window drawn by enumerating the valid ones
    fill(buffer, 0, 10, {})
    for batch_size in (1, 2, 37):
        samples = buffer.sample(batch_size)
        assert samples.observations.shape == (4, batch_size, 3)
        check_and_decode(samples, 3, {})


def test_sparse_valid_windows_use_exact_enumeration():
    np.random.seed(6)
    horizon = 3
    # Every episode has length 1 except steps 50..52 (one valid window among ~200 candidates)
    ends: Ends = {(t, 0): "term" for t in range(200) if t not in (50, 51)}
    buffer = make_buffer(200, horizon=horizon)
    fill(buffer, 0, 200, ends)
    assert buffer.n_valid_windows == 1
    samples = buffer.sample(256)
    assert check_and_decode(samples, horizon, ends) == {(50, 0)}
    np.testing.assert_array_equal(samples.terminations[..., 0].numpy().T, np.tile([0, 0, 1], (256, 1)))


def test_planner_statistics_defaults_and_values():
    np.random.seed(7)
    horizon, n_envs = 2, 2
    buffer = make_buffer(2 * 10, n_envs=n_envs, horizon=horizon, random_action_std=1.5)
    for t in range(8):
        data = transition(t, n_envs, {})
        if t % 2 == 0:  # planner actions: mean = [t + 0.25, e], std = [0.1 * t, 0.5] (torch input for some steps)
            mean = np.stack([np.full(n_envs, t + 0.25), np.arange(n_envs)], axis=1)
            std = np.stack([np.full(n_envs, 0.1 * t), np.full(n_envs, 0.5)], axis=1)
            if t == 4:
                mean, std = th.as_tensor(mean), th.as_tensor(std)
            buffer.add(**data, planner_mean=mean, planner_std=std)
        else:  # random actions: mean = action, std = random_action_std
            buffer.add(**data)
    samples = buffer.sample(256)
    steps = samples.actions[..., 0].numpy()
    envs = samples.actions[..., 1].numpy()
    planned = steps % 2 == 0
    means, stds = samples.planner_means.numpy(), samples.planner_stds.numpy()
    np.testing.assert_allclose(means[..., 0], np.where(planned, steps + 0.25, steps))
    np.testing.assert_allclose(means[..., 1], envs)
    np.testing.assert_allclose(stds[..., 0], np.where(planned, 0.1 * steps, 1.5), rtol=1e-6)
    np.testing.assert_allclose(stds[..., 1], np.where(planned, 0.5, 1.5))
    assert planned.any() and (~planned).any()
    assert samples.planner_means.dtype == samples.planner_stds.dtype == th.float32


def test_vecnormalize_is_applied():
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), clip_obs=1e4, clip_reward=1e4)
    assert venv.observation_space.shape == OBS_SPACE.shape
    venv.obs_rms.mean = np.array([1.0, -2.0, 0.5])
    venv.obs_rms.var = np.array([4.0, 9.0, 0.25])
    venv.ret_rms.var = np.array(16.0)
    ends: Ends = {(4, 0): "term"}
    buffer = make_buffer(20, horizon=3)
    fill(buffer, 0, 12, ends)
    np.random.seed(8)
    raw = buffer.sample(32)
    np.random.seed(8)
    normalized = buffer.sample(32, env=venv)
    check_and_decode(raw, 3, ends)
    expected_obs = (raw.observations.numpy() - venv.obs_rms.mean) / np.sqrt(venv.obs_rms.var + venv.epsilon)
    np.testing.assert_allclose(normalized.observations.numpy(), expected_obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(normalized.rewards.numpy(), raw.rewards.numpy() / np.sqrt(16.0 + venv.epsilon), rtol=1e-6)
    assert normalized.observations.dtype == normalized.rewards.dtype == th.float32
    for name in ("actions", "terminations", "planner_means", "planner_stds"):
        assert th.equal(getattr(normalized, name), getattr(raw, name))
    venv.close()


def test_pickle_round_trip(tmp_path):
    ends: Ends = {(2, 0): "term", (6, 1): "trunc", (9, 0): "trunc"}
    buffer = make_buffer(2 * 8, n_envs=2, horizon=3)
    fill(buffer, 0, 11, ends)  # wrapped around: full, pos = 3
    assert buffer.full and buffer.pos == 3
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, buffer)
    loaded = load_from_pkl(path)
    assert isinstance(loaded, SequenceReplayBuffer)
    assert (loaded.pos, loaded.full, loaded.horizon, loaded.n_valid_windows) == (3, True, 3, buffer.n_valid_windows)

    def same_samples(a, b):
        np.random.seed(9)
        samples_a = a.sample(50)
        np.random.seed(9)
        samples_b = b.sample(50)
        for tensor_a, tensor_b in zip(samples_a, samples_b, strict=True):
            assert th.equal(tensor_a, tensor_b)
        check_and_decode(samples_a, 3, ends)

    same_samples(buffer, loaded)
    # Both keep working identically after more transitions
    fill(buffer, 11, 15, ends)
    fill(loaded, 11, 15, ends)
    same_samples(buffer, loaded)
    assert sampled_windows(loaded, 20, 64, 3, ends) == expected_windows(15, 8, 2, 3, ends)


def test_reset_forgets_everything():
    np.random.seed(10)
    buffer = make_buffer(10, horizon=3)
    fill(buffer, 0, 14, {})
    buffer.reset()
    assert not buffer.can_sample() and buffer.pos == 0 and not buffer.full
    fill(buffer, 100, 102, {})
    assert not buffer.can_sample()  # the two new steps do not chain with the old rows
    fill(buffer, 102, 104, {})
    assert sampled_windows(buffer, 10, 32, 3, {}) == {(100, 0), (101, 0)}


def test_truncate_last_episodes_keeps_terminations():
    np.random.seed(11)
    ends: Ends = {(4, 0): "term"}
    buffer = make_buffer(2 * 16, n_envs=2, horizon=2)
    fill(buffer, 0, 5, ends)
    buffer.truncate_last_episodes()
    # env 0 had terminated: still a termination; env 1 was running: cut as a time-limit end
    np.testing.assert_array_equal(buffer.dones[4], [1, 1])
    np.testing.assert_array_equal(buffer.timeouts[4], [0, 1])
    fill(buffer, 5, 8, ends)
    # check_and_decode also checks that the window (3, 0) still ends with a termination
    seen = sampled_windows(buffer, 10, 64, 2, ends)
    assert seen == expected_windows(8, 16, 2, 2, {**ends, (4, 1): "trunc"})
    assert (3, 0) in seen and (4, 1) not in seen


def test_truncate_last_episodes_when_the_write_head_has_just_wrapped():
    np.random.seed(14)
    buffer = make_buffer(6, horizon=2)
    fill(buffer, 0, 6, {})
    assert buffer.full and buffer.pos == 0  # the newest transition is in the last row
    buffer.truncate_last_episodes()
    assert buffer.timeouts[5, 0] == 1 and buffer.dones[5, 0] == 1
    fill(buffer, 100, 102, {})  # a new episode after a reset: never chained to step 5
    assert sampled_windows(buffer, 20, 32, 2, {}) == {(2, 0), (3, 0), (4, 0), (100, 0)}  # (5, 0) would cross it


def test_planner_statistics_of_the_last_add_are_never_broadcast_across_envs():
    buffer = make_buffer(2 * 10, n_envs=2, horizon=2)
    fill(buffer, 0, 3, {})
    buffer.set_last_planner_stats(np.array([[0.5, 1.5], [2.5, 3.5]]), np.array([0.1, 0.2, 0.3, 0.4]))  # flat: reshaped
    np.testing.assert_array_equal(buffer.planner_means[2], [[0.5, 1.5], [2.5, 3.5]])
    np.testing.assert_allclose(buffer.planner_stds[2], [[0.1, 0.2], [0.3, 0.4]])
    with pytest.raises(ValueError, match=r"planner_mean has shape \(2,\), expected \(2, 2\)"):
        buffer.set_last_planner_stats(np.array([9.0, 9.0]), np.ones((2, 2)))  # one env's statistics
    with pytest.raises(ValueError, match=r"planner_std has shape \(2,\), expected \(2, 2\)"):
        buffer.set_last_planner_stats(np.ones((2, 2)), np.array([9.0, 9.0]))
    np.testing.assert_array_equal(buffer.planner_means[2], [[0.5, 1.5], [2.5, 3.5]])


def test_constructor_errors():
    with pytest.raises(
        ValueError, match=r"buffer_size // n_envs = 5 // 2 = 2 .*horizon=3.*buffer_size >= horizon \* n_envs = 6"
    ):
        make_buffer(5, n_envs=2, horizon=3)
    with pytest.raises(ValueError, match="does not support optimize_memory_usage=True"):
        make_buffer(100, optimize_memory_usage=True, handle_timeout_termination=False)
    for horizon in (0, -1, 2.5):
        with pytest.raises(ValueError, match="horizon must be an integer >= 1"):
            make_buffer(100, horizon=horizon)
    with pytest.raises(ValueError, match="random_action_std must be finite and > 0"):
        make_buffer(100, random_action_std=0.0)
    with pytest.raises(ValueError, match="use DictSequenceReplayBuffer"):
        SequenceReplayBuffer(100, DICT_OBS_SPACE, ACTION_SPACE)
    with pytest.raises(ValueError, match="needs a Dict observation space"):
        DictSequenceReplayBuffer(100, OBS_SPACE, ACTION_SPACE)
    with pytest.raises(ValueError, match="does not support optimize_memory_usage=True"):
        DictSequenceReplayBuffer(100, DICT_OBS_SPACE, ACTION_SPACE, optimize_memory_usage=True)
    # The smallest valid buffer works: one window per env
    buffer = make_buffer(6, n_envs=2, horizon=3)
    fill(buffer, 0, 3, {})
    assert buffer.n_valid_windows == 2


def test_sample_errors():
    buffer = make_buffer(20, horizon=3)
    with pytest.raises(RuntimeError, match=r"0 transition\(s\) stored per env, at least 3 consecutive .*3 more add\(\) call"):
        buffer.sample(4)
    fill(buffer, 0, 2, {})
    assert not buffer.can_sample()
    with pytest.raises(RuntimeError, match=r"2 transition\(s\) stored per env.*1 more add\(\) call"):
        buffer.sample(4)
    fill(buffer, 2, 3, {})
    assert buffer.can_sample()
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        buffer.sample(0)
    # Enough transitions but every episode is too short
    short = make_buffer(20, horizon=3)
    fill(short, 0, 10, {(t, 0): "term" for t in range(0, 10, 2)})
    assert not short.can_sample()
    with pytest.raises(RuntimeError, match="every stored episode segment is shorter"):
        short.sample(4)


@pytest.mark.parametrize("field", ["obs", "next_obs", "action", "reward"])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_non_finite_inputs_are_rejected(field, bad_value):
    buffer = make_buffer(2 * 10, n_envs=2, horizon=2)
    fill(buffer, 0, 4, {})
    before = {name: getattr(buffer, name).copy() for name in ("observations", "next_observations", "actions", "rewards")}
    data = transition(4, 2, {})
    data[field] = data[field].copy()
    data[field][1] = bad_value
    with pytest.raises(ValueError, match=rf"add\(\): {field} contains non-finite values"):
        buffer.add(**data)
    assert buffer.pos == 4 and buffer.n_valid_windows == 6
    for name, array in before.items():
        np.testing.assert_array_equal(getattr(buffer, name), array)


def test_bad_shapes_and_planner_values_are_rejected():
    buffer = make_buffer(2 * 10, n_envs=2, horizon=2)
    fill(buffer, 0, 3, {})
    data = transition(3, 2, {})
    with pytest.raises(ValueError, match=r"action has shape \(2, 3\), expected \(2, 2\)"):
        buffer.add(**{**data, "action": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="infos has 1 entries, expected n_envs=2"):
        buffer.add(**{**data, "infos": data["infos"][:1]})
    with pytest.raises(ValueError, match="planner_std contains non-finite values"):
        buffer.add(**data, planner_std=np.full((2, 2), np.nan))
    assert buffer.pos == 3 and buffer.n_valid_windows == 4


def test_dict_buffer():
    np.random.seed(11)
    horizon, n_envs = 3, 2
    ends: Ends = {(4, 0): "term", (5, 1): "trunc"}
    buffer = DictSequenceReplayBuffer(2 * 8, DICT_OBS_SPACE, ACTION_SPACE, device="cpu", n_envs=n_envs, horizon=horizon)

    def dict_transition(t):
        data = transition(t, n_envs, ends)
        for name in ("obs", "next_obs"):
            state = data[name]
            image = np.broadcast_to((10 * state[:, 0] + state[:, 1]).astype(np.uint8)[:, None, None, None], (n_envs, 1, 2, 2))
            data[name] = {"state": state, "image": image}
        return data

    for t in range(11):  # wraps around (8 rows per env)
        buffer.add(**dict_transition(t))
    seen = set()
    for _ in range(20):
        samples = buffer.sample(64)
        assert isinstance(samples, DictSequenceReplayBufferSamples)
        assert set(samples.observations) == {"state", "image"}
        assert samples.observations["image"].shape == (horizon + 1, 64, 1, 2, 2)
        assert samples.observations["image"].dtype == th.uint8
        as_box = SequenceReplayBufferSamples(samples.observations["state"], *samples[1:])
        seen |= check_and_decode(as_box, horizon, ends)
        state = samples.observations["state"].numpy()
        expected_image = (10 * state[..., 0] + state[..., 1]).astype(np.uint8)
        np.testing.assert_array_equal(
            samples.observations["image"].numpy(),
            np.broadcast_to(expected_image[..., None, None, None], (horizon + 1, 64, 1, 2, 2)),
        )
    assert seen == expected_windows(11, 8, n_envs, horizon, ends)

    bad = dict_transition(11)
    bad["obs"] = {**bad["obs"], "state": np.full((n_envs, 3), np.nan, dtype=np.float32)}
    with pytest.raises(ValueError, match=r"obs\['state'\] contains non-finite values"):
        buffer.add(**bad)
    with pytest.raises(ValueError, match="must be a dict with keys"):
        buffer.add(**{**dict_transition(11), "next_obs": {"state": np.zeros((n_envs, 3))}})
    assert buffer.pos == 3


def test_sb3_collect_and_save_load_replay_buffer(tmp_path):
    """SB3's off-policy collection (no planner statistics) and save/load_replay_buffer work with the buffer."""
    from stable_baselines3 import SAC

    env = gym.wrappers.TimeLimit(gym.make("Pendulum-v1"), max_episode_steps=10)
    model = SAC(
        "MlpPolicy",
        env,
        buffer_size=100,
        learning_starts=1000,
        replay_buffer_class=SequenceReplayBuffer,
        replay_buffer_kwargs=dict(horizon=4, random_action_std=0.7),
        device="cpu",
        seed=0,
    )
    model.learn(35)
    buffer = model.replay_buffer
    assert isinstance(buffer, SequenceReplayBuffer) and buffer.pos == 35
    # 3 truncated episodes of 10 steps + 5 steps: 7 windows per full episode, 2 in the ongoing one
    np.testing.assert_array_equal(buffer.timeouts[:35, 0], [(t + 1) % 10 == 0 for t in range(35)])
    assert buffer.n_valid_windows == 3 * 7 + 2
    path = tmp_path / "replay_buffer.pkl"
    model.save_replay_buffer(path)
    model.replay_buffer = None
    model.load_replay_buffer(path)
    np.random.seed(12)
    samples = model.replay_buffer.sample(64)
    assert samples.observations.shape == (5, 64, 3)
    # Pendulum never terminates (only timeouts)
    assert th.all(samples.terminations == 0)
    assert th.all(samples.actions.abs() <= 1.0)  # SB3 stores actions scaled to [-1, 1]
    np.testing.assert_array_equal(samples.planner_means.numpy(), samples.actions.numpy())
    np.testing.assert_allclose(samples.planner_stds.numpy(), 0.7)
    rows = np.asarray(model.replay_buffer.observations[:35, 0])
    starts = np.array([np.flatnonzero((rows == o).all(axis=1))[0] for o in samples.observations[0].numpy()])
    for k in range(4):
        np.testing.assert_array_equal(samples.actions[k].numpy(), model.replay_buffer.actions[starts + k, 0])
        np.testing.assert_array_equal(
            samples.observations[k + 1].numpy(), model.replay_buffer.next_observations[starts + k, 0]
        )
    assert np.all(starts % 10 <= 6)  # never crosses the timeouts at steps 9, 19, 29
