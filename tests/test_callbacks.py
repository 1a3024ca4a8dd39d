"""SB3 callbacks, logger/tensorboard and VecNormalize with TDMPC2, as in SB3's tests/test_callbacks.py."""

import os
import signal

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.callbacks import EvalAfterUpdatesCallback, WholeCheckpointCallback
from tests.conftest import small_kwargs


class UpdatesAtEvaluation(BaseCallback):
    """Records the model's update count and the parent's step count at each evaluation (``callback_after_eval``)."""

    def __init__(self, stop_after: int | None = None):
        super().__init__()
        self.updates: list[int] = []
        self.steps: list[int] = []
        self.stop_after = stop_after

    def _on_step(self) -> bool:
        self.updates.append(self.model._n_updates)
        self.steps.append(self.parent.num_timesteps)
        return self.stop_after is None or len(self.updates) < self.stop_after


def test_eval_and_checkpoint_callbacks(tmp_path):
    eval_env = make_vec_env("Pendulum-v1", n_envs=2, seed=1)
    evaluation = EvalCallback(
        eval_env, eval_freq=40, n_eval_episodes=2, log_path=str(tmp_path / "eval"), best_model_save_path=str(tmp_path)
    )
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    model.learn(100, callback=[evaluation, checkpoint])
    results = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(results["timesteps"], [40, 80])
    assert results["results"].shape == (2, 2) and np.all(results["results"] < 0)
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(os.listdir(tmp_path / "ckpt")) == [
        "rl_model_100_steps.zip",
        "rl_model_50_steps.zip",
        "rl_model_replay_buffer_100_steps.pkl",
        "rl_model_replay_buffer_50_steps.pkl",
    ]
    TDMPC2.load(tmp_path / "ckpt" / "rl_model_100_steps.zip").load_replay_buffer(
        tmp_path / "ckpt" / "rl_model_replay_buffer_100_steps.pkl"
    )


class InterruptedSave(TDMPC2):
    """Gets a Ctrl-C while its model is being written (as a user's or a scheduler's stop may land)."""

    def _excluded_save_params(self):
        os.kill(os.getpid(), signal.SIGINT)
        return super()._excluded_save_params()


@pytest.mark.parametrize("callback_class", [CheckpointCallback, WholeCheckpointCallback])
def test_a_ctrl_c_during_a_checkpoint_keeps_its_replay_buffer(tmp_path, callback_class):
    model = InterruptedSave("MlpPolicy", "Pendulum-v1", **small_kwargs())
    checkpoint = callback_class(save_freq=30, save_path=str(tmp_path), save_replay_buffer=True)
    with pytest.raises(KeyboardInterrupt):
        model.learn(60, callback=checkpoint)
    assert model.num_timesteps == 30 and (tmp_path / "rl_model_30_steps.zip").is_file()
    whole = (tmp_path / "rl_model_replay_buffer_30_steps.pkl").is_file()
    assert whole == (callback_class is WholeCheckpointCallback)  # SB3's callback stops after the model's file


@pytest.mark.parametrize(
    "callback_class, learning_starts, updates_at_evaluations",
    [
        # SB3's EvalCallback evaluates inside the rollout, before the updates of the episode it closes.
        (EvalCallback, 200, [0, 0, 200]),
        # After the updates of the episode under way at the evaluation step: the one ending at 400 (the burst) for 200,
        # the one ending at 600 for 400 and 600 (at the end of training).
        (EvalAfterUpdatesCallback, 200, [200, 400, 400]),
        # A seed phase of two episodes: the episode under way at 200 ends at 400 with no update (SB3 trains once
        # num_timesteps > 400), so the evaluation due at 200 runs then, on the untrained model, as the official TD-MPC
        # loop evaluates in its seed phase; the one due at 400 follows the burst of 400 updates.
        (EvalAfterUpdatesCallback, 400, [0, 400, 400]),
    ],
)
def test_evaluation_after_the_updates_of_its_step(tmp_path, callback_class, learning_starts, updates_at_evaluations):
    # Updates after each Pendulum episode (200 steps): the burst of learning_starts updates follows the first episode
    # that ends past learning_starts, then 200 updates per episode.
    kwargs = small_kwargs(learning_starts=learning_starts, train_freq=(1, "episode"), gradient_steps=-1)
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **kwargs)
    recorder = UpdatesAtEvaluation()
    evaluation = callback_class(
        model.get_env(), eval_freq=200, n_eval_episodes=1, log_path=str(tmp_path), callback_after_eval=recorder
    )
    model.learn(600, callback=evaluation)
    with np.load(tmp_path / "evaluations.npz") as log:
        np.testing.assert_array_equal(log["timesteps"], [200, 400, 600])  # recorded at the steps they were due
    assert recorder.steps == [200, 400, 600]
    assert recorder.updates == updates_at_evaluations


