"""
Tests of HerSequenceReplayBuffer (hindsight relabeling of whole windows).

The goal env encodes where every goal came from: the achieved goal after a step is ``[episode_id, step]`` with an
episode id unique over all env columns (``1000 * env + episode``), and the desired goal of an episode is a random
point that is never achieved. A relabeled window's goal can therefore be traced back to its episode and step.
"""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_tdmpc import TDMPC2, HerSequenceReplayBuffer
from sb3_tdmpc.common.buffers import DictSequenceReplayBuffer
from tests.conftest import small_kwargs

HORIZON = 3
EPISODE_LENGTH = 7


class TracedGoalEnv(gym.Env):
    """
    Goal env whose achieved goal is ``[episode_id, step]``; reached (reward 0) within 0.5 in the L1 norm, else -1.

    :param env_index: column of this env in its VecEnv (makes the episode ids unique)
    :param scalar_terminated: compute_terminated returns a scalar False (as gymnasium-robotics' Fetch envs do)
        instead of "goal reached exactly", per transition
    """

    def __init__(self, env_index: int = 0, scalar_terminated: bool = False):
        box = spaces.Box(-1e6, 1e6, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1, 1, shape=(1,), dtype=np.float32)
        self.env_index, self.scalar_terminated = env_index, scalar_terminated
        self.episode, self.step_count = -1, 0

    def _obs(self) -> dict[str, np.ndarray]:
        achieved = np.array([1000 * self.env_index + self.episode, self.step_count], dtype=np.float32)
        return {"observation": achieved.copy(), "achieved_goal": achieved, "desired_goal": self.goal.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.step_count = 0
        self.goal = np.array([-5.0, self.np_random.uniform(100, 200)], dtype=np.float32)  # never achieved
        return self._obs(), {}

    def step(self, action):
        self.step_count += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        truncated = self.step_count >= EPISODE_LENGTH
        return obs, reward, False, truncated, {}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -(np.abs(achieved_goal - desired_goal).sum(axis=-1) > 0.5).astype(np.float32)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        if self.scalar_terminated:
            return False
        return np.all(achieved_goal == desired_goal, axis=-1)


def make_vec_env(n_envs: int = 1, scalar_terminated: bool = False) -> DummyVecEnv:
    return DummyVecEnv([lambda i=i: TracedGoalEnv(i, scalar_terminated) for i in range(n_envs)])


def filled_buffer(
    n_steps: int, n_envs: int = 1, buffer_size: int = 10_000, vec_env=None, **kwargs
) -> tuple[HerSequenceReplayBuffer, DummyVecEnv]:
    """A buffer filled with ``n_steps`` steps of random actions in every column, as SB3's collect_rollouts stores them."""
    vec_env = vec_env or make_vec_env(n_envs)
    buffer = HerSequenceReplayBuffer(
        buffer_size, vec_env.observation_space, vec_env.action_space, vec_env, n_envs=n_envs, horizon=HORIZON, **kwargs
    )
    obs = vec_env.reset()
    for _ in range(n_steps):
        action = np.random.uniform(-1, 1, size=(n_envs, 1)).astype(np.float32)
        new_obs, reward, done, infos = vec_env.step(action)
        next_obs = {key: value.copy() for key, value in new_obs.items()}
        for i in np.flatnonzero(done):
            for key in next_obs:
                next_obs[key][i] = infos[i]["terminal_observation"][key]
        buffer.add(obs, next_obs, action, reward, done, infos)
        obs = new_obs
    return buffer, vec_env


def n_relabeled(buffer: HerSequenceReplayBuffer, batch_size: int) -> int:
    return int(batch_size * (1 - 1 / (buffer.n_sampled_goal + 1)))


def window_origin(samples, index: int) -> tuple[float, float]:
    """(episode id, step of the window's first observation) of a sampled window."""
    first = samples.observations["achieved_goal"][0, index].numpy()
    return float(first[0]), float(first[1])


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_relabeled_windows_hold_one_goal_of_their_own_episode(strategy):
    np.random.seed(0)
    buffer, vec_env = filled_buffer(60, n_envs=2, goal_selection_strategy=strategy)
    batch_size = 200
    samples = buffer.sample(batch_size)
    goals = samples.observations["desired_goal"]
    relabeled = n_relabeled(buffer, batch_size)
    assert relabeled == 160
    for i in range(relabeled):
        # one goal through all H + 1 observations of the window
        assert (goals[:, i] == goals[0, i]).all()
        episode, first_step = window_origin(samples, i)
        goal_episode, goal_step = goals[0, i].tolist()
        assert goal_episode == episode, "the goal must come from the window's own episode"
        # the goal is the achieved goal after a transition: step 1 .. EPISODE_LENGTH of the episode
        assert 1 <= goal_step <= EPISODE_LENGTH
        if strategy == "future":
            assert goal_step >= first_step + 1, "a future goal is achieved at or after the window's first transition"
        if strategy == "final":
            assert goal_step == EPISODE_LENGTH or goal_episode == max_episode_of_column(buffer, goal_episode)
    steps = goals[0, :relabeled, 1].numpy()
    if strategy == "episode":
        assert steps.min() == 1 and steps.max() == EPISODE_LENGTH
    vec_env.close()


def max_episode_of_column(buffer: HerSequenceReplayBuffer, episode_id: float) -> float:
    """The id of the newest (possibly running) episode stored in the column of ``episode_id``."""
    column = int(episode_id // 1000)
    return float(buffer.next_observations["achieved_goal"][(buffer.pos - 1) % buffer.buffer_size, column, 0])


def test_relabeled_rewards_and_terminations_are_recomputed_step_by_step():
    np.random.seed(1)
    buffer, vec_env = filled_buffer(40)
    env = vec_env.envs[0]
    samples = buffer.sample(64)
    relabeled = n_relabeled(buffer, 64)
    goals = samples.observations["desired_goal"].numpy()
    next_achieved = samples.observations["achieved_goal"][1:].numpy()
    expected_rewards = env.compute_reward(next_achieved, goals[1:], {})
    np.testing.assert_array_equal(samples.rewards[..., 0].numpy(), expected_rewards)
    expected_terminations = env.compute_terminated(next_achieved, goals[1:], {}).astype(np.float32)
    np.testing.assert_array_equal(samples.terminations[:, :relabeled, 0].numpy(), expected_terminations[:, :relabeled])
    # some relabeled steps reach their goal (reward 0) and, with an exact match, terminate; stored ones never do
    assert (samples.rewards[:, :relabeled] == 0).any() and samples.terminations[:, :relabeled].any()
    assert (samples.rewards[:, relabeled:] == -1).all() and not samples.terminations[:, relabeled:].any()
    vec_env.close()


def test_scalar_compute_terminated_holds_for_every_transition():
    np.random.seed(2)
    buffer, vec_env = filled_buffer(30, vec_env=make_vec_env(scalar_terminated=True))
    samples = buffer.sample(32)
    assert (samples.rewards == 0).any(), "goals are reached..."
    assert not samples.terminations.any(), "...but the env says its task never terminates"
    vec_env.close()


def test_unrelabeled_windows_are_as_stored():
    np.random.seed(3)
    buffer, vec_env = filled_buffer(40, n_sampled_goal=1)
    batch_size = 50
    plain = DictSequenceReplayBuffer.__new__(DictSequenceReplayBuffer)
    plain.__dict__.update(buffer.__dict__)  # the same storage, sampled without relabeling
    np.random.seed(4)
    start_rows, env_indices = buffer._sample_window_starts(batch_size)
    samples = buffer._get_samples(start_rows, env_indices=env_indices)
    stored = plain._get_samples(start_rows, env_indices=env_indices)
    relabeled = n_relabeled(buffer, batch_size)
    assert relabeled == 25
    for key in stored.observations:
        np.testing.assert_array_equal(samples.observations[key][:, relabeled:], stored.observations[key][:, relabeled:])
    for field in ("actions", "rewards", "terminations", "planner_means", "planner_stds"):
        np.testing.assert_array_equal(getattr(samples, field)[:, relabeled:], getattr(stored, field)[:, relabeled:])
        if field != "rewards" and field != "terminations":
            np.testing.assert_array_equal(getattr(samples, field), getattr(stored, field))  # actions never change
    # the stored desired goal (never achieved) was replaced in every relabeled window
    assert (samples.observations["desired_goal"][:, :relabeled, 0] != -5).all()
    assert (stored.observations["desired_goal"][..., 0] == -5).all()
    vec_env.close()


def test_running_episode_goals_only_from_what_happened():
    np.random.seed(5)
    buffer, vec_env = filled_buffer(EPISODE_LENGTH + 5, goal_selection_strategy="final")  # episode 1 runs, at step 5
    for _ in range(20):
        samples = buffer.sample(40)
        for i in range(n_relabeled(buffer, 40)):
            episode, _ = window_origin(samples, i)
            goal_step = samples.observations["desired_goal"][0, i, 1].item()
            assert goal_step == (EPISODE_LENGTH if episode == 0 else 5)
    vec_env.close()


def test_goals_survive_the_wrap_around():
    # 23 rows after 103 steps: the first 3 of the oldest episode (steps 77..83) are overwritten, its windows are not
    np.random.seed(6)
    buffer, vec_env = filled_buffer(103, buffer_size=23, goal_selection_strategy="episode")
    oldest_row = buffer.pos
    oldest_episode, oldest_step = buffer.observations["achieved_goal"][oldest_row, 0]
    oldest_step += 1  # the achieved goal after the oldest stored transition
    for _ in range(20):
        samples = buffer.sample(50)
        for i in range(n_relabeled(buffer, 50)):
            goal_episode, goal_step = samples.observations["desired_goal"][0, i].tolist()
            assert goal_episode == window_origin(samples, i)[0]
            if goal_episode == oldest_episode:
                assert goal_step >= oldest_step, "goals of an overwritten transition"
    vec_env.close()


def test_truncated_episode_is_closed_and_the_next_one_starts_fresh():
    np.random.seed(7)
    buffer, vec_env = filled_buffer(EPISODE_LENGTH + 4, goal_selection_strategy="final")
    buffer.truncate_last_episodes()
    assert buffer.episode_last_step[EPISODE_LENGTH : EPISODE_LENGTH + 4, 0].tolist() == [EPISODE_LENGTH + 3] * 4
    assert buffer.episode_first_step[EPISODE_LENGTH + 3, 0] == EPISODE_LENGTH
    obs = vec_env.reset()
    for _ in range(HORIZON):
        new_obs, reward, done, infos = vec_env.step(np.zeros((1, 1), dtype=np.float32))
        buffer.add(obs, new_obs, np.zeros((1, 1)), reward, done, infos)
        obs = new_obs
    assert buffer.episode_first_step[EPISODE_LENGTH + 4, 0] == EPISODE_LENGTH + 4
    assert (buffer.episode_last_step[EPISODE_LENGTH + 4 :, 0][:HORIZON] == -1).all()
    vec_env.close()


def test_vec_normalize_relabels_the_raw_goals():
    np.random.seed(8)
    vec_env = make_vec_env(2)
    normalize = VecNormalize(vec_env, norm_reward=False, clip_obs=1e9)  # unclipped: unnormalize_obs inverts it
    buffer, _ = filled_buffer(60, n_envs=2, vec_env=vec_env)
    for _ in range(5):  # give VecNormalize statistics that differ from the identity
        normalize.reset()
        for _ in range(10):
            normalize.step(np.zeros((2, 1), dtype=np.float32))
    samples = buffer.sample(64, env=normalize)
    raw_goals = normalize.unnormalize_obs({key: value.numpy() for key, value in samples.observations.items()})
    raw_next_achieved = raw_goals["achieved_goal"][1:]
    expected = vec_env.envs[0].compute_reward(raw_next_achieved, raw_goals["desired_goal"][1:], {})
    np.testing.assert_array_equal(samples.rewards[..., 0].numpy(), expected)
    assert not np.allclose(samples.observations["achieved_goal"].numpy(), raw_goals["achieved_goal"]), "not normalized"
    vec_env.close()


def test_buffer_pickles_without_its_env_and_samples_again_once_given_one(tmp_path):
    np.random.seed(9)
    buffer, vec_env = filled_buffer(40, copy_info_dict=True)
    loaded = pickle.loads(pickle.dumps(buffer))
    assert loaded.env is None and buffer.env is vec_env
    with pytest.raises(RuntimeError, match="set_env"):
        loaded.sample(8)
    loaded.set_env(vec_env)
    np.random.seed(10)
    expected = buffer.sample(16)
    np.random.seed(10)
    again = loaded.sample(16)
    for key in expected.observations:
        np.testing.assert_array_equal(again.observations[key], expected.observations[key])
    np.testing.assert_array_equal(again.rewards, expected.rewards)
    vec_env.close()


def test_clear_errors():
    vec_env = make_vec_env()
    obs_space, action_space = vec_env.observation_space, vec_env.action_space
    without_goals = spaces.Dict({"observation": obs_space["observation"]})
    with pytest.raises(ValueError, match="achieved_goal"):
        HerSequenceReplayBuffer(100, without_goals, action_space, vec_env)
    other_shape = spaces.Dict({**obs_space.spaces, "desired_goal": spaces.Box(-1, 1, (3,))})
    with pytest.raises(ValueError, match="one shape"):
        HerSequenceReplayBuffer(100, other_shape, action_space, vec_env)
    with pytest.raises(ValueError, match="future"):
        HerSequenceReplayBuffer(100, obs_space, action_space, vec_env, goal_selection_strategy="best")
    with pytest.raises(ValueError, match="n_sampled_goal"):
        HerSequenceReplayBuffer(100, obs_space, action_space, vec_env, n_sampled_goal=-1)
    no_reward = DummyVecEnv([lambda: gym.wrappers.TimeLimit(NoRewardGoalEnv(), 5)])
    with pytest.raises(ValueError, match="compute_reward"):
        HerSequenceReplayBuffer(100, obs_space, action_space, no_reward)
    with pytest.raises(ValueError, match="HerSequenceReplayBuffer"):
        TDMPC2("MultiInputPolicy", vec_env, replay_buffer_class=HerReplayBuffer, **small_kwargs())
    with pytest.raises(ValueError, match="env"):
        TDMPC2(
            "MultiInputPolicy",
            vec_env,
            replay_buffer_class=HerSequenceReplayBuffer,
            replay_buffer_kwargs=dict(env=vec_env),
            **small_kwargs(),
        )
    vec_env.close()


class NoRewardGoalEnv(TracedGoalEnv):
    """A Dict env with goal keys but no goal functions."""

    def __getattribute__(self, name):
        if name in ("compute_reward", "compute_terminated"):
            raise AttributeError(name)
        return super().__getattribute__(name)

    def step(self, action):
        self.step_count += 1
        return self._obs(), -1.0, False, False, {}


def test_tdmpc2_learns_saves_and_reloads_with_her(tmp_path):
    vec_env = make_vec_env(2)
    model = TDMPC2(
        "MultiInputPolicy",
        vec_env,
        replay_buffer_class=HerSequenceReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        seed=0,
        **small_kwargs(learning_starts=20, buffer_size=400),
    )
    assert model.replay_buffer.env is vec_env
    assert "env" not in model.replay_buffer_kwargs  # never saved with the model
    model.learn(60)
    assert model.replay_buffer.n_added == 30  # 60 steps of 2 envs
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = TDMPC2.load(tmp_path / "model", env=vec_env)
    assert isinstance(loaded.replay_buffer, HerSequenceReplayBuffer) and loaded.replay_buffer.env is vec_env
    assert loaded.replay_buffer.n_sampled_goal == 2
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.env is vec_env and loaded.replay_buffer.n_added == 30
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.replay_buffer.n_added == 40
    # relabeled windows were trained on: the goal key of the sampled batch is not the stored one
    samples = loaded.replay_buffer.sample(16)
    assert (samples.observations["desired_goal"][:, : n_relabeled(loaded.replay_buffer, 16), 0] != -5).all()
    vec_env.close()


def test_tdmpc_trains_on_relabeled_windows():
    from sb3_tdmpc import TDMPC
    from tests.conftest import small_tdmpc_kwargs

    vec_env = make_vec_env()
    model = TDMPC(
        "MultiInputPolicy",
        vec_env,
        replay_buffer_class=HerSequenceReplayBuffer,
        seed=0,
        **small_tdmpc_kwargs(learning_starts=20, buffer_size=400),
    )
    model.learn(40)
    assert model.replay_buffer.env is vec_env and model.replay_buffer.n_added == 40
    assert model._n_updates >= 20  # the seed-phase burst and the updates after it sampled relabeled windows
    vec_env.close()
