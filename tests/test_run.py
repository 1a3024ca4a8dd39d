"""End-to-end runs of TDMPC2 on real environments, as in SB3's tests/test_run.py."""

import os
import time

import gymnasium as gym
from gymnasium import spaces
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import get_linear_fn

from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.common.buffers import DictSequenceReplayBuffer, SequenceReplayBuffer
from sb3_tdmpc.common.encoders import PixelEncoder, TDMPCPixelEncoder, random_shift
from tests.conftest import DictObsEnv, ImageObsEnv, small_kwargs


def test_learn_pendulum_updates_parameters():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs())
    before = [p.detach().clone() for p in model.policy.world_model.parameters()]
    model.learn(120)
    assert model.num_timesteps == 120
    assert isinstance(model.replay_buffer, SequenceReplayBuffer)
    # seed burst (50 updates) + one update per env step after learning_starts
    assert model._n_updates == 50 + (120 - 51)
    changed = [not np.allclose(b, p.detach()) for b, p in zip(before, model.policy.world_model.parameters(), strict=True)]
    assert any(changed)
    # Pendulum: T=200 -> gamma = 39/40; never terminates -> no termination head
    assert model.gamma == pytest.approx(0.975)
    assert model.episodic is False and model.policy.world_model.termination_head is None


def test_auto_settings_from_episode_length():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts="auto", iterations="auto"))
    assert model.learning_starts == 1000  # max(1000, 5 * 200)
    assert model.iterations == 6
    model = TDMPC2("MlpPolicy", "Pendulum-v1", gamma=0.9, **small_kwargs(iterations="auto"))
    assert model.gamma == 0.9 and model.policy.planner_config.discount == 0.9


def test_episodic_env_trains_termination_head():
    model = TDMPC2("MlpPolicy", "InvertedPendulum-v5", seed=1, **small_kwargs(learning_starts=60))
    assert model.episodic is True
    assert model.policy.world_model.termination_head is not None
    model.learn(100)
    assert "train/termination_loss" in model.logger.name_to_value
    # The window-ending terminations reach the loss: InvertedPendulum falls quickly under random actions.
    assert model.replay_buffer.dones[: model.replay_buffer.pos].sum() > 0


def test_episodic_can_be_forced_off():
    model = TDMPC2("MlpPolicy", "InvertedPendulum-v5", episodic=False, **small_kwargs())
    assert model.policy.world_model.termination_head is None
    model.learn(60)
    assert "train/termination_loss" not in model.logger.name_to_value


@pytest.mark.parametrize(
    "train_freq, expected_updates, expected_steps",
    [
        (1, 50 + 209, 260),  # the burst of 50 at step 51, then one per step
        (2, 50 + 104, 260),  # rollouts end at even steps: the burst at 52, then one per rollout at 54..260
        ((3, "step"), 50 + 70, 261),  # the burst at 51, then one at 54..261
        ((1, "episode"), 50 + 1, 400),  # the burst after the first 200-step episode, one update after the second
    ],
)
def test_train_freq(train_freq, expected_updates, expected_steps):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", train_freq=train_freq, **small_kwargs())
    model.learn(260)
    assert model._n_updates == expected_updates and model.num_timesteps == expected_steps


def test_multi_env_gradient_steps_all():
    env = make_vec_env("Pendulum-v1", n_envs=3, seed=0)
    model = TDMPC2("MlpPolicy", env, gradient_steps=-1, **small_kwargs(learning_starts=30))
    model.learn(90)
    assert model.num_timesteps == 90
    assert model.replay_buffer.n_envs == 3
    # burst of 30 updates at the first train call, then 3 (one per env step) per rollout
    assert model._n_updates == 30 + 3 * (90 // 3 - 10 - 1)


def test_dict_observations_multi_input_policy():
    model = TDMPC2("MultiInputPolicy", DictObsEnv(), seed=0, **small_kwargs(learning_starts=30))
    assert isinstance(model.replay_buffer, DictSequenceReplayBuffer)
    model.learn(60)
    obs, _ = DictObsEnv().reset(seed=0)
    action, _state = model.predict(obs, deterministic=True)
    assert action.shape == (2,)
    assert -1 <= action[0] <= 1 and 0 <= action[1] <= 2


def test_policy_constraint_and_schedule_and_noise():
    model = TDMPC2(
        "MlpPolicy",
        "Pendulum-v1",
        policy_constraint=True,
        learning_rate=get_linear_fn(1e-3, 1e-4, 1.0),
        action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)),
        constraint_q_scale_threshold=0.0,
        **small_kwargs(),
    )
    model.learn(70)
    logged = model.logger.name_to_value
    assert "train/policy_constraint_loss" in logged
    assert logged["train/policy_constraint_active"] == 1.0
    # the encoder keeps its 0.3 learning-rate scale under a schedule
    encoder_group, other_group = model.policy.optimizer.param_groups
    assert encoder_group["lr"] == pytest.approx(0.3 * other_group["lr"])
    assert other_group["lr"] < 1e-3


