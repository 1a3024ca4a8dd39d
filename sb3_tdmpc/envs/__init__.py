"""
Gymnasium ids for the TD-MPC2 paper's benchmark protocol.

- ``dmc/<domain>-<task>-v0`` (``dmc/walker-walk-v0``, ``dmc/cup-catch-v0``, ``dmc/cartpole-balance-sparse-v0``):
  DeepMind Control Suite through shimmy, Dict observation flattened to float32, action repeat 2,
  500 agent steps (1000 simulator steps) per episode.
- ``dmc/<domain>-<task>-pixels-v0`` (``dmc/walker-walk-pixels-v0``): the same tasks observed from pixels, at the
  TD-MPC2 paper's protocol: 64x64 RGB frames (rendered with ``MUJOCO_GL=egl`` on headless machines), the last 3 stacked
  channel-first as uint8 ``(9, 64, 64)``, action repeat 2; ``render_size``, ``frame_stack``, ``camera_id`` and
  ``action_repeat`` are env kwargs (TD-MPC's protocol: ``render_size=84`` at its per-domain action repeat).
- ``mw/<task>-v3`` (``mw/reach-v3``, ``mw/pick-place-v3``): Meta-World v3 MT1, goal observable,
  action repeat 2, 100 agent steps per episode, ``info["is_success"]`` from ``info["success"]``.
- ``mt/<group>-v<n>`` (``mt/dmc-cartpole-v0``, ``mt/mw-mt10-v3``): a group of the above run as one VecEnv, a column
  per task, built by :func:`make_multitask_vec_env` (``sb3_tdmpc.envs.multitask``) or by the zoo's train command;
  ``mt/mw-mt10-v3`` takes its ten tasks and their goals from ``metaworld.MT10``.

The task part of an id is the task name of the paper's results (``walker-walk``, ``mw-reach``),
see :func:`paper_task_name`. Registering is cheap: dm_control and metaworld (``pip install sb3-tdmpc[envs]``)
are only imported when an env is built.
"""

import re

from gymnasium.envs.registration import register, registry

from sb3_tdmpc.envs.multitask import MULTITASK_GROUPS, MultitaskVecEnv, make_multitask_vec_env
from sb3_tdmpc.envs.wrappers import ActionRepeat, MetaWorldAdapter, PixelObservation

# Paper task name -> (dm_control domain, task): the paper's DMControl tasks that ship with dm_control.
# All of them end after 1000 simulator steps (tested), i.e. 500 agent steps with action repeat 2.
DMC_TASKS: dict[str, tuple[str, str]] = {
    "acrobot-swingup": ("acrobot", "swingup"),
    "cartpole-balance": ("cartpole", "balance"),
    "cartpole-balance-sparse": ("cartpole", "balance_sparse"),
    "cartpole-swingup": ("cartpole", "swingup"),
    "cartpole-swingup-sparse": ("cartpole", "swingup_sparse"),
    "cheetah-run": ("cheetah", "run"),
    "cup-catch": ("ball_in_cup", "catch"),
    "dog-run": ("dog", "run"),
    "dog-stand": ("dog", "stand"),
    "dog-trot": ("dog", "trot"),
    "dog-walk": ("dog", "walk"),
    "finger-spin": ("finger", "spin"),
    "finger-turn-easy": ("finger", "turn_easy"),
    "finger-turn-hard": ("finger", "turn_hard"),
    "fish-swim": ("fish", "swim"),
    "hopper-hop": ("hopper", "hop"),
    "hopper-stand": ("hopper", "stand"),
    "humanoid-run": ("humanoid", "run"),
    "humanoid-stand": ("humanoid", "stand"),
    "humanoid-walk": ("humanoid", "walk"),
    "pendulum-swingup": ("pendulum", "swingup"),
    "quadruped-run": ("quadruped", "run"),
    "quadruped-walk": ("quadruped", "walk"),
    "reacher-easy": ("reacher", "easy"),
    "reacher-hard": ("reacher", "hard"),
    "walker-run": ("walker", "run"),
    "walker-stand": ("walker", "stand"),
    "walker-walk": ("walker", "walk"),
}

# The 50 Meta-World v3 tasks (metaworld.env_dict.ALL_V3_ENVIRONMENTS, without the "-v3" suffix).
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly",
    "basketball",
    "bin-picking",
    "box-close",
    "button-press",
    "button-press-topdown",
    "button-press-topdown-wall",
    "button-press-wall",
    "coffee-button",
    "coffee-pull",
    "coffee-push",
    "dial-turn",
    "disassemble",
    "door-close",
    "door-lock",
    "door-open",
    "door-unlock",
    "drawer-close",
    "drawer-open",
    "faucet-close",
    "faucet-open",
    "hammer",
    "hand-insert",
    "handle-press",
    "handle-press-side",
    "handle-pull",
    "handle-pull-side",
    "lever-pull",
    "peg-insert-side",
    "peg-unplug-side",
    "pick-out-of-hole",
    "pick-place",
    "pick-place-wall",
    "plate-slide",
    "plate-slide-back",
    "plate-slide-back-side",
    "plate-slide-side",
    "push",
    "push-back",
    "push-wall",
    "reach",
    "reach-wall",
    "shelf-place",
    "soccer",
    "stick-pull",
    "stick-push",
    "sweep",
    "sweep-into",
    "window-close",
    "window-open",
)

