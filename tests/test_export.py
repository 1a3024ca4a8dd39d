"""Deploying the policy prior: make_actor, TorchScript and ONNX files, VecNormalize inside, the export command."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.layers import EnsembleLinear, Linear
from sb3_tdmpc.export import export_onnx, export_torchscript, main
from tests.conftest import DictObsEnv, ImageObsEnv, small_kwargs


def make_env() -> gym.Env:
    """Box observations (4,) and asymmetric Box actions [-1, 1] x [0, 2]."""
    return gym.wrappers.FlattenObservation(DictObsEnv())


def randomized(model: TDMPC2) -> TDMPC2:
    """Weights far from the initialisation, so that the prior's actions differ between observations."""
    th.manual_seed(0)
    for p in model.policy.world_model.parameters():
        p.data.normal_(0, 0.3)
    return model


@pytest.fixture(scope="module")
def model() -> TDMPC2:
    return randomized(TDMPC2("MlpPolicy", make_env(), gamma=0.99, **small_kwargs()))


def observations(batch_size: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 2, size=(batch_size, 4)).astype(np.float32)


def prior_predict(model: TDMPC2, obs) -> np.ndarray:
    """What the exported module must compute: predict's evaluation action without planning."""
    return model.policy.predict(obs, deterministic=True, mpc=False)[0]


def onnxruntime_session(path):
    onnxruntime = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    return onnxruntime.InferenceSession(str(path))


def test_actor_equals_predict_without_planning(model):
    actor = model.policy.make_actor()
    obs = observations(6)
    actions = actor(th.as_tensor(obs))
    assert actions.dtype == th.float32 and actions.device.type == "cpu" and actions.shape == (6, 2)
    np.testing.assert_allclose(actions.numpy(), prior_predict(model, obs), rtol=0, atol=1e-5)
    low, high = model.action_space.low, model.action_space.high
    assert np.all(actions.numpy() >= low) and np.all(actions.numpy() <= high)
    assert np.ptp(actions.numpy(), axis=0).min() > 0.01
    model.mpc = False
    try:
        np.testing.assert_allclose(actions.numpy(), model.predict(obs, deterministic=True)[0], rtol=0, atol=1e-5)
    finally:
        model.mpc = True
    # a copy: no gradients, and later changes of the model's weights leave it alone
    assert not any(p.requires_grad for p in actor.parameters())
    model_parameters = {p.data_ptr() for p in model.policy.parameters()}
    assert not model_parameters & {p.data_ptr() for p in actor.parameters()}


def test_torchscript_file_loads_back_and_matches(model, tmp_path):
    traced = export_torchscript(model, tmp_path / "actor.pt")
    loaded = th.jit.load(str(tmp_path / "actor.pt"))
    for batch_size in (1, 7):  # the traced batch dimension is dynamic
        obs = observations(batch_size, seed=batch_size)
        expected = prior_predict(model, obs)
        np.testing.assert_allclose(loaded(th.as_tensor(obs)).numpy(), expected, rtol=0, atol=1e-5)
        np.testing.assert_allclose(traced(th.as_tensor(obs)).numpy(), expected, rtol=0, atol=1e-5)
    # tracing make_actor() directly works too, from a batch of 1
    direct = th.jit.trace(model.policy.make_actor(), (th.as_tensor(observations(1)),))
    obs = observations(5, seed=20)
    np.testing.assert_allclose(direct(th.as_tensor(obs)).numpy(), prior_predict(model, obs), rtol=0, atol=1e-5)


def test_onnx_file_matches(model, tmp_path):
    pytest.importorskip("onnxscript")
    export_onnx(model, tmp_path / "actor.onnx")
    session = onnxruntime_session(tmp_path / "actor.onnx")
    assert [i.name for i in session.get_inputs()] == ["observation"]
    for batch_size in (1, 5):
        obs = observations(batch_size, seed=10 + batch_size)
        (action,) = session.run(None, {"observation": obs})
        np.testing.assert_allclose(action, prior_predict(model, obs), rtol=0, atol=1e-5)


def test_vec_normalize_statistics_inside_the_module(tmp_path):
    venv = VecNormalize(DummyVecEnv([make_env]), clip_obs=1.5)
    venv.reset()
    for _ in range(30):  # statistics away from mean 0 / var 1
        venv.step(np.array([venv.action_space.sample()]))
    venv.training = False
    model = randomized(TDMPC2("MlpPolicy", venv, gamma=0.99, **small_kwargs()))
    raw_obs = observations(8) * 3 + 1  # far enough out that clip_obs matters
    normalized = venv.normalize_obs(raw_obs)
    assert np.any(np.abs(normalized) == 1.5)
    expected = prior_predict(model, normalized)
    assert not np.allclose(expected, prior_predict(model, raw_obs), atol=1e-3)
    actor = model.policy.make_actor(vec_normalize=venv)
    np.testing.assert_allclose(actor(th.as_tensor(raw_obs)).numpy(), expected, rtol=0, atol=1e-5)
    export_torchscript(model, tmp_path / "actor.pt", vec_normalize=venv)
    loaded = th.jit.load(str(tmp_path / "actor.pt"))
    np.testing.assert_allclose(loaded(th.as_tensor(raw_obs)).numpy(), expected, rtol=0, atol=1e-5)
    # norm_obs=False: nothing to apply
    venv.norm_obs = False
    unnormalized = model.policy.make_actor(vec_normalize=venv)(th.as_tensor(raw_obs)).numpy()
    np.testing.assert_allclose(unnormalized, prior_predict(model, raw_obs), rtol=0, atol=1e-5)


