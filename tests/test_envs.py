"""The paper-protocol env ids of ``sb3_tdmpc.envs``: cheap registration, construction, protocol details."""

import importlib.util
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import sb3_tdmpc.envs as tdmpc_envs
from sb3_tdmpc.envs import ActionRepeat, paper_task_name, register_envs, registered_env_ids

os.environ.setdefault("MUJOCO_GL", "egl")

HAS_DMC = importlib.util.find_spec("dm_control") is not None and importlib.util.find_spec("shimmy") is not None
HAS_METAWORLD = importlib.util.find_spec("metaworld") is not None
needs_dmc = pytest.mark.skipif(not HAS_DMC, reason="dm_control/shimmy not installed (pip install sb3-tdmpc[envs])")
needs_metaworld = pytest.mark.skipif(not HAS_METAWORLD, reason="metaworld not installed (pip install sb3-tdmpc[envs])")

# The ids the zoo yml files use; the other registered ids are checked by the slow test.
YML_DMC_TASKS = [
    "cartpole-swingup",
    "cartpole-balance",
    "pendulum-swingup",
    "acrobot-swingup",
    "reacher-easy",
    "reacher-hard",
    "finger-spin",
    "cup-catch",
    "walker-stand",
    "walker-walk",
    "walker-run",
    "cheetah-run",
    "hopper-stand",
    "hopper-hop",
    "quadruped-walk",
    "humanoid-walk",
    "dog-run",
]
YML_METAWORLD_TASKS = ["reach", "push", "pick-place", "door-open", "drawer-close", "button-press", "window-open", "assembly"]


class CountingEnv(gym.Env):
    """Reward 1 per step, terminates after ``terminate_after`` steps."""

    observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def __init__(self, terminate_after: int = 5):
        self.terminate_after = terminate_after
        self.n_steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.n_steps = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.n_steps += 1
        return np.full(1, self.n_steps, dtype=np.float32), 1.0, self.n_steps >= self.terminate_after, False, {}


