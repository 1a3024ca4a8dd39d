"""TD-MPC policies: the TOLD world model (:mod:`sb3_tdmpc.tdmpc.world_model`) and its EMA target, plus planning behind
SB3's ``predict``."""

import copy
import math
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_tdmpc.common.encoders import (
    CombinedEncoder,
    StateEncoder,
    TDMPCPixelEncoder,
    image_keys,
    official_tdmpc_shift_pad,
    random_shift,
)
from sb3_tdmpc.common.layers import elu_linear
from sb3_tdmpc.common.planner import MPPIConfig
from sb3_tdmpc.common.policies import PlanningPolicy, PriorAction, check_observation_space, with_fused_step
from sb3_tdmpc.common.precision import reuse_weight_casts
from sb3_tdmpc.tdmpc.world_model import TOLD


class TDMPCPolicy(PlanningPolicy):
    """
    TD-MPC policy: a :class:`TOLD` model, its EMA target copy (``target_world_model``, the official ``model_target``)
    and MPPI planning over the model. ``predict`` plans; the state it returns is the warm-start mean of every
    environment (n_envs, horizon, action_dim), reset to zeros where ``episode_start`` is true
    (:class:`~sb3_tdmpc.common.policies.PlanningPolicy`). The horizon and std floor of the plans follow the
    algorithm's schedules (``planning_horizon``, ``planning_min_std``, saved with the policy).

    :param observation_space: observation space
    :param action_space: bounded Box action space
    :param lr_schedule: learning rate schedule (the algorithm's ``learning_rate``)
    :param latent_dim: latent state size (official: 50; 100 on the humanoid and dog tasks)
    :param mlp_dim: hidden width of dynamics, reward, policy and Q-functions
    :param enc_dim: hidden width of the state encoder
    :param policy_noise_std: std of the policy's action noise (set by the algorithm from its ``min_std``)
    :param policy_noise_clip: clip of that noise
    :param precision: "float32" or "bfloat16", the dtype of the matrix products (resolved by the algorithm)
    :param planner_config: planner settings (an :class:`MPPIConfig` or its dict; the algorithm sets its own)
    :param planning_horizon: horizon of the next plans (None: ``planner_config.horizon``; set by the schedule)
    :param planning_min_std: std floor of the next plans (None: ``planner_config.min_std``; set by the schedule)
    :param num_channels: channels of the pixel encoder's conv layers (CnnPolicy; official: 32)
    :param shift_pad: largest random shift in pixels of the images of each update (CnnPolicy; 0: none); None: the
        official ``int(image size / 21)``, 4 at 84x84
    :param normalize_images: scale uint8 images to [0, 1] (CnnPolicy)
    :param optimizer_class: optimizer of the world model and of the policy
    :param optimizer_kwargs: extra arguments of both optimizers (Adam/AdamW get ``fused=True`` unless ``fused``,
        ``foreach`` or ``differentiable`` is given: one kernel per parameter, same update)
    """

    policy_name: ClassVar[str] = "MlpPolicy"
    algorithm_name: ClassVar[str] = "TDMPC"
    world_model: TOLD
    target_world_model: TOLD

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        latent_dim: int = 50,
        mlp_dim: int = 512,
        enc_dim: int = 256,
        policy_noise_std: float = 0.05,
        policy_noise_clip: float = 0.3,
        precision: str = "float32",
        planner_config: MPPIConfig | dict[str, Any] | None = None,
        planning_horizon: int | None = None,
        planning_min_std: float | None = None,
        num_channels: int = 32,
        shift_pad: int | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        check_observation_space(observation_space, self.policy_name, self.algorithm_name)
        super().__init__(
            observation_space,
            action_space,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.latent_dim = latent_dim
        self.mlp_dim = mlp_dim
        self.enc_dim = enc_dim
        self.policy_noise_std = policy_noise_std
        self.policy_noise_clip = policy_noise_clip
        self.num_channels = num_channels
        self.shift_pad = shift_pad
        self.planner_config = (
            MPPIConfig(**planner_config) if isinstance(planner_config, dict) else planner_config or MPPIConfig()
        )
        self.planning_horizon = planning_horizon
        self.planning_min_std = planning_min_std
        encoder = self.make_encoder()
        self.world_model = TOLD(
            encoder,
            encoder.out_dim,
            action_dim=math.prod(self.action_space.shape),  # type: ignore[arg-type]
            latent_dim=latent_dim,
            mlp_dim=mlp_dim,
            policy_noise_std=policy_noise_std,
            policy_noise_clip=policy_noise_clip,
            precision=precision,
        )
        self.target_world_model = copy.deepcopy(self.world_model).requires_grad_(False)
        learning_rate = lr_schedule(1)
        optimizer_kwargs = with_fused_step(self.optimizer_class, self.optimizer_kwargs)
        self.optimizer = self.optimizer_class(self.world_model.world_model_parameters(), lr=learning_rate, **optimizer_kwargs)
        self.pi_optimizer = self.optimizer_class(
            self.world_model.policy_head.parameters(), lr=learning_rate, **optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            latent_dim=self.latent_dim,
            mlp_dim=self.mlp_dim,
            enc_dim=self.enc_dim,
            policy_noise_std=self.policy_noise_std,
            policy_noise_clip=self.policy_noise_clip,
            planning_horizon=self.planning_horizon,
            planning_min_std=self.planning_min_std,
            num_channels=self.num_channels,
            shift_pad=self.shift_pad,
        )
        return data

    def make_encoder(self) -> StateEncoder | TDMPCPixelEncoder:
        """The official state encoder's hidden layer, ``Linear(obs, enc_dim) -> ELU`` (dicts of vectors flattened)."""
        return StateEncoder(self.observation_space, self.enc_dim, num_enc_layers=2, block=elu_linear)  # type: ignore[arg-type]

    def augment(self, obs: PyTorchObs) -> PyTorchObs:
        """The augmentation of the update's preprocessed observations: none for states (see :class:`TDMPCCnnPolicy`)."""
        return obs

    def set_precision(self, precision: str) -> None:
        """
        Set the dtype of the matrix products of the model and of its target.

        :param precision: "float32" or "bfloat16"
        """
        self.world_model.set_precision(precision)
        self.target_world_model.set_precision(precision)

    def prior_action(self, obs: PyTorchObs) -> PriorAction:
        """
        The TOLD policy without planning: a sample with the policy noise (``policy_noise_std``, clipped), the
        deterministic ``tanh(pi(z))``, and the noise std as the spread.
        """
        with th.no_grad(), reuse_weight_casts():
            z = self.world_model.encode(self.preprocess(obs))
            mean = self.world_model.pi(z)
            return PriorAction(self.world_model.policy_action(z), mean, th.full_like(mean, self.policy_noise_std))

    @th.no_grad()
    def soft_update_target(self, tau: float | th.Tensor) -> None:
        """
        Polyak update of the whole target model: ``target <- (1 - tau) * target + tau * online`` (official ``ema``).

        :param tau: the coefficient, a number or (compiled update) a 0-dim tensor
        """
        targets, online = list(self.target_world_model.parameters()), list(self.world_model.parameters())
        if isinstance(tau, th.Tensor):
            for target, parameter in zip(targets, online, strict=True):
                target.lerp_(parameter, tau)
        else:
            th._foreach_lerp_(targets, online, tau)


class TDMPCMultiInputPolicy(TDMPCPolicy):
    """
    TD-MPC policy for Dict observations: the vector entries flattened and concatenated in sorted key order into the
    state encoder; with image entries (e.g. goal envs with camera images), each image through its own official TD-MPC
    conv body (:class:`~sb3_tdmpc.common.encoders.TDMPCPixelEncoder`) beside the state encoder of the other entries
    (:class:`~sb3_tdmpc.common.encoders.CombinedEncoder`), and each image of an update randomly shifted as by
    :class:`TDMPCCnnPolicy`.
    """

    policy_name: ClassVar[str] = "MultiInputPolicy"

    def make_encoder(self) -> StateEncoder | CombinedEncoder:  # type: ignore[override]
        if not image_keys(self.observation_space):  # type: ignore[arg-type]
            return super().make_encoder()  # type: ignore[return-value]
        return CombinedEncoder(
            self.observation_space,  # type: ignore[arg-type]
            lambda image: TDMPCPixelEncoder(image, self.num_channels),
            lambda vectors: StateEncoder(vectors, self.enc_dim, num_enc_layers=2, block=elu_linear),
        )

    def augment(self, obs: PyTorchObs) -> PyTorchObs:
        """The random shift of :meth:`TDMPCCnnPolicy.augment` on each image entry; the other entries as they are."""
        if not isinstance(obs, dict):
            return obs
        return {
            key: shift_images(value, self.observation_space[key], self.image_entries[key], self.shift_pad)  # type: ignore[index]
            for key, value in obs.items()
        }


class TDMPCCnnPolicy(TDMPCPolicy):
    """
    TD-MPC policy for image observations, as the official code builds it for ``modality=pixels``: frames stacked by
    the env (3 in the official code, as the ``dmc/...-pixels-v0`` ids do), the official 4-conv encoder
    (:class:`~sb3_tdmpc.common.encoders.TDMPCPixelEncoder`) projected linearly to the latent, and random-shift
    augmentation of every observation of each update (:meth:`augment`); planning sees the images unshifted.
    """

    policy_name: ClassVar[str] = "CnnPolicy"

    def make_encoder(self) -> TDMPCPixelEncoder:
        return TDMPCPixelEncoder(self.observation_space, self.num_channels)  # type: ignore[arg-type]

    def augment(self, obs: PyTorchObs) -> PyTorchObs:
        """
        The official ``RandomShiftsAug``: each image of the update's windows (``(H + 1, B, C, H, W)``, every time step
        on its own, as the official update shifts ``obs`` and each ``next_obs``) replicate-padded by ``shift_pad``
        pixels and cropped back at a random offset.
        """
        assert isinstance(obs, th.Tensor)
        return shift_images(obs, self.observation_space, self.image_entries[""], self.shift_pad)  # type: ignore[arg-type]


def shift_images(obs: th.Tensor, space: spaces.Space, is_image: bool, shift_pad: int | None) -> th.Tensor:
    """
    The official TD-MPC ``RandomShiftsAug`` of preprocessed image observations, each image on its own.

    :param obs: (..., C, H, W) images of ``space``; returned as they are when ``space`` is no image space
    :param space: their observation space
    :param is_image: whether ``space`` is an image space (the policy's ``image_entries``)
    :param shift_pad: largest shift in pixels (0: none); None: the official ``int(image size / 21)``
    :return: the shifted images, same shape
    """
    if not is_image:
        return obs
    pad = official_tdmpc_shift_pad(space) if shift_pad is None else shift_pad  # type: ignore[arg-type]
    if pad <= 0:
        return obs
    return random_shift(obs.reshape(-1, *obs.shape[-3:]), pad).view(obs.shape)


MlpPolicy = TDMPCPolicy
CnnPolicy = TDMPCCnnPolicy
MultiInputPolicy = TDMPCMultiInputPolicy
