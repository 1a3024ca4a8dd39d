"""The precision setting: which device gets bfloat16, the bfloat16 path pinned against float32, what stays float32."""

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.logger import configure
from torch import nn

import sb3_tdmpc.common.precision as precision_module
from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.distributional import two_hot_inv
from sb3_tdmpc.common.encoders import PixelEncoder
from sb3_tdmpc.common.layers import Conv2d, EnsembleLinear, Linear, linear_on_cat, set_matmul_dtype
from sb3_tdmpc.common.planner import estimate_value
from sb3_tdmpc.common.precision import cast_weight, resolve_precision, reuse_weight_casts
from tests.conftest import small_kwargs


@pytest.fixture
def native(monkeypatch):
    """Pretend the CPU multiplies bfloat16 natively (the math does not depend on it, only the speed)."""
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: True)


def test_resolve_precision(monkeypatch):
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: True)
    assert resolve_precision("auto", "cpu") == "bfloat16"
    assert resolve_precision("bfloat16", "cpu") == "bfloat16"
    assert resolve_precision("float32", "cpu") == "float32"
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: False)
    assert resolve_precision("auto", "cpu") == "float32"
    with pytest.raises(ValueError, match=r"natively.*precision='float32'"):
        resolve_precision("bfloat16", "cpu")
    with pytest.raises(ValueError, match="choose one of"):
        resolve_precision("float16", "cpu")


