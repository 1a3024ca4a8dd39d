"""Tests of the multitask VecEnv: one task per env column, padded observations and actions, the task index."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.envs import make_multitask_vec_env
from sb3_tdmpc.envs.multitask import MultitaskVecEnv, TaskSpec
from tests.conftest import small_kwargs

# Pendulum: observation 3, action 1 in [-2, 2], 200 steps; Reacher: observation 10, action 2 in [-1, 1], 50 steps.
TASKS = ["Pendulum-v1", "Reacher-v5"]


class RecordActions(gym.Wrapper):
    """Keeps the actions the task's own env receives."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.array(action))
        return self.env.step(action)


def test_columns_run_their_task_with_padded_spaces():
    vec_env = make_multitask_vec_env(TASKS, n_envs_per_task=2, seed=0)
    assert isinstance(vec_env, MultitaskVecEnv) and vec_env.num_envs == 4
    assert vec_env.tasks == [TaskSpec("Pendulum-v1", 3, 1, 200), TaskSpec("Reacher-v5", 10, 2, 50)]
    assert vec_env.column_tasks.tolist() == [0, 0, 1, 1]
    assert vec_env.observation_space["observation"].shape == (10,) and vec_env.observation_space["task"].n == 2
    assert vec_env.action_space.shape == (2,) and (vec_env.action_space.low == -1).all()
    np.testing.assert_array_equal(vec_env.action_masks(), [[1, 0], [1, 1]])
    obs = vec_env.reset()
    assert obs["task"].tolist() == [0, 0, 1, 1]
    assert (obs["observation"][:2, 3:] == 0).all() and (obs["observation"][2:, 3:] != 0).any()
    # Pendulum's observation (cos, sin, velocity) in the first 3 entries
    np.testing.assert_allclose(np.hypot(obs["observation"][:2, 0], obs["observation"][:2, 1]), 1.0, rtol=1e-5)
    obs, _, _, infos = vec_env.step(np.zeros((4, 2), dtype=np.float32))
    assert [info["task"] for info in infos] == ["Pendulum-v1", "Pendulum-v1", "Reacher-v5", "Reacher-v5"]
    vec_env.close()


def test_actions_are_rescaled_to_each_task_and_the_padding_is_ignored():
    vec_env = make_multitask_vec_env(TASKS, wrapper_class=RecordActions, seed=0)
    vec_env.reset()
    vec_env.step(np.array([[1.0, 0.7], [-0.5, 0.25]], dtype=np.float32))
    vec_env.step(np.array([[-1.0, -0.3], [1.0, -1.0]], dtype=np.float32))
    pendulum, reacher = (env.get_wrapper_attr("received") for env in vec_env.venv.envs)
    np.testing.assert_allclose(np.concatenate(pendulum), [2.0, -2.0])  # [-1, 1] -> [-2, 2], the second entry dropped
    np.testing.assert_allclose(np.stack(reacher), [[-0.5, 0.25], [1.0, -1.0]])
    vec_env.close()


def test_monitor_records_each_task_and_seeds_repeat():
    first = make_multitask_vec_env(TASKS, seed=3, monitor_kwargs=dict(info_keywords=()))
    second = make_multitask_vec_env(TASKS, seed=3)
    np.testing.assert_array_equal(first.reset()["observation"], second.reset()["observation"])
    for one, other in zip(first.venv.envs, second.venv.envs, strict=True):
        np.testing.assert_array_equal(one.action_space.sample(), other.action_space.sample())
    actions = np.zeros((2, 2), dtype=np.float32)
    lengths = {}
    for _ in range(200):
        _, _, dones, infos = first.step(actions)
        second.step(actions)
        for column in np.flatnonzero(dones):
            lengths.setdefault(infos[column]["task"], infos[column]["episode"]["l"])
    assert lengths == {"Pendulum-v1": 200, "Reacher-v5": 50}
    first.close()
    second.close()


def test_vec_normalize_evaluate_policy_and_a_tdmpc2_run():
    vec_env = VecNormalize(make_multitask_vec_env(TASKS, seed=0), norm_obs_keys=["observation"], norm_reward=False)
    # the multitask attributes are reachable through VecEnv wrappers
    assert vec_env.tasks[1].name == "Reacher-v5" and vec_env.column_tasks.tolist() == [0, 1]
    model = TDMPC2("MultiInputPolicy", vec_env, seed=0, **small_kwargs(learning_starts=20))
    model.learn(40)
    obs = vec_env.reset()
    assert obs["task"].tolist() == [0, 1]
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (2, 2) and actions.dtype == np.float32 and (np.abs(actions) <= 1).all()
    returns, lengths = evaluate_policy(model, vec_env, n_eval_episodes=2, return_episode_rewards=True)
    assert sorted(lengths) == [50, 200] and all(np.isfinite(returns))
    vec_env.close()


