"""TD-MPC2 policies: the world model plus MPPI planning behind SB3's ``predict`` interface."""

import copy
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_tdmpc.common.encoders import CombinedEncoder, PixelEncoder, StateEncoder, image_keys
from sb3_tdmpc.common.layers import set_matmul_dtype
from sb3_tdmpc.common.planner import MPPIConfig
from sb3_tdmpc.common.policies import (
    PlanningPolicy,
    PlanningProblem,
    PriorAction,
    check_observation_space,
    preprocess_entry,
    with_fused_step,
)
from sb3_tdmpc.common.precision import reuse_weight_casts
from sb3_tdmpc.tdmpc2.world_model import PolicySample, TaskConditionedModel, WorldModel
from sb3_tdmpc.envs.multitask import OBSERVATION_KEY, TASK_KEY, is_multitask_space

# enc_dim / mlp_dim / latent_dim / num_enc_layers / num_q of the published model sizes (millions of parameters).
MODEL_SIZES: dict[int, dict[str, int]] = {
    1: dict(enc_dim=256, mlp_dim=384, latent_dim=128, num_enc_layers=2, num_q=2),
    5: dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    19: dict(enc_dim=1024, mlp_dim=1024, latent_dim=768, num_enc_layers=3, num_q=5),
    48: dict(enc_dim=1792, mlp_dim=1792, latent_dim=768, num_enc_layers=4, num_q=5),
    317: dict(enc_dim=4096, mlp_dim=4096, latent_dim=1376, num_enc_layers=5, num_q=8),
}


class ObservationNormalization(nn.Module):
    """
    VecNormalize's observation normalisation ``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)``, with
    the running statistics it had when this module was made (computed in float32; VecNormalize uses float64).

    :param mean: running mean of the observations (``obs_rms.mean``)
    :param var: running variance (``obs_rms.var``)
    :param epsilon: VecNormalize's ``epsilon``
    :param clip_obs: VecNormalize's ``clip_obs``
    """

    def __init__(self, mean: np.ndarray, var: np.ndarray, epsilon: float, clip_obs: float):
        super().__init__()
        self.register_buffer("mean", th.as_tensor(mean, dtype=th.float32))
        self.register_buffer("std", th.as_tensor(np.sqrt(var + epsilon), dtype=th.float32))
        self.clip_obs = float(clip_obs)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return ((obs.float() - self.mean) / self.std).clamp(-self.clip_obs, self.clip_obs)