DMC_EPISODE_STEPS = 500
METAWORLD_EPISODE_STEPS = 100


def dmc_id(task: str) -> str:
    """
    :param task: paper task name, e.g. ``"walker-walk"``
    :return: the registered id, e.g. ``"dmc/walker-walk-v0"``
    """
    return f"dmc/{task}-v0"


def dmc_pixels_id(task: str) -> str:
    """
    :param task: paper task name, e.g. ``"walker-walk"``
    :return: the registered id of the task from pixels, e.g. ``"dmc/walker-walk-pixels-v0"``
    """
    return f"dmc/{task}-pixels-v0"


def metaworld_id(task: str) -> str:
    """
    :param task: Meta-World task name without version, e.g. ``"reach"``
    :return: the registered id, e.g. ``"mw/reach-v3"``
    """
    return f"mw/{task}-v3"


def registered_env_ids() -> list[str]:
    """
    :return: every single-task id with state observations that :func:`register_envs` registers (the pixel ids are
        :func:`pixel_env_ids`, the ``mt/`` groups are in MULTITASK_GROUPS)
    """
    return [dmc_id(task) for task in DMC_TASKS] + [metaworld_id(task) for task in METAWORLD_TASKS]


def pixel_env_ids() -> list[str]:
    """:return: the ``dmc/<task>-pixels-v0`` ids that :func:`register_envs` registers, one per DMControl task"""
    return [dmc_pixels_id(task) for task in DMC_TASKS]


def paper_task_name(env_id: str) -> str | None:
    """
    Name of the task in the published TD-MPC2 results (``<algo>/<task>.csv``).

    :param env_id: a Gymnasium id, e.g. ``"dmc/walker-walk-v0"`` or ``"mw/reach-v3"``
    :return: ``"walker-walk"``, ``"mw-reach"``, or None when the id is not one of ours; a pixel id keeps its suffix
        (``"walker-walk-pixels"``: TD-MPC2's published pixel curves are ``tdmpc2/<task>-pixels.csv``)
    """
    match = re.fullmatch(r"(dmc|mw)/(.+)-v\d+", env_id)
    if match is None:
        return None
    suite, task = match.groups()
    return task if suite == "dmc" else f"mw-{task}"


def register_envs() -> None:
    """
    Register the ``dmc/...`` and ``mw/...`` ids in Gymnasium's registry, and the ``mt/...`` task groups (whose
    entry point only says how to build them: a group is a VecEnv, see :func:`make_multitask_vec_env`).

    Idempotent (ids already registered are left alone) and cheap: entry points are strings,
    so neither dm_control nor metaworld is imported here.
    """
    for task, (domain, dm_task) in DMC_TASKS.items():
        if dmc_id(task) not in registry:
            register(
                id=dmc_id(task),
                entry_point="sb3_tdmpc.envs.dmc:make_dmc_env",
                max_episode_steps=DMC_EPISODE_STEPS,
                kwargs={"domain": domain, "task": dm_task},
            )
        if dmc_pixels_id(task) not in registry:
            register(
                id=dmc_pixels_id(task),
                entry_point="sb3_tdmpc.envs.dmc:make_dmc_pixels_env",
                max_episode_steps=DMC_EPISODE_STEPS,
                kwargs={"domain": domain, "task": dm_task},
            )
    for task in METAWORLD_TASKS:
        if metaworld_id(task) not in registry:
            register(
                id=metaworld_id(task),
                entry_point="sb3_tdmpc.envs.meta_world:make_metaworld_env",
                max_episode_steps=METAWORLD_EPISODE_STEPS,
                kwargs={"task": f"{task}-v3", "episode_steps": METAWORLD_EPISODE_STEPS},
            )
    for group in MULTITASK_GROUPS:
        if group not in registry:
            register(id=group, entry_point="sb3_tdmpc.envs.multitask:refuse_single_env", kwargs={"group": group})


register_envs()

__all__ = [
    "DMC_TASKS",
    "METAWORLD_TASKS",
    "MULTITASK_GROUPS",
    "ActionRepeat",
    "MetaWorldAdapter",
    "MultitaskVecEnv",
    "PixelObservation",
    "dmc_id",
    "dmc_pixels_id",
    "make_multitask_vec_env",
    "metaworld_id",
    "paper_task_name",
    "pixel_env_ids",
    "register_envs",
    "registered_env_ids",
]