def test_every_update_runs_in_training_mode_at_the_scheduled_rate_and_train_logs_it():
    schedule = get_linear_fn(1e-3, 1e-4, 1.0)
    model = TDMPC2("MlpPolicy", "Pendulum-v1", learning_rate=schedule, **small_kwargs(learning_starts=20))
    modes = []
    update = model._update

    def recording_update(batch):
        modes.append(model.policy.training)
        return update(batch)

    model._update = recording_update
    model.learn(30)
    assert len(modes) == model._n_updates == 20 + 9 and all(modes)  # burst, then one update per step after step 21
    assert not model.policy.training  # the policy acts in eval mode again after each train() call
    # the rate of the last train() call: the schedule at the progress it was called at (no step since)
    encoder_group, other_group = model.policy.optimizer.param_groups
    rate = schedule(model._current_progress_remaining)
    assert rate < 1e-3 and other_group["lr"] == pytest.approx(rate) and encoder_group["lr"] == pytest.approx(0.3 * rate)
    assert model.policy.pi_optimizer.param_groups[0]["lr"] == pytest.approx(rate)
    logged = model.logger.name_to_value  # no episode ended: the last call's records are still there
    assert logged["train/n_updates"] == 29 and logged["train/update_time_ms"] > 0
    assert "train/q_scale" in logged and "train/consistency_loss" in logged
    assert logged["train/plan_time_ms"] > 0 and model._plan_times_ms == []  # the plans since the last call, then cleared


def test_a_train_call_of_one_update_logs_it_with_its_time():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=20))
    model.learn(21)  # the seed phase and its burst of 20 updates
    start = time.perf_counter()
    model.train(gradient_steps=1, batch_size=8)
    wall_ms = 1000 * (time.perf_counter() - start)
    logged = model.logger.name_to_value
    assert model._n_updates == logged["train/n_updates"] == 21
    assert 0 < logged["train/update_time_ms"] <= wall_ms


def test_planner_statistics_stored_with_transitions():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=20))
    model.learn(40)
    buffer = model.replay_buffer
    seed_rows = slice(0, 20)
    np.testing.assert_allclose(buffer.planner_stds[seed_rows], buffer.random_action_std)
    planned_stds = buffer.planner_stds[20:40]
    assert np.all(planned_stds <= model.max_std + 1e-6) and np.all(planned_stds >= model.min_std - 1e-6)
    assert not np.allclose(planned_stds, buffer.random_action_std)


def test_gym_env_is_wrapped_and_asymmetric_bounds():
    env = gym.make("Pendulum-v1")
    env = gym.wrappers.RescaleAction(env, min_action=np.array([0.0]), max_action=np.array([3.0]))
    model = TDMPC2("MlpPolicy", env, **small_kwargs())
    model.learn(60)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        action, _ = model.predict(obs)
        assert 0.0 <= action[0] <= 3.0


def test_image_observations_cnn_policy(tmp_path):
    model = TDMPC2(
        "CnnPolicy",
        ImageObsEnv(),
        seed=0,
        **small_kwargs(
            learning_starts=30, policy_kwargs=dict(model_size=1, latent_dim=16, mlp_dim=32, num_q=2, num_channels=8)
        ),
    )
    # SB3 transposes channel-last images; the conv encoder sees (C, H, W)
    assert model.observation_space.shape == (3, 40, 40)
    model.learn(60)
    obs, _ = ImageObsEnv().reset(seed=1)
    action, _ = model.predict(obs.transpose(2, 0, 1), deterministic=True)
    model.save(tmp_path / "cnn")
    loaded = TDMPC2.load(tmp_path / "cnn")
    np.testing.assert_allclose(loaded.predict(obs.transpose(2, 0, 1), deterministic=True)[0], action, atol=1e-6)