def test_native_bfloat16_follows_the_cpu_flags(monkeypatch):
    monkeypatch.setattr(th.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(th.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert not precision_module.native_bfloat16("cpu")
    monkeypatch.setattr(th.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert precision_module.native_bfloat16("cpu")


def test_bfloat16_refused_without_native_support(monkeypatch):
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: False)
    with pytest.raises(ValueError, match="float32"):
        TDMPC2("MlpPolicy", "Pendulum-v1", precision="bfloat16", **small_kwargs())
    assert TDMPC2("MlpPolicy", "Pendulum-v1", precision="auto", **small_kwargs()).policy.precision == "float32"


def test_linear_layers_round_only_the_product_inputs():
    th.manual_seed(0)
    x, z, a = th.randn(64, 12), th.randn(8, 1, 9), th.randn(8, 5, 3)
    linear = Linear(12, 7)
    cat_linear = Linear(12, 7)
    ensemble = EnsembleLinear(3, 12, 7)
    set_matmul_dtype(nn.ModuleList([linear, cat_linear, ensemble]), th.bfloat16)

    def rounded(t: th.Tensor) -> th.Tensor:
        return t.bfloat16().double()

    # bfloat16 inputs, float32 accumulation, one rounding of the product, then the float32 bias
    expected = (rounded(x) @ rounded(linear.weight).T).bfloat16().double() + linear.bias.double()
    out = linear(x)
    assert out.dtype == th.float32
    th.testing.assert_close(out.double(), expected, rtol=1e-6, atol=1e-6)
    # the split first layer (one latent shared by several actions) is the same product
    full = F.linear(th.cat([z.expand(8, 5, 9), a], -1), cat_linear.weight, cat_linear.bias)
    th.testing.assert_close(linear_on_cat(cat_linear, z, a), full, rtol=0.02, atol=0.02)
    members = th.tensor([0, 2])
    expected_members = th.stack(
        [(rounded(x) @ rounded(ensemble.weight[m])).bfloat16().double() + ensemble.bias[m].double() for m in (0, 2)]
    )
    th.testing.assert_close(ensemble(x, members).double(), expected_members, rtol=1e-6, atol=1e-6)
    zx, ax = x[:, :9], x[:, 9:]
    th.testing.assert_close(ensemble((zx, ax)), ensemble(x), rtol=0.02, atol=0.02)


def test_float32_layers_are_unchanged():
    th.manual_seed(0)
    x = th.randn(16, 12)
    linear = Linear(12, 7)
    assert th.equal(linear(x), F.linear(x, linear.weight, linear.bias))
    conv = Conv2d(3, 4, 3)
    images = th.randn(2, 3, 8, 8)
    assert th.equal(conv(images), F.conv2d(images, conv.weight, conv.bias))
    conv.matmul_dtype = th.bfloat16
    th.testing.assert_close(conv(images), F.conv2d(images, conv.weight, conv.bias), rtol=0.02, atol=0.05)


@pytest.fixture(scope="module")
def trained_model() -> TDMPC2:
    """A small model after a few hundred updates (non-zero reward and Q heads)."""
    model = TDMPC2(
        "MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs(policy_kwargs=dict(model_size=1, latent_dim=64, mlp_dim=64))
    )
    model.learn(150)
    return model


def _outputs(model: TDMPC2, obs: th.Tensor, actions: th.Tensor) -> dict[str, th.Tensor]:
    wm = model.policy.world_model
    with th.no_grad():
        z = wm.encode(obs)
        return {
            "z": z,
            "next_z": wm.next(z, actions),
            "reward": two_hot_inv(wm.reward(z, actions), wm.bins),
            "q_logits": wm.Q(z, actions, "all"),
            "pi_mean": wm.pi(z).mean,
        }


def test_bfloat16_world_model_close_to_float32(trained_model):
    th.manual_seed(0)
    obs, actions = th.randn(256, 3), th.rand(256, 1) * 2 - 1
    wm = trained_model.policy.world_model
    reference = _outputs(trained_model, obs, actions)
    wm.set_precision("bfloat16")
    try:
        low = _outputs(trained_model, obs, actions)
    finally:
        wm.set_precision("float32")
    for name, value in reference.items():
        assert low[name].dtype == th.float32, name
        error = (low[name] - value).abs()
        scale = value.abs().mean()
        # bfloat16 rounding gives ~0.1-0.3% mean error here; a wrong weight, bias or split gives tens of percent
        assert error.mean() < 0.01 * scale, (name, error.mean().item(), scale.item())
        assert error.max() < 0.1 * value.abs().max(), (name, error.max().item())
    # float32 again: bit for bit the original outputs
    for name, value in _outputs(trained_model, obs, actions).items():
        assert th.equal(value, reference[name]), name


def test_bfloat16_value_estimates_close_to_float32(trained_model):
    th.manual_seed(1)
    wm = trained_model.policy.world_model
    z = wm.encode(th.randn(64, 3)).detach()
    sequences = th.rand(3, 64, 1) * 2 - 1
    config = trained_model.policy.planner_config
    generator = th.Generator().manual_seed(0)
    with th.no_grad():
        reference = estimate_value(wm, z, sequences, config, generator.manual_seed(0))
        wm.set_precision("bfloat16")
        try:
            low = estimate_value(wm, z, sequences, config, generator.manual_seed(0))
        finally:
            wm.set_precision("float32")
    assert low.dtype == th.float32
    assert (low - reference).abs().mean() < 0.01 * reference.abs().mean()


def _gradients(model: TDMPC2, obs: th.Tensor, actions: th.Tensor) -> list[th.Tensor]:
    """The world model's parameter gradients of a loss on the latent, reward and Q heads."""
    wm = model.policy.world_model
    wm.zero_grad(set_to_none=True)
    z = wm.encode(obs)
    loss = F.mse_loss(wm.next(z, actions), z.detach().flip(0)) + wm.reward(z, actions).logsumexp(-1).mean()
    loss = loss + wm.Q(z, actions, "all").logsumexp(-1).mean()
    loss.backward()
    return [p.grad.detach().clone() for p in wm.world_model_parameters() if p.grad is not None]


def test_bfloat16_gradients_close_to_float32(trained_model):
    th.manual_seed(2)
    wm = trained_model.policy.world_model
    obs, actions = th.randn(128, 3), th.rand(128, 1) * 2 - 1
    reference = _gradients(trained_model, obs, actions)
    wm.set_precision("bfloat16")
    try:
        low = _gradients(trained_model, obs, actions)
    finally:
        wm.set_precision("float32")
    assert len(low) == len(reference)
    for r, g in zip(reference, low, strict=True):
        assert g.dtype == th.float32  # the master weights get float32 gradients
        if r.norm() > 1e-6:
            cosine = F.cosine_similarity(r.flatten(), g.flatten(), dim=0)
            assert cosine > 0.98, cosine.item()


def test_bfloat16_learn_predict_save_load(native, tmp_path):
    short_episodes = gym.wrappers.TimeLimit(gym.make("Pendulum-v1").unwrapped, max_episode_steps=60)
    model = TDMPC2("MlpPolicy", short_episodes, precision="bfloat16", seed=0, **small_kwargs())
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    model.learn(70, log_interval=1)  # one dump, after the first (60-step) episode
    assert model.policy.precision == "bfloat16"
    assert all(p.dtype == th.float32 for p in model.policy.parameters())
    for optimizer in (model.policy.optimizer, model.policy.pi_optimizer):
        for state in optimizer.state.values():
            assert state["exp_avg"].dtype == state["exp_avg_sq"].dtype == th.float32
    progress = pd.read_csv(tmp_path / "log" / "progress.csv")
    assert list(progress["train/precision"]) == ["bfloat16"]
    assert np.isfinite(progress["train/total_loss"]).all()
    actions, state = model.predict(np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32), deterministic=True)
    assert actions.dtype == np.float32 and state.dtype == np.float32
    assert np.all(np.abs(actions) <= 2.0)  # Pendulum's bounds
    model.save(tmp_path / "bf16")
    assert TDMPC2.load(tmp_path / "bf16").policy.precision == "bfloat16"
    assert TDMPC2.load(tmp_path / "bf16", precision="float32").policy.precision == "float32"
    model.set_precision("float32")
    assert model.policy.precision == "float32" and model.precision == "float32"
    model.policy.world_model.set_precision("bfloat16")
    model.policy.save(tmp_path / "policy")
    assert type(model.policy).load(tmp_path / "policy").precision == "bfloat16"


def test_auto_precision_is_resolved_again_on_load(native, tmp_path, monkeypatch):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", precision="auto", **small_kwargs())
    assert model.policy.precision == "bfloat16"
    model.save(tmp_path / "auto")
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: False)
    loaded = TDMPC2.load(tmp_path / "auto")
    assert loaded.precision == "auto" and loaded.policy.precision == "float32"