def test_dict_observations(tmp_path):
    model = randomized(TDMPC2("MultiInputPolicy", DictObsEnv(), gamma=0.99, **small_kwargs()))
    rng = np.random.default_rng(3)
    obs = {key: rng.normal(0, 3, size=(4, 2)).astype(np.float32) for key in ("position", "goal")}
    expected = prior_predict(model, obs)
    # a VecNormalize of one of the keys: only that entry is normalised inside the module
    venv = VecNormalize(DummyVecEnv([DictObsEnv]), norm_obs_keys=["position"], clip_obs=1.0)
    venv.reset()
    for _ in range(30):
        venv.step(np.array([venv.action_space.sample()]))
    actor = model.policy.make_actor(vec_normalize=venv)
    assert list(actor.obs_normalizations) == ["position"]
    actions = actor({key: th.as_tensor(value) for key, value in obs.items()}).numpy()
    np.testing.assert_allclose(actions, prior_predict(model, venv.normalize_obs(obs)), rtol=0, atol=1e-5)
    assert not np.allclose(actions, expected, atol=1e-3)
    export_torchscript(model, tmp_path / "actor.pt")
    loaded = th.jit.load(str(tmp_path / "actor.pt"))
    np.testing.assert_allclose(loaded({k: th.as_tensor(v) for k, v in obs.items()}).numpy(), expected, rtol=0, atol=1e-5)
    pytest.importorskip("onnxscript")
    export_onnx(model, tmp_path / "actor.onnx")
    session = onnxruntime_session(tmp_path / "actor.onnx")
    assert sorted(i.name for i in session.get_inputs()) == ["goal", "position"]
    np.testing.assert_allclose(session.run(None, obs)[0], expected, rtol=0, atol=1e-5)


def test_image_observations(tmp_path):
    model = randomized(TDMPC2("CnnPolicy", ImageObsEnv(), gamma=0.99, **small_kwargs()))
    # channel-first uint8 images, as the policy's observation space (SB3's VecTransposeImage)
    obs = np.stack([model.observation_space.sample() for _ in range(3)])
    assert obs.shape == (3, 3, 40, 40) and obs.dtype == np.uint8
    export_torchscript(model, tmp_path / "actor.pt")
    loaded = th.jit.load(str(tmp_path / "actor.pt"))
    np.testing.assert_allclose(loaded(th.as_tensor(obs)).numpy(), prior_predict(model, obs), rtol=0, atol=1e-5)


def test_bfloat16_model_exports_a_float32_actor(model, tmp_path):
    obs = observations(5, seed=4)
    float32_actions = prior_predict(model, obs)
    model.policy.world_model.set_precision("bfloat16")  # emulated where the CPU lacks bfloat16: fine for a test
    try:
        bfloat16_actions = prior_predict(model, obs)
        actor = model.policy.make_actor()
        export_torchscript(model, tmp_path / "actor.pt")
        assert model.policy.precision == "bfloat16"  # the model itself is left as it was
    finally:
        model.policy.world_model.set_precision("float32")
    assert all(layer.matmul_dtype == th.float32 for layer in actor.modules() if isinstance(layer, Linear | EnsembleLinear))
    assert all(t.dtype == th.float32 for t in [*actor.parameters(), *actor.buffers()])
    assert not np.array_equal(bfloat16_actions, float32_actions)  # the model's products were rounded
    for module in (actor, th.jit.load(str(tmp_path / "actor.pt"))):
        actions = module(th.as_tensor(obs))
        assert actions.dtype == th.float32
        np.testing.assert_allclose(actions.numpy(), float32_actions, rtol=0, atol=1e-5)


@pytest.mark.parametrize("file_format", ["torchscript", "onnx"])
def test_export_command_on_a_zoo_run(tmp_path, monkeypatch, capsys, file_format):
    if file_format == "onnx":
        pytest.importorskip("onnxscript")
    run = tmp_path / "logs" / "tdmpc2" / "Pendulum-v1_1"
    (run / "Pendulum-v1").mkdir(parents=True)
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    venv.reset()
    for _ in range(20):
        venv.step(np.array([venv.action_space.sample()]))
    venv.save(str(run / "Pendulum-v1" / "vecnormalize.pkl"))
    model = randomized(TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs()))
    model.save(run / "Pendulum-v1")
    monkeypatch.chdir(tmp_path)
    main(["--env", "Pendulum-v1", "-f", "logs", "--format", file_format])
    output = run / ("Pendulum-v1_actor.pt" if file_format == "torchscript" else "Pendulum-v1_actor.onnx")
    assert f"to {output.relative_to(tmp_path)}" in capsys.readouterr().out
    with (run / "Pendulum-v1" / "vecnormalize.pkl").open("rb") as file:
        statistics = pickle.load(file)
    raw_obs = np.random.default_rng(5).normal(0, 3, size=(4, 3)).astype(np.float32)
    expected = prior_predict(model, statistics.normalize_obs(raw_obs))
    if file_format == "torchscript":
        actions = th.jit.load(str(output))(th.as_tensor(raw_obs)).numpy()
    else:
        actions = onnxruntime_session(output).run(None, {"observation": raw_obs})[0]
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-5)