def test_random_shift_moves_whole_images_by_at_most_pad():
    images = th.zeros(64, 1, 8, 8)
    images[:, :, 4, 4] = 1.0
    shifted = random_shift(images, pad=2, generator=th.Generator().manual_seed(0))
    assert shifted.shape == images.shape
    rows, cols = (shifted[:, 0] == 1).nonzero()[:, 1], (shifted[:, 0] == 1).nonzero()[:, 2]
    assert th.all((rows - 4).abs() <= 2) and th.all((cols - 4).abs() <= 2)
    assert len(set(zip(rows.tolist(), cols.tolist(), strict=True))) > 5  # different offsets per image


def test_random_shift_crops_the_replicate_padded_images_at_its_offsets():
    images = th.rand(16, 3, 6, 5)
    shifted = random_shift(images, pad=2, generator=th.Generator().manual_seed(3))
    offsets = th.randint(0, 5, (16, 2), generator=th.Generator().manual_seed(3))  # its draw: (row, column) per image
    padded = th.nn.functional.pad(images, (2, 2, 2, 2), mode="replicate")
    for image, (row, col) in enumerate(offsets.tolist()):
        assert th.equal(shifted[image], padded[image, :, row : row + 6, col : col + 5])
    assert shifted.is_contiguous(memory_format=th.channels_last)  # as the conv stacks take them


@pytest.mark.parametrize("encoder_class", [PixelEncoder, TDMPCPixelEncoder])
def test_pixel_encoders_convolve_channels_last_with_the_values_and_gradients_of_channel_first(encoder_class):
    th.manual_seed(0)
    encoder = encoder_class(spaces.Box(0, 255, (6, 40, 40), np.uint8), num_channels=8).eval()
    layouts = []
    encoder.convs[0].register_forward_pre_hook(
        lambda _, inputs: layouts.append(inputs[0].is_contiguous(memory_format=th.channels_last))
    )
    images = th.rand(2, 3, 6, 40, 40)  # (batch, time, C, H, W)
    features = encoder(images)
    assert layouts == [True] and features.shape == (2, 3, encoder.out_dim) and features.is_contiguous()
    features.square().sum().backward()
    grads = [param.grad.clone() for param in encoder.parameters()]
    encoder.zero_grad()
    centred = images.reshape(-1, 6, 40, 40) - (0.5 if encoder_class is PixelEncoder else 0.0)
    reference = encoder.convs(centred.contiguous()).view(2, 3, -1)  # the stack on channel-first input
    reference.square().sum().backward()
    th.testing.assert_close(features, reference, rtol=1e-5, atol=1e-6)
    for grad, param in zip(grads, encoder.parameters(), strict=True):
        th.testing.assert_close(grad, param.grad, rtol=1e-4, atol=1e-6)


def test_seed_phase_burst_reports_progress(capsys):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", verbose=1, **small_kwargs(learning_starts=50))
    model.learn(55)
    out = capsys.readouterr().out
    assert "seed phase over at step 51; pretraining the world model with 50 updates (0/50 done)" in out
    for done in range(5, 51, 5):
        assert f"seed-phase updates {done}/50 (" in out


def test_seed_phase_burst_shows_in_the_progress_bar(monkeypatch):
    from tqdm.rich import tqdm_rich

    descriptions = []
    original = tqdm_rich.set_description_str
    monkeypatch.setattr(
        tqdm_rich,
        "set_description_str",
        lambda self, desc=None, refresh=True: descriptions.append(desc) or original(self, desc),
    )
    TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=20)).learn(25, progress_bar=True)
    assert descriptions[:2] == ["seed-phase updates 1/20", "seed-phase updates 2/20"]
    assert descriptions[-2:] == ["seed-phase updates 20/20", ""]


def test_interrupted_seed_phase_burst_is_resumed(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs(learning_starts=50))
    update = model._update
    calls = []

    def interrupted_update(batch):
        calls.append(1)
        if len(calls) == 21:
            raise KeyboardInterrupt
        return update(batch)

    model._update = interrupted_update
    with pytest.raises(KeyboardInterrupt):
        model.learn(60)
    assert model.seed_updates_completed == 20 and model._n_updates == 20
    del model._update
    model.save(tmp_path / "interrupted")
    loaded = TDMPC2.load(tmp_path / "interrupted", env=make_vec_env("Pendulum-v1"))
    assert loaded.seed_updates_completed == 20
    loaded.replay_buffer = model.replay_buffer
    sample_action = loaded._sample_action
    burst_done_when_acting = []

    def recorded_sample_action(*args, **kwargs):
        burst_done_when_acting.append(loaded.seed_updates_completed)
        return sample_action(*args, **kwargs)

    loaded._sample_action = recorded_sample_action
    loaded.learn(5, reset_num_timesteps=False)
    # the 30 missing updates of the burst come before the first action, then one update per step
    assert burst_done_when_acting == [50] * 5
    assert loaded.seed_updates_completed == 50 and loaded._n_updates == 55
    loaded.learn(5, reset_num_timesteps=False)
    assert loaded._n_updates == 60