class StoppedInTheBurst(TDMPC2):
    """Gets a Ctrl-C after 100 updates of its seed-phase burst (once)."""

    stopped = False

    def _gradient_step(self, batch_size):
        if self.seed_updates_completed == 100 and not self.stopped:
            self.stopped = True
            raise KeyboardInterrupt
        return super()._gradient_step(batch_size)


class StopAt(BaseCallback):
    """Raises KeyboardInterrupt (a Ctrl-C) at an env step of the model."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.step:
            raise KeyboardInterrupt
        return True


@pytest.mark.parametrize("stopped", ["mid-episode", "in-the-burst"])
def test_an_evaluation_owed_when_training_stopped_runs_when_it_continues(tmp_path, stopped):
    # As test_evaluation_after_the_updates_of_its_step, stopped at step 300 (the evaluation due at 200 waits for the
    # updates of the episode ending at 400) or in the burst at step 400 (the evaluations due at 200 and 400 wait).
    kwargs = small_kwargs(learning_starts=200, train_freq=(1, "episode"), gradient_steps=-1)
    model = StoppedInTheBurst("MlpPolicy", "Pendulum-v1", **kwargs)
    evaluation = EvalAfterUpdatesCallback(model.get_env(), eval_freq=200, n_eval_episodes=1, log_path=str(tmp_path))
    with pytest.raises(KeyboardInterrupt):
        model.learn(600, callback=[evaluation, StopAt(300 if stopped == "mid-episode" else -1)])
    assert not (tmp_path / "evaluations.npz").exists()
    owed = [[200, 200, 0]] + ([[400, 400, 0]] if stopped == "in-the-burst" else [])
    assert model.owed_evaluations == owed and model._n_updates == (0 if stopped == "mid-episode" else 100)
    model.save(tmp_path / "stopped")
    model.save_replay_buffer(tmp_path / "stopped_buffer")

    continued = TDMPC2.load(tmp_path / "stopped", env=model.get_env())
    continued.load_replay_buffer(tmp_path / "stopped_buffer")
    assert continued.owed_evaluations == owed
    recorder = UpdatesAtEvaluation()
    evaluation = EvalAfterUpdatesCallback(
        continued.get_env(), eval_freq=200, n_eval_episodes=1, log_path=str(tmp_path), callback_after_eval=recorder
    )
    continued.learn(600 - continued.num_timesteps, callback=evaluation, reset_num_timesteps=False)
    with np.load(tmp_path / "evaluations.npz") as log:
        np.testing.assert_array_equal(log["timesteps"], [200, 400, 600])
    assert continued.owed_evaluations == []
    if stopped == "in-the-burst":
        assert recorder.updates == [200, 400, 400]  # as if never stopped: 200 right after the rest of the burst
    else:
        # the burst runs before the model acts again (the seed phase is over), 200 then at once; the episode under way
        # at 300 restarts (300-500): 400 after its updates; SB3 collects the episode under way at 600 to its end (700)
        assert recorder.updates == [200, 400, 600] and continued.num_timesteps == 700


class InterruptedEvaluationEnv(gym.Wrapper):
    """Raises KeyboardInterrupt (a Ctrl-C) at its ``at``-th step, once: a stop that lands during an evaluation."""

    def __init__(self, env: gym.Env, at: int):
        super().__init__(env)
        self.at, self.steps = at, 0

    def step(self, action):
        self.steps += 1
        if self.steps == self.at:
            raise KeyboardInterrupt
        return super().step(action)


def test_an_evaluation_a_stop_cut_short_runs_first_when_training_continues(tmp_path):
    # Updates every step: a Ctrl-C 50 steps into the evaluation due at step 60 keeps it owed with the model, which the
    # continued run evaluates before it acts or updates again, recorded at 60, then the one due at 120.
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    stopping_env = DummyVecEnv([lambda: InterruptedEvaluationEnv(gym.make("Pendulum-v1"), at=50)])
    evaluation = EvalAfterUpdatesCallback(stopping_env, eval_freq=60, n_eval_episodes=1, log_path=str(tmp_path))
    with pytest.raises(KeyboardInterrupt):
        model.learn(200, callback=evaluation)
    updates = model._n_updates
    assert model.num_timesteps == 60 and updates > 0 and model.owed_evaluations == [[60, 60, updates]]
    assert not (tmp_path / "evaluations.npz").exists()
    model.save(tmp_path / "stopped")
    model.save_replay_buffer(tmp_path / "stopped_buffer")

    continued = TDMPC2.load(tmp_path / "stopped", env=model.get_env())
    continued.load_replay_buffer(tmp_path / "stopped_buffer")
    recorder, eval_env = UpdatesAtEvaluation(), make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    evaluation = EvalAfterUpdatesCallback(
        eval_env, eval_freq=60, n_eval_episodes=1, log_path=str(tmp_path), callback_after_eval=recorder
    )
    continued.learn(60, callback=evaluation, reset_num_timesteps=False)
    with np.load(tmp_path / "evaluations.npz") as log:
        np.testing.assert_array_equal(log["timesteps"], [60, 120])
    # 60 as it was due, then 120 after the updates of steps 61-119 (one each; the step cut at 60 was not trained on)
    assert recorder.updates == [updates, updates + 59]
    assert continued.owed_evaluations == []


@pytest.mark.parametrize("train_freq, stopped_at", [(1, 60), ((1, "episode"), 201)])
def test_evaluation_after_updates_can_stop_training(train_freq, stopped_at):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(train_freq=train_freq))
    recorder = UpdatesAtEvaluation(stop_after=1)
    evaluation = EvalAfterUpdatesCallback(model.get_env(), eval_freq=60, n_eval_episodes=1, callback_after_eval=recorder)
    model.learn(1000, callback=evaluation)
    # per step: at its step, as SB3's; after episodes: after the first episode's updates, then at the next env step
    assert recorder.steps == [60] and model.num_timesteps == stopped_at


def test_stop_training_callback():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    model.learn(10_000, callback=StopTrainingOnMaxEpisodes(max_episodes=1))
    assert model.num_timesteps == 200  # one Pendulum episode


def test_tensorboard_run_name_and_train_metrics(tmp_path):
    pytest.importorskip("tensorboard")
    model = TDMPC2("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path), verbose=0, **small_kwargs())
    model.learn(60)
    model.learn(60, reset_num_timesteps=False)
    model.learn(60)
    assert sorted(os.listdir(tmp_path)) == ["TDMPC2_1", "TDMPC2_2"]
    logged = model.logger.name_to_value
    for key in (
        "consistency_loss",
        "reward_loss",
        "value_loss",
        "total_loss",
        "grad_norm",
        "pi_loss",
        "pi_grad_norm",
        "pi_entropy",
        "q_scale",
        "update_time_ms",
        "plan_time_ms",
        "learning_rate",
    ):
        assert f"train/{key}" in logged, key


def test_vec_normalize(tmp_path):
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2, seed=0), norm_obs=True, norm_reward=True)
    model = TDMPC2("MlpPolicy", env, **small_kwargs(learning_starts=40))
    model.learn(120)
    # the buffer keeps the original observations; samples are normalised with the current statistics
    raw = model.replay_buffer.observations[: model.replay_buffer.pos]  # 60 steps of each of the 2 envs
    # Pendulum's raw observations are (cos, sin, velocity): normalised ones would not lie on the unit circle
    assert raw.shape == (60, 2, 3)
    np.testing.assert_allclose(raw[..., 0] ** 2 + raw[..., 1] ** 2, 1.0, atol=1e-5)
    np.random.seed(0)
    sample = model.replay_buffer.sample(32, env=env)
    assert float(sample.observations.abs().max()) <= env.clip_obs
    env.save(tmp_path / "vecnormalize.pkl")
    model.save(tmp_path / "model")
    loaded_env = VecNormalize.load(tmp_path / "vecnormalize.pkl", make_vec_env("Pendulum-v1", n_envs=2))
    loaded = TDMPC2.load(tmp_path / "model", env=loaded_env)
    count = loaded_env.obs_rms.count
    loaded.learn(20, reset_num_timesteps=False)
    # the statistics go on from the saved ones: the reset observations of the 2 envs, then 10 steps of each
    assert loaded.num_timesteps == 140 and loaded_env.obs_rms.count == pytest.approx(count + 2 + 20)
