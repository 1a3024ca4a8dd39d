# SAC in RL Baselines3 Zoo format, for the same env ids as tdmpc2.yml (python -m sb3_tdmpc.train --algo sac).
# Values come from rl_zoo3's hyperparams/sac.yml where the zoo has them (its v4 MuJoCo and v1 Fetch entries
# are used for the v5 / v4 ids); elsewhere SB3's SAC defaults with the same budget as tdmpc2.yml.
# There is no 'default' entry on purpose: an env without an entry is an error, not a silent guess.

# === Gymnasium classic control and MuJoCo ===

# rl_zoo3 sac.yml Pendulum-v1
Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3

# rl_zoo3 sac.yml HalfCheetah-v4 (&mujoco-defaults); the zoo has no InvertedPendulum entry for SAC.
InvertedPendulum-v5:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_starts: 10000

HalfCheetah-v5: &mujoco-defaults
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000

Hopper-v5:
  <<: *mujoco-defaults

Walker2d-v5:
  <<: *mujoco-defaults

Ant-v5:
  <<: *mujoco-defaults

Humanoid-v5:
  <<: *mujoco-defaults
  n_timesteps: !!float 2e6

# === DeepMind Control Suite (sb3_tdmpc.envs: action repeat 2, 500 agent steps per episode) ===
# Not in the zoo: SB3 SAC defaults.

dmc/cartpole-swingup-v0: &dmc-defaults
  n_timesteps: !!float 4e6
  policy: 'MlpPolicy'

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
# Not in the zoo: SB3 SAC defaults with SB3's CnnPolicy, on the same env and budget as tdmpc2.yml. SB3's ReplayBuffer
# stores each observation and next observation whole (73.7 kB per transition): 100k transitions take 7.4 GB.

dmc/cartpole-swingup-pixels-v0: &dmc-pixels-defaults
  n_timesteps: 250000
  policy: 'CnnPolicy'
  buffer_size: 100000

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
# Not in the zoo: SB3 SAC defaults.

mw/reach-v3: &mw-defaults
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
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

# === Gymnasium-Robotics (imported on demand; Dict observations, HER as in the zoo) ===

# rl_zoo3 sac.yml FetchReach-v1
FetchReach-v4:
  n_timesteps: !!float 20000
  policy: 'MultiInputPolicy'
  buffer_size: 1000000
  ent_coef: 'auto'
  batch_size: 256
  gamma: 0.95
  learning_rate: 0.001
  learning_starts: 1000
  normalize: True
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(
    goal_selection_strategy='future',
    n_sampled_goal=4
  )"
  policy_kwargs: "dict(net_arch=[64, 64])"
  monitor_kwargs: "dict(info_keywords=('is_success',))"

# rl_zoo3 sac.yml has no FetchPush entry: the zoo's HER settings for FetchPush-v1 (tqc.yml, SAC-compatible).
FetchPush-v4:
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  buffer_size: 1000000
  batch_size: 2048
  gamma: 0.95
  learning_rate: !!float 1e-3
  tau: 0.05
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(
    goal_selection_strategy='future',
    n_sampled_goal=4,
  )"
  policy_kwargs: "dict(net_arch=[512, 512, 512], n_critics=2)"
  monitor_kwargs: "dict(info_keywords=('is_success',))"

# === Task groups (sb3_tdmpc.envs.MULTITASK_GROUPS: one VecEnv, n_envs columns per task) ===
# Not in the zoo: SB3 SAC defaults, the task one-hot encoded by MultiInputPolicy.

mt/dmc-cartpole-v0: &mt-defaults
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'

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