def test_episodes_shorter_than_the_horizon_warn_once():
    env = gym.wrappers.TimeLimit(gym.make("Pendulum-v1").unwrapped, max_episode_steps=2)
    model = TDMPC2("MlpPolicy", env, **small_kwargs(learning_starts=10, gamma=0.9))
    with pytest.warns(UserWarning, match=r"horizon=3 .* at most 2 transition\(s\) long") as record:
        model.learn(40)
    assert sum("cannot train" in str(w.message) for w in record) == 1
    assert model._n_updates == 0


class MatrixActionEnv(gym.Env):
    """Box actions of shape (2, 2) (SB3's test_action_spaces uses the same)."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Box(np.full((2, 2), -1.0, np.float32), np.full((2, 2), 3.0, np.float32))

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        assert action.shape == (2, 2) and self.action_space.contains(action.astype(np.float32))
        self.steps += 1
        return self.observation_space.sample(), -float(np.abs(action - 1).sum()), False, self.steps >= 20, {}


def test_multidimensional_box_actions():
    model = TDMPC2("MlpPolicy", MatrixActionEnv(), **small_kwargs(learning_starts=30, gamma=0.9))
    model.learn(60)
    action, state = model.predict(np.zeros(3, np.float32), deterministic=True)
    assert action.shape == (2, 2) and state.shape == (1, 3, 4)
    assert model.replay_buffer.actions.shape[-1] == 4 and np.abs(model.replay_buffer.actions).max() <= 1


@pytest.mark.parametrize(
    "observation_space, features",
    [
        (gym.spaces.Discrete(4, start=1), 4),
        (gym.spaces.MultiDiscrete([4, 3]), 7),
        (gym.spaces.MultiBinary(8), 8),
        (gym.spaces.MultiBinary((3, 2)), 6),
    ],
)
def test_discrete_observation_spaces(observation_space, features):
    env = gym.make("Pendulum-v1")
    env = gym.wrappers.TransformObservation(env, lambda obs: observation_space.sample(), observation_space)
    model = TDMPC2("MlpPolicy", env, seed=0, **small_kwargs(learning_starts=40))
    model.learn(60)
    sample = observation_space.sample()
    action, _ = model.predict(sample, deterministic=True)
    assert action.shape == (1,)
    # one-hot inputs: the encoder sees as many features as SB3's preprocessing gives
    assert model.policy.world_model.encoder[0].body[0][0].in_features == features
    obs = model.policy.obs_to_tensor(sample)[0]
    assert model.policy.preprocess(obs).shape == (1, features)
    windows = model.replay_buffer.sample(5)
    assert model.policy.preprocess(windows.observations, leading_dims=2).shape == (4, 5, features)


def test_image_entries_and_their_scaling_follow_sb3_preprocessing():
    from sb3_tdmpc.common.policies import image_entries

    image = spaces.Box(0, 255, (3, 40, 40), np.uint8)
    mixed = spaces.Dict(
        {"image": image, "vector": spaces.Box(-1, 1, (3,)), "counts": spaces.Box(0, 10, (3, 40, 40), np.uint8)}
    )
    assert image_entries(mixed) == {"image": True, "vector": False, "counts": False}
    assert image_entries(image) == {"": True} and image_entries(spaces.Box(-1, 1, (3,))) == {"": False}
    policy = TDMPC2("CnnPolicy", ImageObsEnv(), **small_kwargs()).policy
    assert policy.image_entries == policy.scaled_images == {"": True}
    stored = th.tensor([0, 51, 255], dtype=th.uint8).view(3, 1, 1).expand(3, 40, 40)[None]
    th.testing.assert_close(policy.preprocess(stored), stored.float() / 255)
    kwargs = small_kwargs()
    kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], "normalize_images": False}
    unscaled = TDMPC2("CnnPolicy", ImageObsEnv(), **kwargs).policy
    assert unscaled.image_entries == {"": True} and unscaled.scaled_images == {"": False}
    th.testing.assert_close(unscaled.preprocess(stored), stored.float())


def test_image_scaling_returns_a_new_tensor_and_leaves_its_input_alone():
    from sb3_tdmpc.common.policies import preprocess_entry

    space = gym.spaces.Box(0, 255, (3, 40, 40), np.uint8)
    stored = th.randint(0, 256, (2, 3, 40, 40), dtype=th.uint8)
    th.testing.assert_close(preprocess_entry(stored, space, 1, True), stored.float() / 255, rtol=0, atol=0)
    given = th.full((1, 3, 40, 40), 51.0)  # float32 pixels given to predict: scaled in a copy, not in place
    assert th.equal(preprocess_entry(given, space, 1, True), th.full((1, 3, 40, 40), 0.2)) and th.all(given == 51.0)


def test_discrete_observations_one_hot():
    from sb3_tdmpc.tdmpc2.policies import preprocess_entry

    windows = th.tensor([[[1], [3]], [[2], [1]]])  # (H + 1, B, 1) as the buffer stores Discrete(3, start=1)
    one_hot = preprocess_entry(windows, gym.spaces.Discrete(3, start=1), 2, True)
    assert th.equal(one_hot, th.tensor([[[1.0, 0, 0], [0, 0, 1]], [[0, 1, 0], [1, 0, 0]]]))
    multi = preprocess_entry(th.tensor([[0, 2], [3, 1]]), gym.spaces.MultiDiscrete([4, 3]), 1, True)
    assert th.equal(multi, th.tensor([[1.0, 0, 0, 0, 0, 0, 1], [0, 0, 0, 1, 0, 1, 0]]))


@pytest.mark.parametrize(
    "env_id, gamma, rho", [("InvertedPendulum-v5", 0.99, 0.7), ("HalfCheetah-v5", 0.99, 0.7), ("Pendulum-v1", 0.975, 0.5)]
)
def test_auto_gamma_and_rho_follow_the_official_mujoco_settings(env_id, gamma, rho):
    model = TDMPC2("MlpPolicy", env_id, **small_kwargs())
    assert model.gamma == pytest.approx(gamma) and model.rho == rho
    assert model.policy.planner_config.discount == pytest.approx(gamma)
    explicit = TDMPC2("MlpPolicy", env_id, gamma=0.9, rho=0.6, **small_kwargs())
    assert explicit.gamma == 0.9 and explicit.rho == 0.6


def resident_mb() -> float:
    """This process's resident memory (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads the resident memory from /proc")