class PriorActor(nn.Module):
    """
    The policy prior of a TD-MPC2 policy as a self-contained actor, to deploy a trained model without planning: what
    ``predict(obs, deterministic=True)`` computes with ``mpc=False``. A batch of observations, as the env gives them
    (images channel-first, as the policy's observation space), goes through VecNormalize's observation normalisation
    (when one is given), SB3's preprocessing, the encoder and the policy prior; the action is the tanh of the prior's
    Gaussian mean, rescaled to the Box bounds, shape (batch, *action_shape).

    It holds float32 copies of the encoder and of the policy prior (training the model further does not change it) and
    always computes in float32, whatever the model's ``precision``. In a trace (``torch.jit.trace``, ONNX export) the
    plain PyTorch ops replace the CPU fast paths of Mish and SimNorm (same values within float rounding).

    Multitask policies: the observation is the dict of :func:`~sb3_tdmpc.envs.make_multitask_vec_env` (``"task"`` the
    task index); the actor holds the task embeddings as the world model's lookups leave them (each row renormalised
    to norm at most 1), so it looks them up without the in-place renormalisation, and the action masks (padded
    entries at the middle of their bounds, 0 for the multitask env's [-1, 1]).

    :param policy: the trained policy
    :param vec_normalize: the VecNormalize the model was trained with (its observation statistics at this time are
        copied into the module), or None when the observations were not normalised
    """

    def __init__(self, policy: "TDMPC2Policy", vec_normalize: VecNormalize | None = None):
        super().__init__()
        self.observation_space = policy.observation_space
        self.scaled_images = dict(policy.scaled_images)
        self.encoder = copy.deepcopy(policy.world_model.encoder)
        self.policy_prior = copy.deepcopy(policy.world_model.policy_prior)
        for network in (self.encoder, self.policy_prior):
            set_matmul_dtype(network, th.float32)
        self.register_buffer("task_embeddings", None)  # single-task
        if policy.multitask:
            embedding = policy.world_model.task_embedding
            assert embedding is not None and embedding.max_norm is not None
            rows = embedding.weight.detach().clone()
            th.embedding_renorm_(rows, th.arange(rows.shape[0]), embedding.max_norm, embedding.norm_type)
            self.task_embeddings = rows
            self.register_buffer("action_masks", policy.world_model.action_masks.clone())
            self.task_start = int(policy.observation_space[TASK_KEY].start)  # type: ignore[index]
        self.obs_normalizations = nn.ModuleDict()
        if vec_normalize is not None and vec_normalize.norm_obs:
            statistics = vec_normalize.obs_rms if isinstance(vec_normalize.obs_rms, dict) else {"obs": vec_normalize.obs_rms}
            for key, rms in statistics.items():
                self.obs_normalizations[key] = ObservationNormalization(
                    rms.mean, rms.var, vec_normalize.epsilon, vec_normalize.clip_obs
                )
        action_space = policy.action_space
        self.action_shape = tuple(action_space.shape)  # type: ignore[arg-type]
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32).flatten())  # type: ignore[attr-defined]
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32).flatten())  # type: ignore[attr-defined]
        self.float().eval().requires_grad_(False)

    def _preprocess(self, obs: th.Tensor, key: str) -> th.Tensor:
        normalization = self.obs_normalizations[key] if key in self.obs_normalizations else None
        obs = obs if normalization is None else normalization(obs)
        space = self.observation_space[key] if isinstance(self.observation_space, spaces.Dict) else self.observation_space
        scale_images = self.scaled_images[key if isinstance(self.observation_space, spaces.Dict) else ""]
        return preprocess_entry(obs, space, leading_dims=1, scale_images=scale_images)

    def forward(self, observation: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """
        :param observation: a batch of observations (batch, *obs_shape), or a dict of them for Dict spaces
        :return: actions in the Box bounds (batch, *action_shape), float32
        """
        if self.task_embeddings is not None:
            assert isinstance(observation, dict)
            task = observation[TASK_KEY].long().reshape(-1) - self.task_start
            embedding = self.task_embeddings[task]
            z = self.encoder(th.cat([self._preprocess(observation[OBSERVATION_KEY], OBSERVATION_KEY), embedding], -1))
            gaussian_mean, _ = self.policy_prior(th.cat([z, embedding], -1)).chunk(2, dim=-1)
            mean = th.tanh(gaussian_mean) * self.action_masks[task]
        else:
            if isinstance(observation, dict):
                obs: PyTorchObs = {key: self._preprocess(value, key) for key, value in observation.items()}
            else:
                obs = self._preprocess(observation, "obs")
            gaussian_mean, _ = self.policy_prior(self.encoder(obs)).chunk(2, dim=-1)
            mean = th.tanh(gaussian_mean)
        action = self.action_low + 0.5 * (mean + 1) * (self.action_high - self.action_low)
        return action.unflatten(-1, self.action_shape)


class TDMPC2Policy(PlanningPolicy):
    """
    TD-MPC2 policy: a :class:`WorldModel` and MPPI (or CEM) planning over it. ``predict`` plans (or acts with the policy
    prior, ``mpc=False``); the state it returns is the warm-start mean of every environment (n_envs, horizon,
    action_dim), reset to zeros where ``episode_start`` is true (:class:`~sb3_tdmpc.common.policies.PlanningPolicy`).

    Multitask (``action_masks`` given, set by the algorithm): the observations are those of
    :func:`~sb3_tdmpc.envs.make_multitask_vec_env`, ``{"observation": padded Box, "task": Discrete(n_tasks)}``; the
    encoder reads the observation vector with the task's embedding, and the task index (the ``"task"`` entry as it is,
    not one-hot encoded) conditions every network of the multitask :class:`WorldModel` and the planner's action masks
    and discounts.

    :param observation_space: observation space (flat Box)
    :param action_space: bounded Box action space
    :param lr_schedule: learning rate schedule (the algorithm's ``learning_rate``)
    :param model_size: published size in millions of parameters: 1, 5, 19, 48 or 317
    :param latent_dim: override of the size's latent dimension
    :param mlp_dim: override of the size's hidden width
    :param enc_dim: override of the size's encoder width
    :param num_enc_layers: override of the size's encoder depth
    :param num_q: override of the size's number of Q heads
    :param dropout: dropout after the first Q layer
    :param simnorm_dim: SimNorm group size
    :param num_bins: bins of the reward and value distributions
    :param vmin: lowest bin (symlog space)
    :param vmax: highest bin (symlog space)
    :param log_std_min: lower bound of the policy prior log-std
    :param log_std_max: upper bound of the policy prior log-std
    :param episodic: build the termination head (set by the algorithm)
    :param enc_lr_scale: learning-rate multiplier of the encoder (set by the algorithm)
    :param precision: "float32" or "bfloat16", the dtype of the matrix products (resolved by the algorithm, see
        :mod:`~sb3_tdmpc.common.precision`)
    :param action_masks: multitask: (n_tasks, action_dim) nested lists, 1.0 on each task's own action entries and 0.0
        on its padding (set by the algorithm from the env's ``action_masks()``); None: a single-task policy
    :param task_dim: size of the task embedding (multitask)
    :param planner_config: MPPI settings (an :class:`MPPIConfig` or its dict; the algorithm sets its own), saved with
        the policy so that ``policy.save()`` / ``TDMPC2Policy.load()`` plan alike
    :param num_channels: channels of the pixel encoder's conv layers (CnnPolicy)
    :param encoder_projection: a normed linear layer between the encoder's features and the SimNorm latent (see
        :class:`WorldModel`). None: the state and combined encoders have it; TD-MPC2's pixel encoder has none where its
        features are the latent's size (64x64 images: 32 x 4 x 4 = 512 = ``latent_dim``, as the official encoder) and
        one elsewhere (other image sizes or latent sizes)
    :param normalize_images: scale uint8 images to [0, 1] (CnnPolicy)
    :param optimizer_class: optimizer of the world model and of the policy prior
    :param optimizer_kwargs: extra arguments of the world-model optimizer (Adam/AdamW get ``fused=True`` unless
        ``fused``, ``foreach`` or ``differentiable`` is given: one kernel per parameter, same update)
    :param pi_optimizer_kwargs: extra arguments of the policy-prior optimizer (default ``eps=1e-5``; ``fused`` likewise)
    """

    policy_name: ClassVar[str] = "MlpPolicy"
    algorithm_name: ClassVar[str] = "TDMPC2"
    world_model: WorldModel

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        model_size: int = 5,
        latent_dim: int | None = None,
        mlp_dim: int | None = None,
        enc_dim: int | None = None,
        num_enc_layers: int | None = None,
        num_q: int | None = None,
        dropout: float = 0.01,
        simnorm_dim: int = 8,
        num_bins: int = 101,
        vmin: float = -10.0,
        vmax: float = 10.0,
        log_std_min: float = -10.0,
        log_std_max: float = 2.0,
        episodic: bool = False,
        enc_lr_scale: float = 0.3,
        precision: str = "float32",
        action_masks: list[list[float]] | None = None,
        task_dim: int = 96,
        planner_config: MPPIConfig | dict[str, Any] | None = None,
        num_channels: int = 32,
        encoder_projection: bool | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        pi_optimizer_kwargs: dict[str, Any] | None = None,
    ):
        if model_size not in MODEL_SIZES:
            raise ValueError(f"model_size={model_size} is not a published TD-MPC2 size: choose one of {sorted(MODEL_SIZES)}.")
        check_observation_space(observation_space, self.policy_name, self.algorithm_name)
        super().__init__(
            observation_space,
            action_space,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        overrides = dict(latent_dim=latent_dim, mlp_dim=mlp_dim, enc_dim=enc_dim, num_enc_layers=num_enc_layers, num_q=num_q)
        architecture = {**MODEL_SIZES[model_size], **{k: v for k, v in overrides.items() if v is not None}}
        self.model_size = model_size
        self.latent_dim = architecture["latent_dim"]
        self.mlp_dim = architecture["mlp_dim"]
        self.enc_dim = architecture["enc_dim"]
        self.num_enc_layers = architecture["num_enc_layers"]
        self.num_q = architecture["num_q"]
        self.dropout = dropout
        self.simnorm_dim = simnorm_dim
        self.num_bins = num_bins
        self.vmin = vmin
        self.vmax = vmax
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.episodic = episodic
        self.enc_lr_scale = enc_lr_scale
        self.num_channels = num_channels
        self.encoder_projection = encoder_projection
        self.action_masks = action_masks
        self.task_dim = task_dim
        if self.multitask:
            self._check_multitask_spaces()
        self.pi_optimizer_kwargs = {"eps": 1e-5} if pi_optimizer_kwargs is None else pi_optimizer_kwargs
        self.planner_config = (
            MPPIConfig(**planner_config) if isinstance(planner_config, dict) else planner_config or MPPIConfig()
        )
        self._build(lr_schedule, precision)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            model_size=self.model_size,
            latent_dim=self.latent_dim,
            mlp_dim=self.mlp_dim,
            enc_dim=self.enc_dim,
            num_enc_layers=self.num_enc_layers,
            num_q=self.num_q,
            dropout=self.dropout,
            simnorm_dim=self.simnorm_dim,
            num_bins=self.num_bins,
            vmin=self.vmin,
            vmax=self.vmax,
            log_std_min=self.log_std_min,
            log_std_max=self.log_std_max,
            episodic=self.episodic,
            enc_lr_scale=self.enc_lr_scale,
            action_masks=self.action_masks,
            task_dim=self.task_dim,
            num_channels=self.num_channels,
            encoder_projection=self.encoder_projection,
            pi_optimizer_kwargs=self.pi_optimizer_kwargs,
        )
        return data

    def _build(self, lr_schedule: Schedule, precision: str) -> None:
        encoder = self.make_encoder()
        projection = self.encoder_projection
        self.world_model = WorldModel(
            encoder,
            encoder.out_dim,
            action_dim=int(np.prod(self.action_space.shape)),  # type: ignore[arg-type]
            encoder_projection=self.projects_features(encoder.out_dim) if projection is None else projection,
            latent_dim=self.latent_dim,
            mlp_dim=self.mlp_dim,
            num_q=self.num_q,
            dropout=self.dropout,
            simnorm_dim=self.simnorm_dim,
            num_bins=self.num_bins,
            vmin=self.vmin,
            vmax=self.vmax,
            episodic=self.episodic,
            log_std_min=self.log_std_min,
            log_std_max=self.log_std_max,
            precision=precision,
            action_masks=None if self.action_masks is None else th.tensor(self.action_masks, dtype=th.float32),
            task_dim=self.task_dim,
        )
        learning_rate = lr_schedule(1)
        model = self.world_model
        encoder_params = list(model.encoder.parameters())
        encoder_ids = {id(p) for p in encoder_params}
        other_params = [p for p in model.world_model_parameters() if id(p) not in encoder_ids]
        # "lr_scale" is kept in each param group so that learning-rate schedules preserve the encoder's lower rate.
        self.optimizer = self.optimizer_class(
            [
                {"params": encoder_params, "lr": learning_rate * self.enc_lr_scale, "lr_scale": self.enc_lr_scale},
                {"params": other_params, "lr": learning_rate, "lr_scale": 1.0},
            ],
            lr=learning_rate,
            **with_fused_step(self.optimizer_class, self.optimizer_kwargs),
        )
        self.pi_optimizer = self.optimizer_class(
            [{"params": list(model.policy_prior.parameters()), "lr": learning_rate, "lr_scale": 1.0}],
            lr=learning_rate,
            **with_fused_step(self.optimizer_class, self.pi_optimizer_kwargs),
        )

    @property
    def multitask(self) -> bool:
        """Whether the world model is conditioned on the task of each observation."""
        return self.action_masks is not None

    def _check_multitask_spaces(self) -> None:
        """A multitask policy needs the observations of make_multitask_vec_env and one action mask per task."""
        space = self.observation_space
        if not is_multitask_space(space):
            raise ValueError(
                f"A multitask {self.algorithm_name} policy needs Dict observations {{'{OBSERVATION_KEY}': 1-D Box, "
                f"'{TASK_KEY}': Discrete(n_tasks)}} (sb3_tdmpc.envs.make_multitask_vec_env), got {space}."
            )
        masks_shape = np.shape(self.action_masks)
        expected = (int(space[TASK_KEY].n), int(np.prod(self.action_space.shape)))  # type: ignore[arg-type]
        if masks_shape != expected:
            raise ValueError(f"action_masks has shape {masks_shape}, expected (n_tasks, action_dim) = {expected}.")

    def make_encoder(self) -> StateEncoder | PixelEncoder:
        """
        The observation-space-specific part of the encoder (vectors and dicts of vectors); multitask: the observation
        vector with the task embedding concatenated.
        """
        if self.multitask:
            obs_dim = self.observation_space[OBSERVATION_KEY].shape[0]  # type: ignore[index]
            with_embedding = spaces.Box(-np.inf, np.inf, shape=(obs_dim + self.task_dim,), dtype=np.float32)
            return StateEncoder(with_embedding, self.enc_dim, self.num_enc_layers)
        return StateEncoder(self.observation_space, self.enc_dim, self.num_enc_layers)  # type: ignore[arg-type]

    def preprocess_with_task(self, obs: PyTorchObs, leading_dims: int = 1) -> tuple[PyTorchObs, th.Tensor | None]:
        """
        The encoder's input and the task index of each observation.

        :param obs: observations with ``leading_dims`` leading dimensions (see :meth:`preprocess`)
        :param leading_dims: 1 for a batch (n_envs, ...), 2 for the replay windows (H + 1, B, ...)
        :return: single-task: the preprocessed observations and None; multitask: the observation vectors
            (*leading, obs_dim) and the task indices (*leading,), long (the Discrete entry itself, not its one-hot)
        """
        if not self.multitask:
            return self.preprocess(obs, leading_dims), None
        assert isinstance(obs, dict)
        observation_space: spaces.Dict = self.observation_space  # type: ignore[assignment]
        observation_entry = observation_space[OBSERVATION_KEY]
        observation = preprocess_entry(
            obs[OBSERVATION_KEY], observation_entry, leading_dims, self.scaled_images[OBSERVATION_KEY]
        )
        task_start = int(observation_space[TASK_KEY].start)  # type: ignore[attr-defined]
        task = obs[TASK_KEY].long().reshape(observation.shape[:leading_dims]) - task_start
        return observation, task

    def planning_problem(self, obs: PyTorchObs) -> PlanningProblem:
        """
        :param obs: batched observations as tensors on the policy's device
        :return: the world model and the latent of every env; multitask: the model conditioned on each env's task,
            with the task's action mask, discount (``planner_config.task_discounts``, else ``discount``) and episodic
            flag (``planner_config.task_episodic``, else ``episodic``)
        """
        observation, task = self.preprocess_with_task(obs)
        z = self.world_model.encode(observation, task)
        if task is None:
            return PlanningProblem(self.world_model, z, None, None)  # type: ignore[arg-type]
        task_discounts, task_episodic = self.planner_config.task_discounts, self.planner_config.task_episodic
        discount = None if task_discounts is None else th.tensor(task_discounts, device=z.device)[task]
        episodic = None if task_episodic is None else th.tensor(task_episodic, device=z.device)[task]
        model = TaskConditionedModel(self.world_model, task)
        return PlanningProblem(model, z, self.world_model.action_masks[task], discount, episodic)

    def act_with_prior(self, obs: PyTorchObs) -> PolicySample:
        """
        The policy prior at the observations, without planning (``mpc=False``).

        :param obs: batched observations as tensors on the policy's device
        :return: a sample of the prior (``.action``, global random stream) and its statistics (``.mean``: tanh of the
            Gaussian mean); actions in [-1, 1]
        """
        with th.no_grad(), reuse_weight_casts():
            observation, task = self.preprocess_with_task(obs)
            return self.world_model.pi(self.world_model.encode(observation, task), task=task)

    def prior_action(self, obs: PyTorchObs) -> PriorAction:
        """
        :meth:`act_with_prior` as a :class:`~sb3_tdmpc.common.policies.PriorAction`: the prior's sample, the tanh of
        its Gaussian mean, and its Gaussian std bounded like the planner's (the TD-M(PC)^2 statistics).
        """
        prior = self.act_with_prior(obs)
        std = prior.log_std.exp().clamp(self.planner_config.min_std, self.planner_config.max_std)
        return PriorAction(prior.action, prior.mean, std)

    def projects_features(self, features: int) -> bool:
        """
        Whether the encoder's features pass a normed linear layer before SimNorm (``encoder_projection=None``).

        :param features: the size of the encoder's output
        """
        return True

    def make_actor(self, vec_normalize: VecNormalize | None = None, device: th.device | str = "cpu") -> PriorActor:
        """
        The policy prior as a small self-contained ``torch.nn.Module`` for deployment (:class:`PriorActor`): raw
        observations to actions in the Box bounds with the prior's mean, float32, no planning. Export it with
        :func:`sb3_tdmpc.export.export_torchscript` or :func:`sb3_tdmpc.export.export_onnx`.

        :param vec_normalize: the VecNormalize the model was trained with, whose observation normalisation the module
            applies (None: observations are used as they are)
        :param device: device of the module
        :return: the actor, in eval mode, without gradients
        """
        return PriorActor(self, vec_normalize).to(device)


