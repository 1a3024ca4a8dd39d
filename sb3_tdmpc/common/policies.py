"""
What the policies of the TD-MPC family share: SB3's observation checks and preprocessing, and planning with
:func:`~sb3_tdmpc.common.planner.plan` behind SB3's ``predict``, the warm-start mean carried in the ``state``.
"""

import contextlib
import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_tdmpc.common.planner import MPPIConfig, Plan, PlanningModel, plan
from sb3_tdmpc.common.precision import reuse_weight_casts

if TYPE_CHECKING:
    from sb3_tdmpc.common.graphs import WholeGraphs

# Non-image observation spaces the state encoder takes (Discrete/MultiDiscrete one-hot encoded, as in SB3).
VECTOR_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


def check_observation_space(observation_space: spaces.Space, policy_name: str, algorithm_name: str = "TDMPC2") -> None:
    """
    Raise a clear error for observation spaces the policy cannot encode (called before anything is allocated).

    :param observation_space: the env's observation space
    :param policy_name: "MlpPolicy", "CnnPolicy" or "MultiInputPolicy"
    :param algorithm_name: the algorithm named in the messages ("TDMPC2", "TDMPC")
    """
    if policy_name == "CnnPolicy":
        if not (isinstance(observation_space, spaces.Box) and is_image_space(observation_space)):
            raise ValueError(
                f"{algorithm_name} 'CnnPolicy' needs image observations (uint8 Box of shape (C, H, W) or (H, W, C) with "
                f"values in [0, 255]), got {observation_space}: use 'MlpPolicy' for vectors, or convert float images to "
                "uint8."
            )
        return
    if policy_name == "MultiInputPolicy":
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(
                f"{algorithm_name} 'MultiInputPolicy' needs a Dict observation space, got {observation_space}: use "
                "'MlpPolicy'."
            )
        for key, space in observation_space.spaces.items():
            if not isinstance(space, VECTOR_SPACES):
                raise ValueError(
                    f"{algorithm_name} 'MultiInputPolicy' supports Dict observations of images (uint8 Box (C, H, W) or "
                    f"(H, W, C) in [0, 255]) and Box, Discrete, MultiDiscrete or MultiBinary entries; entry {key!r} is "
                    f"{space}."
                )
        return
    if isinstance(observation_space, spaces.Dict):
        raise ValueError(
            f"{algorithm_name} 'MlpPolicy' cannot encode Dict observations ({observation_space}): use 'MultiInputPolicy'."
        )
    if not isinstance(observation_space, VECTOR_SPACES):
        raise ValueError(
            f"{algorithm_name} needs Box, Discrete, MultiDiscrete or MultiBinary observations, got {observation_space}."
        )
    if is_image_space(observation_space, check_channels=False):
        raise ValueError(f"{algorithm_name} 'MlpPolicy' got image observations {observation_space}: use 'CnnPolicy'.")


def image_entries(observation_space: spaces.Space) -> dict[str, bool]:
    """
    Which entries of an observation space are images to SB3's ``preprocess_obs`` (uint8 Box (C, H, W) or (H, W, C)
    in [0, 255]), decided once per policy: the check reads the space's bounds with numpy, which a compiled graph
    (``compile=True``) cannot trace.

    :param observation_space: the policy's observation space
    :return: per entry of a Dict space (``""`` for any other space), whether it is an image
    """
    entries = observation_space.spaces if isinstance(observation_space, spaces.Dict) else {"": observation_space}
    return {key: isinstance(entry, spaces.Box) and is_image_space(entry) for key, entry in entries.items()}


