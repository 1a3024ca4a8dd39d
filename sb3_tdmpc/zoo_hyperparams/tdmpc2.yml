# TD-MPC2 in RL Baselines3 Zoo format (python -m sb3_tdmpc.train --algo tdmpc2 --env <id>).
# TD-MPC2 uses one set of hyperparameters for every task: the TDMPC2 class defaults are the published ones
# (5M-parameter model, horizon 3, MPPI 6 iterations x 512 samples, discount and seed steps derived from the
# episode length). Entries set the training budget, the policy, and the settings the paper's protocol fixes.
# There is no 'default' entry on purpose: an env without an entry is an error, not a silent guess.
# n_timesteps are agent steps; DMControl/Meta-World budgets match the published curves.

# === Gymnasium classic control and MuJoCo ===

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'

# On Gymnasium MuJoCo tasks gamma="auto" and rho="auto" resolve to the official code's 0.99 cap and rho 0.7.
InvertedPendulum-v5: &mujoco-defaults
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'

HalfCheetah-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e6

Hopper-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e6

Walker2d-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e6

Ant-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 1e6

Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

# === DeepMind Control Suite (sb3_tdmpc.envs: action repeat 2, 500 agent steps per episode) ===
# Episodes only end by time limit (paper protocol): no termination head.

dmc/cartpole-swingup-v0: &dmc-defaults
  n_timesteps: !!float 4e6
  policy: 'MlpPolicy'
  episodic: False

dmc/cartpole-balance-v0:
  <<: *dmc-defaults

dmc/pendulum-swingup-v0:
  <<: *dmc-defaults

dmc/acrobot-swingup-v0:
  <<: *dmc-defaults

dmc/reacher-easy-v0:
  <<: *dmc-defaults

dmc/reacher-hard-v0:
  <<: *dmc-defaults

dmc/finger-spin-v0:
  <<: *dmc-defaults

dmc/cup-catch-v0:
  <<: *dmc-defaults

dmc/walker-stand-v0:
  <<: *dmc-defaults

dmc/walker-walk-v0:
  <<: *dmc-defaults

dmc/walker-run-v0:
  <<: *dmc-defaults

dmc/cheetah-run-v0:
  <<: *dmc-defaults

dmc/hopper-stand-v0:
  <<: *dmc-defaults

dmc/hopper-hop-v0:
  <<: *dmc-defaults

dmc/quadruped-walk-v0:
  <<: *dmc-defaults

dmc/humanoid-walk-v0: &dmc-long-defaults
  <<: *dmc-defaults
  n_timesteps: !!float 14e6

dmc/dog-run-v0:
  <<: *dmc-long-defaults

# === DeepMind Control Suite from pixels (sb3_tdmpc.envs: 64x64 RGB, the last 3 frames stacked, action repeat 2) ===
# The six DMControl-100k tasks, which both papers report from pixels, at 500k environment steps (the usual visual
# DMControl budget, and the official TD-MPC code's). The replay buffer stores each frame once
# (ImageSequenceReplayBuffer, chosen for uint8 images) and holds the whole run: about 3.1 GB.

dmc/cartpole-swingup-pixels-v0: &dmc-pixels-defaults
  n_timesteps: 250000
  policy: 'CnnPolicy'
  episodic: False
  buffer_size: 250000

dmc/reacher-easy-pixels-v0:
  <<: *dmc-pixels-defaults

dmc/cup-catch-pixels-v0:
  <<: *dmc-pixels-defaults

dmc/finger-spin-pixels-v0:
  <<: *dmc-pixels-defaults

dmc/walker-walk-pixels-v0:
  <<: *dmc-pixels-defaults

dmc/cheetah-run-pixels-v0:
  <<: *dmc-pixels-defaults

# === Meta-World v3 MT1 (sb3_tdmpc.envs: action repeat 2, 100 agent steps, goal observable) ===

mw/reach-v3: &mw-defaults
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  episodic: False
  monitor_kwargs: "dict(info_keywords=('is_success',))"

mw/push-v3:
  <<: *mw-defaults

mw/pick-place-v3:
  <<: *mw-defaults

mw/door-open-v3:
  <<: *mw-defaults

mw/drawer-close-v3:
  <<: *mw-defaults

mw/button-press-v3:
  <<: *mw-defaults

mw/window-open-v3:
  <<: *mw-defaults

mw/assembly-v3:
  <<: *mw-defaults

# === Gymnasium-Robotics (imported on demand; Dict observations) ===

# Hindsight relabeling of whole windows, SB3's HER settings as sac.yml uses them for the same ids
# (-params "replay_buffer_kwargs:dict(n_sampled_goal=0)" trains without relabeling).
FetchReach-v4:
  n_timesteps: 20000
  policy: 'MultiInputPolicy'
  episodic: False
  replay_buffer_class: HerSequenceReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"
  monitor_kwargs: "dict(info_keywords=('is_success',))"

FetchPush-v4:
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  episodic: False
  replay_buffer_class: HerSequenceReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"
  monitor_kwargs: "dict(info_keywords=('is_success',))"

# === Task groups (sb3_tdmpc.envs.MULTITASK_GROUPS: one VecEnv, n_envs columns per task) ===
# The task index reaches the model as the Discrete "task" key of a Dict observation, from which TDMPC2 builds
# TD-MPC2's multitask model (multitask="auto": task embedding, action masks, per-task discounts; multitask: False
# gives one model that sees the task one-hot); budgets are totals over the tasks. Use an --eval-episodes multiple of
# the number of tasks.

mt/dmc-cartpole-v0: &mt-defaults
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  episodic: False

mt/dmc-walker-v0:
  <<: *mt-defaults
  n_timesteps: !!float 1.5e6

mt/dmc-mixed-v0:
  <<: *mt-defaults
  n_timesteps: !!float 2e6

# Meta-World MT10 (metaworld.MT10's tasks and goals; no published online budget: 1M steps per task)
mt/mw-mt10-v3:
  <<: *mt-defaults
  n_timesteps: !!float 1e7
  monitor_kwargs: "dict(info_keywords=('is_success',))"