def test_weight_casts_reused_only_inside_the_block():
    weight = nn.Parameter(th.randn(4, 4))
    with th.no_grad():
        assert cast_weight(weight, th.bfloat16) is not cast_weight(weight, th.bfloat16)
        with reuse_weight_casts():
            first = cast_weight(weight, th.bfloat16)
            assert cast_weight(weight, th.bfloat16) is first
            assert cast_weight(weight.detach(), th.bfloat16) is first  # same storage and layout
            assert cast_weight(weight[:2], th.bfloat16) is not first
        weight.mul_(2)
        with reuse_weight_casts():
            th.testing.assert_close(cast_weight(weight, th.bfloat16).float(), weight.bfloat16().float())
    assert cast_weight(weight, th.float32) is weight
    # a cast that autograd must see is never cached
    with reuse_weight_casts():
        cast = cast_weight(weight, th.bfloat16)
        assert cast.requires_grad and cast is not cast_weight(weight, th.bfloat16)
        cast.float().sum().backward()
    assert weight.grad is not None and weight.grad.dtype == th.float32


def test_plans_see_the_weights_of_the_last_update(native):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", precision="bfloat16", seed=0, **small_kwargs())
    model.learn(100)
    obs = np.zeros((1, 3), np.float32)
    before, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(before, model.predict(obs, deterministic=True)[0])
    with th.no_grad():
        for p in model.policy.world_model.parameters():
            p.add_(th.randn_like(p) * 0.5)
    assert not np.array_equal(before, model.predict(obs, deterministic=True)[0])


def test_pixel_encoder_in_bfloat16():
    from gymnasium import spaces

    th.manual_seed(0)
    encoder = PixelEncoder(spaces.Box(0, 255, (3, 40, 40), np.uint8), num_channels=8).eval()
    images = th.rand(2, 3, 40, 40)
    reference = encoder(images)
    set_matmul_dtype(encoder, th.bfloat16)
    low = encoder(images)
    assert low.dtype == th.float32
    assert (low - reference).abs().mean() < 0.01 * reference.abs().mean()


