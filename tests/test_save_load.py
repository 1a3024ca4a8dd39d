"""Save/load round trips, as in SB3's tests/test_save_load.py."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_tdmpc import TDMPC2
from tests.conftest import small_kwargs


@pytest.fixture
def trained(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=3, policy_constraint=True, **small_kwargs())
    model.learn(80)
    # a Q scale away from its initial value (early Q ranges are below the clamp of 1)
    model.policy.world_model.q_scale.fill_(2.5)
    path = tmp_path / "tdmpc2_pendulum.zip"
    model.save(path)
    return model, path


def test_same_deterministic_actions_after_load(trained):
    model, path = trained
    loaded = TDMPC2.load(path)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    state = np.random.default_rng(1).uniform(-1, 1, size=(5, 3, 1)).astype(np.float32)
    actions, next_state = model.predict(obs, state=state, deterministic=True)
    loaded_actions, loaded_next_state = loaded.predict(obs, state=state, deterministic=True)
    np.testing.assert_allclose(actions, loaded_actions, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(next_state, loaded_next_state, rtol=1e-6, atol=1e-6)


def test_everything_that_matters_is_restored(trained):
    model, path = trained
    loaded = TDMPC2.load(path)
    for (name, p), q in zip(model.policy.state_dict().items(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(p, q), name
    assert loaded.policy.world_model.q_scale.item() == model.policy.world_model.q_scale.item() == 2.5
    for optimizer in ("optimizer", "pi_optimizer"):
        original = getattr(model.policy, optimizer).state_dict()
        restored = getattr(loaded.policy, optimizer).state_dict()
        assert [g["lr_scale"] for g in original["param_groups"]] == [g["lr_scale"] for g in restored["param_groups"]]
        for key, state in original["state"].items():
            assert th.equal(state["exp_avg"], restored["state"][key]["exp_avg"])
    assert loaded.gamma == model.gamma and loaded.learning_starts == model.learning_starts
    assert loaded.policy_constraint and loaded.seed_updates_completed == model.learning_starts
    assert loaded.policy.planner_config == model.policy.planner_config
    assert loaded._n_updates == model._n_updates


def test_learning_continues_after_load(trained):
    model, path = trained
    loaded = TDMPC2.load(path, env=make_vec_env("Pendulum-v1", n_envs=1))
    before = [p.detach().clone() for p in loaded.policy.world_model.parameters()]
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 60
    # no second seed burst: one update per step, the replay buffer starts empty -> skipped until a window exists
    assert loaded._n_updates - model._n_updates <= 60
    assert any(not th.equal(b, p) for b, p in zip(before, loaded.policy.world_model.parameters(), strict=True))


def test_replay_buffer_round_trip(trained, tmp_path):
    model, _ = trained
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    fresh = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(learning_starts=0))
    fresh.load_replay_buffer(path)
    assert fresh.replay_buffer.pos == model.replay_buffer.pos
    np.testing.assert_array_equal(fresh.replay_buffer.observations, model.replay_buffer.observations)
    np.testing.assert_array_equal(fresh.replay_buffer.planner_means, model.replay_buffer.planner_means)
    np.random.seed(0)
    a = model.replay_buffer.sample(16)
    np.random.seed(0)
    b = fresh.replay_buffer.sample(16)
    assert th.equal(a.observations, b.observations) and th.equal(a.planner_stds, b.planner_stds)
    fresh.learn(20)
    assert fresh._n_updates > 0


def test_set_env(trained):
    model, path = trained
    loaded = TDMPC2.load(path)
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=5)
    loaded.set_env(env)
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.get_env() is env and loaded.num_timesteps == model.num_timesteps + 20


def test_policy_save_load(trained, tmp_path):
    model, _ = trained
    model.policy.save(tmp_path / "policy.pt")
    policy = type(model.policy).load(tmp_path / "policy.pt")
    obs = np.zeros((2, 3), np.float32)
    policy.planner_config = model.policy.planner_config
    np.testing.assert_allclose(
        policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0], atol=1e-6
    )


def test_load_applies_the_overrides_of_auto_settings(trained):
    _, path = trained
    loaded = TDMPC2.load(path, gamma=0.9, rho=0.6, learning_starts=7, episodic=False, iterations=3, precision="auto")
    assert (loaded.gamma, loaded.rho, loaded.learning_starts, loaded.episodic, loaded.iterations) == (0.9, 0.6, 7, False, 3)
    assert loaded.policy.planner_config.discount == 0.9 and loaded.policy.planner_config.iterations == 3
    # episodic changes the networks (a termination head): a clear error instead of a state-dict dump alone
    with pytest.raises(RuntimeError, match=r"do not fit this model's networks.*termination head: True"):
        TDMPC2.load(path, episodic=True)
    # and they are resolved again from the env when set back to "auto"
    again = TDMPC2.load(path, env=make_vec_env("Pendulum-v1"), gamma="auto", rho="auto")
    assert again.gamma == pytest.approx(0.975) and again.rho == 0.5


def test_load_with_the_policy_kwargs_it_was_built_with(trained):
    model, path = trained
    loaded = TDMPC2.load(path, policy_kwargs=dict(model.policy_kwargs))
    assert loaded.policy_kwargs == model.policy_kwargs
    assert "episodic" not in loaded.policy_kwargs and "precision" not in loaded.policy_kwargs
    with pytest.raises(ValueError, match="policy kwargs"):
        TDMPC2.load(path, policy_kwargs=dict(model.policy_kwargs, mlp_dim=64))


def test_policy_save_load_keeps_the_planner(trained, tmp_path):
    model, _ = trained
    model.policy.save(tmp_path / "policy.pth")
    loaded = type(model.policy).load(tmp_path / "policy.pth")
    assert loaded.planner_config == model.policy.planner_config
    assert loaded.planner_config.num_samples == 16 and loaded.planner_config.discount == pytest.approx(0.975)
    obs = np.random.default_rng(0).normal(size=(3, 3)).astype(np.float32)
    np.testing.assert_allclose(model.policy.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
