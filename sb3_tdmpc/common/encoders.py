"""Observation encoders: the part of the world models' encoder that depends on the observation space."""

from collections.abc import Callable

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space
from torch import nn

from sb3_tdmpc.common.layers import Conv2d, normed_linear

# The smallest height and width that the conv stacks of both algorithms map to at least one feature.
MIN_IMAGE_SIZE = 39


class FlattenDict(nn.Module):
    """
    Concatenate the flattened entries of a dict observation, in sorted key order.

    :param keys: observation keys
    """

    def __init__(self, keys: list[str]):
        super().__init__()
        self.keys = sorted(keys)

    def forward(self, obs: dict[str, th.Tensor], leading_dims: int) -> th.Tensor:
        return th.cat([obs[key].reshape(*obs[key].shape[:leading_dims], -1) for key in self.keys], dim=-1)


class StateEncoder(nn.Module):
    """
    The state encoder body: ``max(num_enc_layers - 1, 1)`` blocks of ``enc_dim`` on the flat observation (dict
    observations are flattened and concatenated); TD-MPC2's normed ``Linear -> LayerNorm -> Mish`` blocks by default.
    The world model adds the output layer (TD-MPC2: a SimNorm block; TD-MPC: a linear layer).

    :param observation_space: a Box of vectors (or Discrete, MultiDiscrete, MultiBinary), or a Dict of them
    :param enc_dim: hidden width
    :param num_enc_layers: encoder depth including the output layer
    :param block: builds one hidden block from its input and output widths
    """

    def __init__(
        self,
        observation_space: spaces.Box | spaces.Dict,
        enc_dim: int,
        num_enc_layers: int,
        block: Callable[[int, int], nn.Module] = normed_linear,
    ):
        super().__init__()
        entries = dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else {"": observation_space}
        self.flatten_dict: FlattenDict | None = (
            FlattenDict(list(entries)) if isinstance(observation_space, spaces.Dict) else None
        )
        # Dimensions of one preprocessed observation: Box keeps its shape, one-hot encodings are vectors.
        self.obs_ndim = {key: len(space.shape) if isinstance(space, spaces.Box) else 1 for key, space in entries.items()}
        in_dim = sum(get_flattened_obs_dim(space) for space in entries.values())
        dims = [in_dim] + [enc_dim] * max(num_enc_layers - 1, 1)
        self.body = nn.Sequential(*[block(dims[i], dims[i + 1]) for i in range(len(dims) - 1)])
        self.out_dim = enc_dim

    def forward(self, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        if self.flatten_dict is not None:
            assert isinstance(obs, dict)
            key = self.flatten_dict.keys[0]
            leading_dims = obs[key].dim() - self.obs_ndim[key]
            x = self.flatten_dict(obs, leading_dims)
        else:
            assert isinstance(obs, th.Tensor)
            x = obs.flatten(start_dim=obs.dim() - self.obs_ndim[""]) if self.obs_ndim[""] != 1 else obs
        return self.body(x)


def channels_last(images: th.Tensor) -> th.Tensor:
    """
    :param images: (N, C, H, W) float images
    :return: the same images stored channels-last (NHWC in memory, same shape and values), the layout on which the
        conv stacks run fastest on CPUs (``mkldnn`` kernels; ``benchmarks/conv_layout.py`` times both layouts)
    """
    return images.contiguous(memory_format=th.channels_last)


def random_shift(images: th.Tensor, pad: int, generator: th.Generator | None = None) -> th.Tensor:
    """
    Random-shift augmentation (DrQ, used by TD-MPC2 for pixels): replicate-pad by ``pad`` pixels, then crop back to
    the original size at a random offset per image. The crop is gathered in one pass, without the padded copy: row
    ``i`` of an image cropped at row offset ``o`` is its row ``clamp(i + o - pad, 0, H - 1)`` (columns alike).

    :param images: (N, C, H, W) images
    :param pad: maximum shift in pixels
    :param generator: random generator (None: global RNG)
    :return: shifted images, same shape, a new tensor stored channels-last (:func:`channels_last`)
    """
    n, _, height, width = images.shape
    offsets = th.randint(0, 2 * pad + 1, (n, 2), device=images.device, generator=generator)
    rows = (th.arange(height, device=images.device) + offsets[:, :1] - pad).clamp_(0, height - 1)  # (N, H)
    cols = (th.arange(width, device=images.device) + offsets[:, 1:] - pad).clamp_(0, width - 1)  # (N, W)
    picked = images[th.arange(n, device=images.device)[:, None, None], :, rows[:, :, None], cols[:, None, :]]
    return picked.permute(0, 3, 1, 2)  # (N, H, W, C) gathered: the NCHW shape, channels-last in memory


class PixelEncoder(nn.Module):
    """
    TD-MPC2's pixel encoder body: random shift (by up to 3 pixels as in the official code, but in updates only: the
    official code also shifts the images it plans from), pixels centred to [-0.5, 0.5], then
    ``Conv(7, s2) -> ReLU -> Conv(5, s2) -> ReLU -> Conv(3, s2) -> ReLU -> Conv(3, s1)`` flattened. The world model
    normalises these features with SimNorm (32 x 4 x 4 = 512 of 64x64 images: the latent, as the official encoder),
    through a normed linear layer to ``latent_dim`` where their size differs.

    :param observation_space: channel-first image Box (SB3 transposes channel-last images)
    :param num_channels: channels of every conv layer
    :param shift_pad: maximum random shift in pixels (0 disables the augmentation)
    """

    def __init__(self, observation_space: spaces.Box, num_channels: int = 32, shift_pad: int = 3):
        super().__init__()
        in_channels, height, width = observation_space.shape
        if min(height, width) < MIN_IMAGE_SIZE:
            raise ValueError(
                f"'CnnPolicy' needs images of at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE} pixels for its conv stack, got "
                f"{height}x{width} "
                "(TD-MPC2 uses 64x64): resize the observations, e.g. with gymnasium.wrappers.ResizeObservation."
            )
        self.shift_pad = shift_pad
        self.convs = nn.Sequential(
            Conv2d(in_channels, num_channels, 7, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 5, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 3, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 3, stride=1),
            nn.Flatten(),
        )
        with th.no_grad():
            self.out_dim = int(self.convs(th.zeros(1, *observation_space.shape)).shape[1])

    def forward(self, images: th.Tensor) -> th.Tensor:
        """:param images: (..., C, H, W) images already scaled to [0, 1] by SB3's preprocessing"""
        leading_shape = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:])
        if self.training and self.shift_pad > 0:
            x = random_shift(x, self.shift_pad).sub_(0.5)  # centred in place: the shift made a new channels-last tensor
        else:
            x = channels_last(x - 0.5)
        return self.convs(x).view(*leading_shape, -1)