def preprocess_entry(obs: th.Tensor, space: spaces.Space, leading_dims: int, scale_images: bool) -> th.Tensor:
    """
    SB3's preprocessing of one observation (``preprocess_obs``) for any number of leading (time, batch) dimensions:
    Box as float (images scaled to [0, 1]), Discrete and MultiDiscrete one-hot encoded, MultiBinary as float.

    :param obs: (*leading, *stored shape)
    :param space: its observation space
    :param leading_dims: number of leading dimensions
    :param scale_images: the entry is a uint8 image Box to scale to [0, 1] (:func:`image_entries`)
    :return: (*leading, *shape) for Box, (*leading, features) otherwise
    """
    if isinstance(space, spaces.Box):
        # images: one new float tensor scaled in place (the values of ``obs.float() / 255``, one pass over them less)
        return obs.to(th.float32, copy=True).div_(255.0) if scale_images else obs.float()
    flat = obs.reshape(*obs.shape[:leading_dims], -1)
    if isinstance(space, spaces.Discrete):
        return F.one_hot(flat.long().squeeze(-1) - int(space.start), num_classes=int(space.n)).float()
    if isinstance(space, spaces.MultiDiscrete):
        columns = zip(flat.long().unbind(-1), space.nvec.reshape(-1), space.start.reshape(-1), strict=True)
        return th.cat([F.one_hot(column - int(start), num_classes=int(n)) for column, n, start in columns], -1).float()
    return flat.float()


def with_fused_step(optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any]) -> dict[str, Any]:
    """
    ``optimizer_kwargs`` plus ``fused=True`` for Adam/AdamW when the user chose no implementation: the fused step
    computes the same update in one pass per parameter (on CPU 3-4x faster than the default ``foreach`` step,
    about 8 ms of a default-size TD-MPC2 update). CPU support needs torch >= 2.4.

    :param optimizer_class: the optimizer class
    :param optimizer_kwargs: the user's optimizer arguments
    :return: the arguments to build the optimizer with
    """
    chosen = {"fused", "foreach", "differentiable"} & set(optimizer_kwargs)
    torch_version = tuple(int(part) for part in th.__version__.split("+")[0].split(".")[:2])
    is_adam = isinstance(optimizer_class, type) and issubclass(optimizer_class, th.optim.Adam | th.optim.AdamW)
    if chosen or not is_adam or torch_version < (2, 4):
        return optimizer_kwargs
    return {**optimizer_kwargs, "fused": True}


class PlanningProblem(NamedTuple):
    """What :func:`~sb3_tdmpc.common.planner.plan` gets for a batch of observations."""

    model: PlanningModel  # the world model as the planner calls it (multitask: conditioned on each env's task)
    z: th.Tensor  # latent state of each env, (n_envs, latent_dim)
    action_mask: th.Tensor | None  # multitask: 1 on the action entries of each env's task, (n_envs, action_dim)
    discount: th.Tensor | None  # multitask: the discount of each env's task, (n_envs,)
    episodic: th.Tensor | None = None  # multitask: whether each env's task ends at terminations, (n_envs,) bool


class PriorAction(NamedTuple):
    """The policy's own action at a batch of observations, for acting without planning (``mpc=False``)."""

    action: th.Tensor  # a sample with the policy's exploration, in [-1, 1], (n, action_dim)
    mean: th.Tensor  # the deterministic action, in [-1, 1], (n, action_dim)
    std: th.Tensor  # its spread, bounded like the planner's std: stored as the planner statistics, (n, action_dim)


def check_finite_observation(observation: np.ndarray | dict[str, np.ndarray]) -> None:
    """
    Refuse NaN or infinite observations: a world model encodes them into a latent of NaN, and planning on it returns
    an action that looks valid (the planner's fallback) but means nothing.

    :param observation: the observation(s) given to ``predict`` (an array, or a dict of arrays)
    """
    values = observation.items() if isinstance(observation, dict) else [("", observation)]
    for key, value in values:
        array = np.asarray(value)
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            where = f" (key {key!r})" if key else ""
            raise ValueError(
                f"predict() got an observation{where} with NaN or infinite values, at index "
                f"{np.argwhere(~np.isfinite(array))[0].tolist()}: check the env (VecCheckNan finds where they appear) "
                "or normalize the observations (VecNormalize)."
            )


