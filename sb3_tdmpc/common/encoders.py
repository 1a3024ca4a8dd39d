"""Observation encoders: the part of TD-MPC2's encoder that depends on the observation space."""

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_tdmpc.common.layers import normed_linear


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
    TD-MPC2's state encoder body: ``max(num_enc_layers - 1, 1)`` normed layers of ``enc_dim`` on the flat observation
    (dict observations are flattened and concatenated). The world model adds the SimNorm output block.

    :param observation_space: a Box of vectors, or a Dict of Boxes
    :param enc_dim: hidden width
    :param num_enc_layers: encoder depth including the output block
    """

    def __init__(self, observation_space: spaces.Box | spaces.Dict, enc_dim: int, num_enc_layers: int):
        super().__init__()
        if isinstance(observation_space, spaces.Dict):
            self.flatten_dict: FlattenDict | None = FlattenDict(list(observation_space.spaces.keys()))
            self.obs_ndim = {key: len(space.shape) for key, space in observation_space.spaces.items()}  # type: ignore[arg-type]
            in_dim = sum(int(np.prod(space.shape)) for space in observation_space.spaces.values())  # type: ignore[arg-type]
        else:
            self.flatten_dict = None
            self.obs_ndim = {"": len(observation_space.shape)}
            in_dim = int(np.prod(observation_space.shape))
        dims = [in_dim] + [enc_dim] * max(num_enc_layers - 1, 1)
        self.body = nn.Sequential(*[normed_linear(dims[i], dims[i + 1]) for i in range(len(dims) - 1)])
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