def test_simulated_bfloat16_layers_round_as_the_bfloat16_kernels():
    th.manual_seed(3)
    x = th.randn(128, 96, requires_grad=True)
    z, a = th.randn(8, 1, 90), th.randn(8, 5, 6)
    layers = nn.ModuleList([Linear(96, 64), EnsembleLinear(3, 96, 64), Conv2d(3, 8, 3), Linear(96, 64)])
    images = th.randn(2, 3, 12, 12)

    def run(dtype: th.dtype, simulated: bool) -> list[th.Tensor]:
        set_matmul_dtype(layers, dtype, simulated)
        layers.zero_grad(set_to_none=True)
        x.grad = None
        linear, ensemble, conv, cat_linear = layers
        outputs = [linear(x), ensemble(x), conv(images), ensemble((x[:, :90], x[:, 90:])), linear_on_cat(cat_linear, z, a)]
        sum(out.sin().sum() for out in outputs).backward()
        named = [("outputs", out.detach()) for out in outputs] + [("x.grad", x.grad)]
        return named + [(f"{name}.grad", p.grad) for name, p in layers.named_parameters()]

    real, simulated, single = run(th.bfloat16, False), run(th.bfloat16, True), run(th.float32, False)
    assert not any(layer.simulated for layer in layers)  # float32 switched the simulation off again
    for (name, r), (_, s), (_, f) in zip(real, simulated, single, strict=True):
        assert s.dtype == th.float32, name
        # the same rounded numbers: only a sum that lands next to a rounding boundary (float32 sums in another
        # order) differs, by an ulp; without the rounding of the members' input gradients, 53 % of x.grad differed.
        # PyTorch's bfloat16 convolution on a CPU without bfloat16 units rounds partial sums of its weight gradient
        # (26 % of them an ulp off a float32 sum rounded once), so that gradient is only held to the ulp.
        assert (r != s).float().mean() < (0.5 if name == "2.weight.grad" else 0.01), name
        assert (r - s).abs().max() <= 2 * th.finfo(th.bfloat16).eps * r.abs().max(), name
        # float32 differs from both almost everywhere: a simulation that forgot a rounding fails here
        assert (s != f).float().mean() > 0.5, name


def test_simulated_bfloat16_world_model_matches_bfloat16(trained_model):
    th.manual_seed(4)
    obs, actions = th.randn(256, 3), th.rand(256, 1) * 2 - 1
    wm = trained_model.policy.world_model
    outputs, gradients = {}, {}
    try:
        for precision in ("float32", "bfloat16", "bfloat16-simulated"):
            wm.set_precision(precision)
            outputs[precision] = _outputs(trained_model, obs, actions)
            gradients[precision] = _gradients(trained_model, obs, actions)
    finally:
        wm.set_precision("float32")
    for name, reference in outputs["float32"].items():
        real, simulated = outputs["bfloat16"][name], outputs["bfloat16-simulated"][name]
        # a few rounding boundaries apart (measured: <= 6e-4 of bfloat16's distance to float32)
        assert (simulated - real).abs().mean() <= 0.01 * (real - reference).abs().mean(), name
    distances = [
        ((s - r).norm() / (r - f).norm()).item()
        for f, r, s in zip(gradients["float32"], gradients["bfloat16"], gradients["bfloat16-simulated"], strict=True)
        if f.norm() > 1e-6
    ]
    # measured: median 0.005, largest 0.1 of bfloat16's distance to float32 (a missing rounding gives ~1)
    assert distances and np.median(distances) < 0.03 and max(distances) < 0.3, distances


def test_simulated_bfloat16_is_allowed_everywhere_and_saved(monkeypatch, tmp_path):
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: False)
    assert resolve_precision("bfloat16-simulated", "cpu") == "bfloat16-simulated"
    with pytest.raises(ValueError, match="bfloat16-simulated"):
        resolve_precision("bfloat16", "cpu")  # the error names the way to measure bfloat16 here
    model = TDMPC2("MlpPolicy", "Pendulum-v1", precision="bfloat16-simulated", seed=0, **small_kwargs())
    model.learn(60)
    layers = [m for m in model.policy.world_model.modules() if isinstance(m, Linear | EnsembleLinear)]
    assert layers and all(m.matmul_dtype == th.bfloat16 and m.simulated for m in layers)
    actions, _ = model.predict(np.zeros((2, 3), np.float32), deterministic=True)
    assert actions.dtype == np.float32 and np.all(np.abs(actions) <= 2.0)
    model.save(tmp_path / "simulated")
    loaded = TDMPC2.load(tmp_path / "simulated")
    assert loaded.precision == loaded.policy.precision == "bfloat16-simulated"
    loaded.set_precision("float32")
    assert not any(m.simulated for m in loaded.policy.world_model.modules() if isinstance(m, Linear | EnsembleLinear))