def test_subprocess_columns():
    vec_env = make_multitask_vec_env(TASKS, seed=0, vec_env_cls=SubprocVecEnv)
    obs = vec_env.reset()
    assert obs["task"].tolist() == [0, 1] and obs["observation"].shape == (2, 10)
    vec_env.close()


def test_clear_errors():
    with pytest.raises(ValueError, match="at least 2 distinct"):
        make_multitask_vec_env(["Pendulum-v1"])
    with pytest.raises(ValueError, match="at least 2 distinct"):
        make_multitask_vec_env(["Pendulum-v1", "Pendulum-v1"])
    with pytest.raises(ValueError, match="n_envs_per_task"):
        make_multitask_vec_env(TASKS, n_envs_per_task=0)
    with pytest.raises(ValueError, match="not among the tasks"):
        make_multitask_vec_env(TASKS, env_kwargs={"Hopper-v5": {}})
    with pytest.raises(ValueError, match="FlattenObservation"):
        make_multitask_vec_env(["Pendulum-v1", "CartPole-v1"], wrapper_class=lambda env: DictObservation(env))
    with pytest.raises(ValueError, match="actions must be a 1-D Box"):
        make_multitask_vec_env(["Pendulum-v1", "CartPole-v1"])


class DictObservation(gym.ObservationWrapper):
    """Turns a Box observation into a Dict one."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = gym.spaces.Dict({"state": env.observation_space})

    def observation(self, observation):
        return {"state": observation}


def test_task_groups_are_registered_and_say_how_to_build_them():
    from sb3_tdmpc.envs import MULTITASK_GROUPS

    assert set(MULTITASK_GROUPS) <= set(gym.registry)
    with pytest.raises(ValueError, match="make_multitask_vec_env"):
        gym.make("mt/dmc-cartpole-v0")


def test_eval_callback_reports_every_task(tmp_path):
    from stable_baselines3.common.logger import configure

    from sb3_tdmpc.common.callbacks import MultitaskEvalCallback

    model = TDMPC2("MultiInputPolicy", make_multitask_vec_env(TASKS, seed=0), seed=0, **small_kwargs(learning_starts=20))
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = MultitaskEvalCallback(
        make_multitask_vec_env(TASKS, seed=1), n_eval_episodes=4, eval_freq=15, log_path=str(tmp_path)
    )
    model.learn(60, callback=callback)  # 30 steps of 2 columns: evaluations at 15 and 30
    with np.load(tmp_path / "evaluations.npz") as log:
        assert log["task_names"].tolist() == TASKS
        assert log["episode_tasks"].shape == log["results"].shape == (2, 4)
        # aligned with evaluate_policy's episodes: Pendulum's last 200 steps, Reacher's 50
        lengths = np.where(log["episode_tasks"] == 0, 200, 50)
        np.testing.assert_array_equal(log["ep_lengths"], lengths)
        results, episode_tasks = log["results"][-1], log["episode_tasks"][-1]
    progress = np.genfromtxt(tmp_path / "progress.csv", delimiter=",", names=True, deletechars="")
    last = progress[-1]
    for index, task in enumerate(TASKS):
        assert last[f"eval/{task}/mean_reward"] == pytest.approx(results[episode_tasks == index].mean(), rel=1e-5)
    task_means = [results[episode_tasks == index].mean() for index in range(2)]
    assert last["eval/task_mean_reward"] == pytest.approx(np.mean(task_means), rel=1e-5)


def test_eval_callback_is_sb3_s_on_a_single_task_env(tmp_path):
    from sb3_tdmpc.common.callbacks import MultitaskEvalCallback

    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs(learning_starts=20))
    callback = MultitaskEvalCallback(model.get_env(), n_eval_episodes=1, eval_freq=30, log_path=str(tmp_path))
    model.learn(30, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as log:
        assert sorted(log.keys()) == ["ep_lengths", "results", "timesteps"]
    with pytest.warns(UserWarning, match="multiple"):
        MultitaskEvalCallback(make_multitask_vec_env(TASKS), n_eval_episodes=3)