def official_tdmpc_shift_pad(observation_space: spaces.Box) -> int:
    """The official TD-MPC random-shift padding, ``int(img_size / 21)``: 4 pixels at 84x84, 3 at 64x64."""
    return int(min(observation_space.shape[1:]) / 21)


class TDMPCPixelEncoder(nn.Module):
    """
    The official TD-MPC pixel encoder body (its ``enc`` for ``modality=pixels``): images scaled to [0, 1] (SB3's
    preprocessing; not centred), then four ``Conv -> ReLU`` layers of ``num_channels`` with kernels 7, 5, 3, 3, all
    stride 2, flattened (32 x 3 x 3 features at 84x84). TOLD adds the linear projection to the latent. The encoder
    does not augment: TD-MPC shifts the images of each update (:func:`random_shift`), and gives the same shifted next
    observations to the online and the target encoder.

    :param observation_space: channel-first image Box, e.g. 3 stacked RGB frames ``(9, 84, 84)``
    :param num_channels: channels of every conv layer (official: 32)
    """

    def __init__(self, observation_space: spaces.Box, num_channels: int = 32):
        super().__init__()
        in_channels, height, width = observation_space.shape
        if min(height, width) < MIN_IMAGE_SIZE:
            raise ValueError(
                f"TDMPC 'CnnPolicy' needs images of at least {MIN_IMAGE_SIZE}x{MIN_IMAGE_SIZE} pixels for its conv stack, got "
                f"{height}x{width} "
                "(TD-MPC uses 84x84): render larger frames (render_size=84 for the dmc/...-pixels-v0 ids)."
            )
        self.convs = nn.Sequential(
            Conv2d(in_channels, num_channels, 7, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 5, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 3, stride=2),
            nn.ReLU(),
            Conv2d(num_channels, num_channels, 3, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        with th.no_grad():
            self.out_dim = int(self.convs(th.zeros(1, *observation_space.shape)).shape[1])

    def forward(self, images: th.Tensor) -> th.Tensor:
        """:param images: (..., C, H, W) images already scaled to [0, 1] by SB3's preprocessing"""
        leading_shape = images.shape[:-3]
        return self.convs(channels_last(images.reshape(-1, *images.shape[-3:]))).view(*leading_shape, -1)


def image_keys(observation_space: spaces.Dict) -> list[str]:
    """:return: the entries of a Dict observation space that are images (uint8 Box of 3 dimensions in [0, 255]), sorted"""
    return sorted(key for key, space in observation_space.spaces.items() if is_image_space(space, check_channels=False))


class CombinedEncoder(nn.Module):
    """
    The encoder body of ``MultiInputPolicy`` for Dict observations that mix images and vectors, as SB3's
    ``CombinedExtractor``: one conv body per image entry (the algorithm's ``CnnPolicy`` stack; an image smaller than
    ``MIN_IMAGE_SIZE`` pixels in height or width is zero-padded at its borders up to that size), one body for all other
    entries together, the features concatenated (image entries in sorted key order, then the others). The world model
    adds its output layer.

    :param observation_space: Dict observation space with at least one channel-first image entry
    :param image_encoder: builds the conv body (with ``out_dim``) of one channel-first image Box
    :param vector_encoder: builds the body (with ``out_dim``) of a Dict space of the non-image entries
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        image_encoder: Callable[[spaces.Box], nn.Module],
        vector_encoder: Callable[[spaces.Dict], nn.Module],
    ):
        super().__init__()
        self.image_keys = image_keys(observation_space)
        if not self.image_keys:
            raise ValueError(f"CombinedEncoder needs an image entry, {observation_space} has none.")
        self.padding: dict[str, tuple[int, int, int, int]] = {}
        self.images = nn.ModuleDict()
        for key in self.image_keys:
            space = observation_space[key]
            channels, height, width = space.shape  # type: ignore[misc]
            pad_h, pad_w = max(MIN_IMAGE_SIZE - height, 0), max(MIN_IMAGE_SIZE - width, 0)
            self.padding[key] = (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2)
            padded = spaces.Box(0, 255, (channels, height + pad_h, width + pad_w), dtype=space.dtype)  # type: ignore[arg-type]
            self.images[key] = image_encoder(padded)
        others = {key: space for key, space in observation_space.spaces.items() if key not in self.image_keys}
        self.vectors = vector_encoder(spaces.Dict(others)) if others else None
        self.out_dim = sum(int(encoder.out_dim) for encoder in self.images.values())
        self.out_dim += 0 if self.vectors is None else int(self.vectors.out_dim)

    def forward(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        """:param obs: preprocessed entries (images scaled to [0, 1]) with the same leading dimensions"""
        features = []
        for key in self.image_keys:
            image = obs[key]
            if any(self.padding[key]):
                image = th.nn.functional.pad(image, self.padding[key])
            features.append(self.images[key](image))
        if self.vectors is not None:
            features.append(self.vectors({key: value for key, value in obs.items() if key not in self.image_keys}))
        return th.cat(features, dim=-1)