class TDMPC2MultiInputPolicy(TDMPC2Policy):
    """
    TD-MPC2 policy for Dict observations: the vector entries flattened and concatenated in sorted key order into the
    state encoder; with image entries (e.g. goal envs with camera images), each image through its own TD-MPC2 conv
    body (:class:`~sb3_tdmpc.common.encoders.PixelEncoder`, random shift in updates) beside the state encoder of the
    other entries (:class:`~sb3_tdmpc.common.encoders.CombinedEncoder`).
    """

    policy_name: ClassVar[str] = "MultiInputPolicy"

    def make_encoder(self) -> StateEncoder | CombinedEncoder:  # type: ignore[override]
        space = self.observation_space
        if self.multitask or not image_keys(space):  # type: ignore[arg-type]
            return super().make_encoder()  # type: ignore[return-value]
        return CombinedEncoder(
            space,  # type: ignore[arg-type]
            lambda image: PixelEncoder(image, self.num_channels),
            lambda vectors: StateEncoder(vectors, self.enc_dim, self.num_enc_layers),
        )


class TDMPC2CnnPolicy(TDMPC2Policy):
    """
    TD-MPC2 policy for image observations: TD-MPC2's conv encoder with random-shift augmentation, whose features are
    the latent (SimNorm of the 512 conv features of 64x64 images; a normed linear layer to ``latent_dim`` first at
    other sizes).
    """

    policy_name: ClassVar[str] = "CnnPolicy"

    def make_encoder(self) -> PixelEncoder:
        return PixelEncoder(self.observation_space, self.num_channels)  # type: ignore[arg-type]

    def projects_features(self, features: int) -> bool:
        """The official pixel encoder's SimNorm acts on the conv features; other sizes need the linear layer."""
        return features != self.latent_dim


MlpPolicy = TDMPC2Policy
CnnPolicy = TDMPC2CnnPolicy
MultiInputPolicy = TDMPC2MultiInputPolicy
