"""TDMPC2's CnnPolicy: the official TD-MPC2 pixel encoder, SimNorm of its conv features as the latent."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.layers import Conv2d, Linear, SimNorm, simnorm
from sb3_tdmpc.tdmpc2.policies import TDMPC2CnnPolicy
from tests.conftest import ImageObsEnv, small_kwargs

PIXELS_64 = spaces.Box(0, 255, (9, 64, 64), np.uint8)
ACTIONS = spaces.Box(-1, 1, (2,), np.float32)


def cnn_policy(observation_space: spaces.Box = PIXELS_64, **kwargs) -> TDMPC2CnnPolicy:
    return TDMPC2CnnPolicy(observation_space, ACTIONS, lambda _: 3e-4, **kwargs)


def test_latent_of_64x64_images_is_the_simnorm_of_the_official_conv_features():
    """As the official ``conv(..., act=SimNorm)``: 4 convolutions to 32 x 4 x 4 = 512 features, no layer after them."""
    policy = cnn_policy().eval()
    encoder = policy.world_model.encoder
    assert isinstance(encoder[1], SimNorm) and policy.latent_dim == 512
    layers = [(type(layer).__name__, tuple(layer.weight.shape)) for layer in encoder.modules() if hasattr(layer, "weight")]
    assert layers == [
        ("Conv2d", (32, 9, 7, 7)),
        ("Conv2d", (32, 32, 5, 5)),
        ("Conv2d", (32, 32, 3, 3)),
        ("Conv2d", (32, 32, 3, 3)),
    ]
    images = th.randint(0, 256, (3, 9, 64, 64), dtype=th.uint8)
    with th.no_grad():
        features = encoder[0](policy.preprocess(images))
        latent = policy.world_model.encode(policy.preprocess(images))
    assert features.shape == (3, 512)
    th.testing.assert_close(latent, simnorm(features, 8), rtol=0, atol=0)
    # the encoder's parameters (at enc_lr_scale) are the convolutions' alone
    assert sum(p.numel() for p in encoder.parameters()) == sum(
        p.numel() for m in encoder.modules() if isinstance(m, Conv2d) for p in m.parameters()
    )


@pytest.mark.parametrize(
    "observation_space, kwargs, features",
    [
        (PIXELS_64, dict(model_size=1), 512),  # latent_dim 128
        (spaces.Box(0, 255, (9, 84, 84), np.uint8), {}, 32 * 6 * 6),  # 84 -> 39 -> 18 -> 8 -> 6
        (PIXELS_64, dict(encoder_projection=True), 512),
    ],
)
def test_a_normed_linear_layer_projects_features_of_another_size_or_when_asked(observation_space, kwargs, features):
    policy = cnn_policy(observation_space, **kwargs)
    block = policy.world_model.encoder[1][0]
    assert [type(layer) for layer in block] == [Linear, th.nn.LayerNorm, SimNorm]
    assert (block[0].in_features, block[0].out_features) == (features, policy.latent_dim)


def test_no_projection_of_features_of_another_size_is_refused():
    with pytest.raises(ValueError, match=r"encoder_projection=False needs encoder features of latent_dim=512, got 1152"):
        cnn_policy(spaces.Box(0, 255, (9, 84, 84), np.uint8), encoder_projection=False)


def test_a_model_saved_with_the_projection_loads_only_with_it(tmp_path):
    """40x40 images through 8 channels give 8 x 1 x 1 features: the size of an 8-dim latent, so no layer by default."""
    architecture = dict(model_size=1, latent_dim=8, mlp_dim=32, num_q=2, num_channels=8)
    kwargs = small_kwargs(learning_starts=30, policy_kwargs=dict(architecture, encoder_projection=True))
    model = TDMPC2("CnnPolicy", ImageObsEnv(), seed=0, **kwargs).learn(40)
    model.save(tmp_path / "projected")
    default = TDMPC2("CnnPolicy", ImageObsEnv(), policy_kwargs=architecture)
    assert isinstance(default.policy.world_model.encoder[1], SimNorm)
    with pytest.raises(RuntimeError, match=r"has a normed linear layer .*custom_objects=\{'policy_kwargs'"):
        TDMPC2.load(tmp_path / "projected", custom_objects={"policy_kwargs": architecture})
    obs = model.observation_space.sample()[None]
    projected = {"policy_kwargs": dict(architecture, encoder_projection=True)}
    loaded = TDMPC2.load(tmp_path / "projected", custom_objects=projected)
    expected = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-6)