@pytest.mark.parametrize("algo, updates", [("tdmpc", 300), ("tdmpc2", 200)])
def test_memory_stays_flat_through_a_long_train_call(algo, updates):
    # The per-update metrics are summed in place: keeping each update's metric tensors alive until the end of the
    # call pinned the activation memory freed between updates (the default models at batch 64: about 0.5 MB (TD-MPC)
    # and 0.2 MB (TD-MPC2) more per update, which a burst of thousands of updates turns into gigabytes).
    model_class = TDMPC if algo == "tdmpc" else TDMPC2
    model = model_class("MlpPolicy", "Pendulum-v1", learning_starts=300, batch_size=64, seed=0)
    model.learn(300)  # the seed phase: random steps, no updates yet
    model.seed_updates_completed = model.learning_starts  # time plain updates, not the burst
    model.train(gradient_steps=50, batch_size=64)
    before = resident_mb()
    model.train(gradient_steps=updates, batch_size=64)
    assert model._n_updates == 50 + updates
    grown = resident_mb() - before
    assert grown < 25, f"resident memory grew by {grown:.0f} MB over {updates} updates"


@pytest.mark.parametrize("in_seed_burst", [True, False])
def test_ctrl_c_stops_train_between_updates(in_seed_burst):
    """
    A SIGINT that arrives in the middle of an update (between its world-model and policy steps) lets that update
    finish: KeyboardInterrupt comes after it, both optimizers have taken the same number of steps and the counters
    (seed-phase updates, updates) hold the updates done, so that a saved model resumes exactly.
    """
    import signal

    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=30))
    model.learn(30 if in_seed_burst else 40)  # the burst is due at the next train call, or done
    done_before = model._n_updates
    real_update_policy = model._update_policy_prior
    calls = []

    def update_policy_after_ctrl_c(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # after the world-model step of the third update
        return real_update_policy(*args, **kwargs)

    model._update_policy_prior = update_policy_after_ctrl_c
    with pytest.raises(KeyboardInterrupt):
        model.train(gradient_steps=10, batch_size=model.batch_size)
    assert len(calls) == 3 and model._n_updates == done_before + 3
    steps = [
        {float(state["step"]) for state in optimizer.state.values()}
        for optimizer in (model.policy.optimizer, model.policy.pi_optimizer)
    ]
    assert steps[0] == steps[1] == {float(model._n_updates)}
    if in_seed_burst:
        assert model.seed_updates_completed == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