def check_steps(env_id: str, n_steps: int = 3) -> gym.Env:
    env = gym.make(env_id)
    assert isinstance(env.observation_space, spaces.Box) and env.observation_space.dtype == np.float32
    assert isinstance(env.action_space, spaces.Box) and env.action_space.dtype == np.float32
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
    env.action_space.seed(0)
    for _ in range(n_steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
        assert np.isfinite(float(reward)) and not terminated and not truncated
    return env


def test_action_repeat_sums_rewards_and_stops_at_episode_end():
    env = ActionRepeat(CountingEnv(terminate_after=5), n_repeats=2)
    env.reset()
    assert env.step(env.action_space.sample())[1:3] == (2.0, False)
    assert env.step(env.action_space.sample())[1:3] == (2.0, False)
    obs, reward, terminated, _, _ = env.step(env.action_space.sample())
    # Only one inner step was left before termination.
    assert (obs[0], reward, terminated) == (5.0, 1.0, True)
    with pytest.raises(ValueError):
        ActionRepeat(CountingEnv(), n_repeats=0)


def test_register_is_idempotent_and_cheap():
    register_envs()
    register_envs()
    assert set(registered_env_ids()) <= set(gym.registry)
    assert len(registered_env_ids()) == len(set(registered_env_ids())) == len(tdmpc_envs.DMC_TASKS) + 50
    # Registering must not import the optional simulators.
    code = "import sys, sb3_tdmpc.envs as e; e.register_envs(); print('dm_control' in sys.modules, 'metaworld' in sys.modules)"
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert output.split() == ["False", "False"]


def test_paper_task_names():
    assert paper_task_name("dmc/walker-walk-v0") == "walker-walk"
    assert paper_task_name("dmc/cartpole-balance-sparse-v0") == "cartpole-balance-sparse"
    assert paper_task_name("mw/pick-place-v3") == "mw-pick-place"
    assert paper_task_name("HalfCheetah-v5") is None
    assert paper_task_name("dm_control/walker-walk-v0") is None


@pytest.mark.parametrize(
    ("blocked", "env_id"),
    [("dm_control", "dmc/walker-walk-v0"), ("shimmy", "dmc/walker-walk-v0"), ("metaworld", "mw/reach-v3")],
)
def test_missing_extra_names_the_install_command(blocked: str, env_id: str):
    code = f"import sys; sys.modules[{blocked!r}] = None\nimport gymnasium as gym, sb3_tdmpc.envs\ngym.make({env_id!r})"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode != 0
    assert "ModuleNotFoundError" in result.stderr and "pip install sb3-tdmpc[envs]" in result.stderr


@needs_dmc
@pytest.mark.parametrize("task", YML_DMC_TASKS)
def test_dmc_env_constructs_and_steps(task: str):
    env = check_steps(tdmpc_envs.dmc_id(task))
    assert env.spec is not None and env.spec.max_episode_steps == 500
    env.close()


@needs_metaworld
@pytest.mark.parametrize("task", YML_METAWORLD_TASKS)
def test_metaworld_env_constructs_and_steps(task: str):
    env = gym.make(tdmpc_envs.metaworld_id(task))
    env.reset(seed=0)
    info = env.step(env.action_space.sample())[-1]
    assert isinstance(info["is_success"], bool) and info["is_success"] == bool(info["success"])
    assert env.spec is not None and env.spec.max_episode_steps == 100
    env.close()


@needs_dmc
def test_dmc_protocol_500_agent_steps_with_action_repeat_2():
    from stable_baselines3.common.env_checker import check_env

    env = gym.make("dmc/cartpole-swingup-v0")
    check_env(env, skip_render_check=True)
    # The raw suite reward summed over both simulator steps: the agent step reward is in [0, 2].
    env.reset(seed=0)
    n_steps, episode_return = 0, 0.0
    while True:
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert 0.0 <= reward <= 2.0
        n_steps, episode_return = n_steps + 1, episode_return + reward
        if terminated or truncated:
            break
    assert (n_steps, terminated, truncated) == (500, False, True)
    assert 0.0 <= episode_return <= 1000.0
    assert env.unwrapped._env.physics.data.time == pytest.approx(1000 * env.unwrapped._env.control_timestep())
    env.close()


@needs_dmc
@needs_metaworld
@pytest.mark.parametrize(("env_id", "episode_steps"), [("dmc/walker-walk-v0", 500), ("mw/reach-v3", 100)])
def test_vec_env_reports_our_spec(env_id: str, episode_steps: int):
    # TDMPC2 derives its discount and seed steps from the spec's id and time limit.
    from stable_baselines3.common.env_util import make_vec_env

    vec_env = make_vec_env(env_id, n_envs=1)
    spec = vec_env.get_attr("spec", indices=[0])[0]
    assert (spec.id, spec.max_episode_steps) == (env_id, episode_steps)
    vec_env.close()


@needs_dmc
def test_dmc_seeding_is_reproducible():
    env = gym.make("dmc/walker-walk-v0")
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    env.close()


@needs_metaworld
def test_metaworld_protocol_100_agent_steps():
    env = gym.make("mw/reach-v3")
    env.reset(seed=0)
    n_steps = 0
    while True:
        *_, terminated, truncated, info = env.step(env.action_space.sample())
        n_steps += 1
        if terminated or truncated:
            break
    assert (n_steps, terminated, truncated) == (100, False, True)
    assert "is_success" in info
    # 200 simulator steps (action repeat 2).
    assert env.unwrapped.curr_path_length == 200
    env.close()


@pytest.mark.slow
@pytest.mark.skipif(not (HAS_DMC and HAS_METAWORLD), reason="needs pip install sb3-tdmpc[envs]")
@pytest.mark.parametrize("env_id", registered_env_ids())
def test_every_registered_env_constructs_and_steps(env_id: str):
    check_steps(env_id).close()


@needs_metaworld
def test_mt10_group_takes_its_tasks_and_goals_from_metaworld_s_benchmark():
    import metaworld

    from sb3_tdmpc.envs import MULTITASK_GROUPS
    from sb3_tdmpc.envs.meta_world import multitask_benchmark
    from sb3_tdmpc.envs.multitask import group_env_kwargs

    benchmark = multitask_benchmark("MT10", 0)
    group = MULTITASK_GROUPS["mt/mw-mt10-v3"]
    assert [tdmpc_envs.metaworld_id(name.removesuffix("-v3")) for name in benchmark.train_classes] == list(group)
    kwargs = group_env_kwargs("mt/mw-mt10-v3", {"seed": 0})["mw/push-v3"]
    assert kwargs == {"benchmark": "MT10", "seed": 0}
    env = gym.make("mw/push-v3", **kwargs)
    inner = env
    while not isinstance(inner, metaworld.RandomTaskSelectWrapper):
        inner = inner.env
    assert inner.tasks == [task for task in benchmark.train_tasks if task.env_name == "push-v3"] and len(inner.tasks) == 50
    obs, _ = env.reset(seed=0)
    assert obs.shape == (39,) and obs.dtype == np.float32 and np.any(obs[-3:] != 0)  # the goal is observable
    for step in range(1, 101):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert "is_success" in info and not terminated
        assert truncated == (step == 100)
    with pytest.raises(ValueError, match="not a task of Meta-World MT10"):
        gym.make("mw/assembly-v3", benchmark="MT10", seed=0)
    with pytest.raises(ValueError, match="benchmark='MT3'"):
        gym.make("mw/reach-v3", benchmark="MT3")
