"""TDMPC's CnnPolicy: the official TD-MPC pixel encoder, and the random shift of every image of each update."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

import sb3_tdmpc.tdmpc.policies as policies_module
from sb3_tdmpc import TDMPC
from sb3_tdmpc.common.encoders import TDMPCPixelEncoder, channels_last, official_tdmpc_shift_pad
from sb3_tdmpc.common.layers import Conv2d, Linear
from sb3_tdmpc.tdmpc.policies import TDMPCCnnPolicy
from tests.conftest import small_tdmpc_kwargs
from tests.test_image_buffer import StackedImageEnv

PIXELS_84 = spaces.Box(0, 255, (9, 84, 84), np.uint8)
ACTIONS = spaces.Box(-1, 1, (2,), np.float32)


def cnn_policy(observation_space=PIXELS_84, **kwargs) -> TDMPCCnnPolicy:
    return TDMPCCnnPolicy(observation_space, ACTIONS, lambda _: 3e-4, **kwargs)


def test_encoder_is_the_official_four_conv_stack():
    encoder = cnn_policy().world_model.encoder
    layers = [(type(layer).__name__, tuple(getattr(layer, "weight", th.empty(0)).shape)) for layer in encoder.modules()]
    layers = [layer for layer in layers if layer[0] not in ("Sequential", "TDMPCPixelEncoder")]
    assert layers == [
        ("Conv2d", (32, 9, 7, 7)),
        ("ReLU", (0,)),
        ("Conv2d", (32, 32, 5, 5)),
        ("ReLU", (0,)),
        ("Conv2d", (32, 32, 3, 3)),
        ("ReLU", (0,)),
        ("Conv2d", (32, 32, 3, 3)),
        ("ReLU", (0,)),
        ("Flatten", (0,)),
        ("Linear", (50, 32 * 3 * 3)),  # 84 -> 39 -> 18 -> 8 -> 3 pixels, then to latent_dim
    ]
    convs = [layer for layer in encoder.modules() if isinstance(layer, Conv2d)]
    assert [conv.stride for conv in convs] == [(2, 2)] * 4
    # the official orthogonal init: ReLU gain for convolutions, zero biases
    weight = convs[1].weight.reshape(32, -1)
    gain = nn.init.calculate_gain("relu")
    th.testing.assert_close(weight @ weight.T, gain**2 * th.eye(32), atol=1e-4, rtol=1e-4)
    assert all(float(conv.bias.detach().abs().max()) == 0 for conv in convs)
    assert isinstance(encoder[1], Linear)


def test_images_are_scaled_to_unit_range_not_centred_and_not_shifted_by_the_encoder():
    policy = cnn_policy().train()
    images = th.randint(0, 256, (2, 9, 84, 84), dtype=th.uint8)
    features = policy.world_model.encoder[0](policy.preprocess(images))
    expected = policy.world_model.encoder[0].convs(channels_last(images.float() / 255))
    assert th.equal(features, expected)  # no -0.5 (TD-MPC2's), no random shift inside the encoder (train mode)


def test_update_shifts_each_image_once_for_both_encoders(monkeypatch):
    """One random shift per image of the windows (pad int(84 / 21) = 4); the online and the target encoder get the
    same shifted next observations, as the official update passes one augmented next_obs to both."""
    assert official_tdmpc_shift_pad(PIXELS_84) == 4 and official_tdmpc_shift_pad(spaces.Box(0, 255, (9, 64, 64))) == 3
    kwargs = small_tdmpc_kwargs(learning_starts=20, batch_size=4, buffer_size=200)
    model = TDMPC("CnnPolicy", StackedImageEnv(), seed=0, **kwargs)
    assert model.policy.shift_pad is None and isinstance(model.policy.world_model.encoder[0], TDMPCPixelEncoder)
    shifts = []
    real_random_shift = policies_module.random_shift

    def recording_shift(images, pad, generator=None):
        shifts.append((images.shape, pad))
        return real_random_shift(images, pad, generator)

    monkeypatch.setattr(policies_module, "random_shift", recording_shift)
    encoded = {"online": [], "target": []}
    for name, world_model in (("online", model.policy.world_model), ("target", model.policy.target_world_model)):
        real_encode = world_model.encode

        def recording_encode(obs, real_encode=real_encode, name=name):
            encoded[name].append(obs)
            return real_encode(obs)

        monkeypatch.setattr(world_model, "encode", recording_encode)
    model.learn(25)
    n_updates = model._n_updates
    assert n_updates > 0 and len(shifts) == n_updates
    # the (H + 1) * B images of the windows, each shifted once, by at most int(40 / 21) = 1 pixel at 40x40
    assert {shape for shape, _ in shifts} == {(6 * 4, 9, 40, 40)} and {pad for _, pad in shifts} == {1}
    online_next = [obs for obs in encoded["online"] if obs.dim() == 5]  # next observations (H, B, C, H, W)
    assert len(encoded["target"]) == n_updates
    for target_next, online in zip(encoded["target"], online_next, strict=True):
        assert th.equal(target_next, online)


def test_shift_pad_setting_and_save_load(tmp_path):
    images = th.rand(4, 2, 9, 84, 84)
    assert th.equal(cnn_policy(shift_pad=0).augment(images), images)
    shifted = cnn_policy(shift_pad=2).augment(images)
    assert shifted.shape == images.shape and not th.equal(shifted, images)
    model = TDMPC(
        "CnnPolicy",
        StackedImageEnv(),
        seed=0,
        **small_tdmpc_kwargs(
            learning_starts=20,
            batch_size=4,
            buffer_size=200,
            policy_kwargs=dict(latent_dim=16, mlp_dim=32, num_channels=4, shift_pad=2),
        ),
    )
    model.learn(25)
    obs = StackedImageEnv().reset(seed=1)[0]
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "tdmpc_pixels")
    loaded = TDMPC.load(tmp_path / "tdmpc_pixels")
    assert loaded.policy.shift_pad == 2 and loaded.policy.num_channels == 4
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)


def test_small_images_are_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"at least 39x39 pixels.*render_size=84"):
        cnn_policy(spaces.Box(0, 255, (9, 32, 32), np.uint8))