class PlanningPolicy(BasePolicy):
    """
    Base of the TD-MPC family's policies: a latent world model (``world_model``, with ``encode`` and the planner's
    :class:`~sb3_tdmpc.common.planner.PlanningModel` interface) planned over by
    :func:`~sb3_tdmpc.common.planner.plan`. ``predict`` plans one action per environment; the state it returns is
    the warm-start mean of every environment (n_envs, horizon, action_dim), reset to zeros where ``episode_start`` is
    true; with ``mpc=False`` it acts with the world model's policy alone (:meth:`prior_action`). Subclasses build
    ``world_model``, ``planner_config``, ``optimizer`` and ``pi_optimizer``, define :meth:`prior_action`, and keep every
    constructor argument as the attribute of the same name (``policy.save()`` stores them to rebuild the policy).
    """

    policy_name: ClassVar[str] = "MlpPolicy"
    # Named in the error messages.
    algorithm_name: ClassVar[str] = "TDMPC2"
    world_model: nn.Module
    planner_config: MPPIConfig
    # Horizon and std floor of the next plans (None: the planner config's); TD-MPC's schedules set them.
    planning_horizon: int | None = None
    planning_min_std: float | None = None
    # compile: the compiled plan and update (the algorithm sets them), None when eager.
    whole_graphs: "WholeGraphs | None" = None

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        # Per observation entry, whether it is an image and whether preprocessing scales it (decided outside any graph).
        self.image_entries = image_entries(self.observation_space)
        self.scaled_images = {key: image and self.normalize_images for key, image in self.image_entries.items()}

    @property
    def precision(self) -> str:
        """The dtype of the world model's matrix products, "float32", "bfloat16" or "bfloat16-simulated"."""
        return self.world_model.precision

    def _get_constructor_parameters(self) -> dict[str, Any]:
        """The constructor arguments both algorithms' policies share (the planner settings as a dict)."""
        data = super()._get_constructor_parameters()
        data.update(
            lr_schedule=self._dummy_schedule,
            planner_config=dataclasses.asdict(self.planner_config),
            precision=self.precision,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def set_precision(self, precision: str) -> None:
        """
        Set the dtype of the world model's matrix products.

        :param precision: "float32", "bfloat16" or "bfloat16-simulated"
        """
        self.world_model.set_precision(precision)

    def preprocess(self, obs: PyTorchObs, leading_dims: int = 1) -> PyTorchObs:
        """
        Observations as float tensors, the way SB3 preprocesses them (:func:`preprocess_entry`).

        :param obs: observations with ``leading_dims`` leading dimensions (a dict of them for Dict spaces)
        :param leading_dims: 1 for a batch (n_envs, ...), 2 for the replay windows (H + 1, B, ...)
        """
        if isinstance(obs, dict):
            return {
                key: preprocess_entry(value, self.observation_space[key], leading_dims, self.scaled_images[key])
                for key, value in obs.items()
            }
        return preprocess_entry(obs, self.observation_space, leading_dims, self.scaled_images[""])

    def plan(self, obs: PyTorchObs, warm_start_mean: th.Tensor, explore: bool, deterministic: bool = False) -> Plan:
        """
        Plan one action per environment.

        :param obs: batched observations as tensors on the policy's device
        :param warm_start_mean: (n_envs, horizon, action_dim) initial MPPI mean, in [-1, 1]
        :param explore: add the planner's exploration noise (training)
        :param deterministic: plan with a fixed random stream, so the same observation and state give the same action
        :return: the plan; actions in [-1, 1]
        """
        if self.whole_graphs is not None:
            return self._plan_through_graph(obs, warm_start_mean, explore, deterministic)
        generator = None
        if deterministic:
            generator = th.Generator(device=self.device)
            generator.manual_seed(0)
        with th.no_grad(), reuse_weight_casts():  # the weights are fixed during one planning call
            problem = self.planning_problem(obs)
            return plan(
                problem.model,
                problem.z,
                warm_start_mean.to(self.device),
                self.planner_config,
                explore,
                generator,
                horizon=self.planning_horizon,
                min_std=self.planning_min_std,
                action_mask=problem.action_mask,
                discount=problem.discount,
                episodic=problem.episodic,
            )

    def graph_plan(self, obs: PyTorchObs, warm_start_mean: th.Tensor, min_std: th.Tensor, explore: th.Tensor) -> th.Tensor:
        """
        The plan as its compiled graph runs it (``compile``, see :mod:`~sb3_tdmpc.common.graphs`): the global random
        stream, the std floor as a tensor.

        :param obs: batched observations as tensors on the policy's device
        :param warm_start_mean: (n_envs, horizon, action_dim) initial mean
        :param min_std: 0-dim, the std floor of this plan
        :param explore: 0-dim, 1 to add the planner's exploration noise ``std * N(0, 1)`` (drawn either way, so that
            acting and evaluating share one graph)
        :return: the action, mean, std and next warm start of every env in one tensor, (n_envs, (3 + horizon) *
            action_dim) (:meth:`plan` unpacks it)
        """
        problem = self.planning_problem(obs)
        result = plan(
            problem.model,
            problem.z,
            warm_start_mean,
            self.planner_config,
            False,
            None,
            horizon=self.planning_horizon,
            min_std=min_std,
            action_mask=problem.action_mask,
            discount=problem.discount,
            episodic=problem.episodic,
        )
        # the planner's exploration (its planned actions lie in [-1, 1]: clamping them again changes nothing)
        noise = th.randn(result.action.shape, device=result.action.device, dtype=result.action.dtype)
        action = (result.action + explore * result.std * noise).clamp(-1, 1)
        return th.cat([action, result.mean, result.std, result.warm_start_mean.flatten(1)], dim=1)

    def _plan_through_graph(self, obs: PyTorchObs, warm_start_mean: th.Tensor, explore: bool, deterministic: bool) -> Plan:
        """:meth:`plan` through the compiled graph (deterministic: the global random stream seeded with 0 for the call)."""
        config = self.planner_config
        min_std = config.min_std if self.planning_min_std is None else self.planning_min_std
        if not 0 < min_std <= config.max_std:
            raise ValueError(f"Need 0 < min_std ({min_std}) <= max_std ({config.max_std}).")
        warm_start_mean = warm_start_mean.to(self.device)
        floor = th.full((), float(min_std), device=self.device)
        with contextlib.ExitStack() as stack:
            stack.enter_context(th.no_grad())
            if deterministic:
                stack.enter_context(th.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []))
                th.manual_seed(0)
            flag = th.full((), float(explore), device=self.device)
            packed = self.whole_graphs.plan(obs, warm_start_mean, floor, flag)  # type: ignore[union-attr]
        n_envs, steps, action_dim = warm_start_mean.shape
        return Plan(
            action=packed[:, :action_dim],
            warm_start_mean=packed[:, 3 * action_dim :].view(n_envs, steps, action_dim),
            mean=packed[:, action_dim : 2 * action_dim],
            std=packed[:, 2 * action_dim : 3 * action_dim],
        )

    def planning_problem(self, obs: PyTorchObs) -> PlanningProblem:
        """
        :param obs: batched observations as tensors on the policy's device
        :return: the world model, the latent of every env, no action masks nor per-env discounts (single-task)
        """
        z = self.world_model.encode(self.preprocess(obs))
        return PlanningProblem(self.world_model, z, None, None)  # type: ignore[arg-type]

    def prior_action(self, obs: PyTorchObs) -> PriorAction:
        """
        The world model's policy at the observations, without planning.

        :param obs: batched observations as tensors on the policy's device
        :return: a sample, the deterministic action and the spread (:class:`PriorAction`)
        """
        raise NotImplementedError

    def initial_state(self, n_envs: int) -> np.ndarray:
        """Warm-start means of ``n_envs`` environments at episode start (zeros)."""
        return np.zeros((n_envs, self.planner_config.horizon, self.world_model.action_dim), dtype=np.float32)

    def warm_start_from_state(self, state: Any, n_envs: int, episode_start: np.ndarray | None) -> th.Tensor:
        """Validate the ``state`` passed to ``predict`` and zero the rows of environments that start an episode."""
        expected = (n_envs, self.planner_config.horizon, self.world_model.action_dim)
        if state is None:
            warm_start = self.initial_state(n_envs)
        else:
            warm_start = np.array(state, dtype=np.float32)
            if warm_start.shape != expected:
                raise ValueError(
                    f"{self.algorithm_name} predict: state has shape {np.shape(state)}, expected {expected} (n_envs, "
                    "horizon, action_dim): pass back the state returned by the previous predict call, or None at the "
                    "start."
                )
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape[0] != n_envs:
                raise ValueError(
                    f"{self.algorithm_name} predict: episode_start has {starts.shape[0]} entries for {n_envs} "
                    "observation(s): pass one flag per env (e.g. the `dones` of the last VecEnv step), or None."
                )
            warm_start[starts] = 0.0
        return th.as_tensor(warm_start, device=self.device)

    def _prepare_predict(
        self, observation: np.ndarray | dict[str, np.ndarray], state: np.ndarray | None, episode_start: np.ndarray | None
    ) -> tuple[PyTorchObs, bool, th.Tensor]:
        """
        :return: the observations as tensors, whether they were batched, and the checked warm start of every env
        """
        self.set_training_mode(False)
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got an (obs, info) tuple: pass the observation only (Gymnasium's reset returns obs, info)."
            )
        check_finite_observation(observation)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        first = next(iter(obs_tensor.values())) if isinstance(obs_tensor, dict) else obs_tensor
        return obs_tensor, vectorized_env, self.warm_start_from_state(state, first.shape[0], episode_start)

    def _env_actions(self, action: th.Tensor, vectorized_env: bool) -> np.ndarray:
        """Actions in [-1, 1] rescaled to the action space's bounds, unbatched for a single observation."""
        actions = self.unscale_action(action.cpu().numpy().reshape(-1, *self.action_space.shape))  # type: ignore[misc]
        return actions if vectorized_env else actions.squeeze(axis=0)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        mpc: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Plan actions (MPPI, or CEM), or act with the world model's policy alone.

        :param observation: observation(s), single or batched
        :param state: warm-start means returned by the previous call (None at the start)
        :param episode_start: which environments start a new episode (their warm start is reset)
        :param deterministic: evaluation mode: no exploration noise and a fixed random stream; without planning, the
            policy's deterministic action instead of a sample
        :param mpc: plan (True), or act with the policy alone (False: no planning, so no planner time). The ``state``
            is checked either way; without planning the returned state is zeros of the same shape (the warm start of a
            fresh episode, as no plan was made), so callers pass it back unchanged whichever way they act
        :return: actions in the action space's bounds, and the next state (n_envs, horizon, action_dim)
        """
        obs_tensor, vectorized_env, warm_start = self._prepare_predict(observation, state, episode_start)
        if not mpc:
            prior = self.prior_action(obs_tensor)
            action = prior.mean if deterministic else prior.action
            return self._env_actions(action, vectorized_env), th.zeros_like(warm_start).cpu().numpy()
        result = self.plan(obs_tensor, warm_start, explore=not deterministic, deterministic=deterministic)
        return self._env_actions(result.action, vectorized_env), result.warm_start_mean.cpu().numpy()

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        first = next(iter(observation.values())) if isinstance(observation, dict) else observation
        warm_start = th.zeros(first.shape[0], self.planner_config.horizon, self.world_model.action_dim, device=self.device)
        return self.plan(observation, warm_start, explore=not deterministic, deterministic=deterministic).action

    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic)
