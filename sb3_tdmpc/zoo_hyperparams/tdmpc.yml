# TD-MPC (v1) in RL Baselines3 Zoo format (python -m sb3_tdmpc.train --algo tdmpc --env <id>), for the same env ids as
# tdmpc2.yml and sac.yml, with the same budgets (n_timesteps are agent steps).
# The TDMPC class defaults are the official code's cfgs/default.yaml (github.com/nicklashansen/tdmpc): latent 50,
# horizon 5 (scheduled from 1 over 25k steps), MPPI 6 iterations x (512 + 25 policy) samples with momentum 0.1,
# prioritized replay, seed steps "auto" (5000 for episodes of 500 steps or more, else 10 episodes, at least 1000).
# Entries add what the official cfgs/tasks/*.yaml change for a domain (humanoid: 12 iterations and latent 100;
# dog: 8 iterations, latent 100, batch 2048, learning rate 3e-4).
#
# Action repeat: the official code uses 8 on cartpole, 2 on walker, finger, humanoid and dog, and 4 on every other
# DMControl task (cfgs/tasks/default.yaml). The dmc/ ids fix action repeat 2 for every algorithm (the TD-MPC2 paper's
# protocol, under which the published curves that `compare` draws were run), so that tdmpc, tdmpc2 and sac see the
# same environment and their curves share the x axis. For the official repeat, pass it to the env, e.g.
#   python -m sb3_tdmpc.train --algo tdmpc --env dmc/cartpole-swingup-v0 --env-kwargs action_repeat:8
# (the suite's own limit of 1000 simulator steps then ends an episode after 125 agent steps).
# There is no 'default' entry on purpose: an env without an entry is an error, not a silent guess.

# === Gymnasium classic control and MuJoCo ===
# Not in the official code. TD-MPC has no termination head: terminations cut the TD target only.

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'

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
# Official action repeat in the comment after each id.

dmc/cartpole-swingup-v0: &dmc-defaults  # official: 8
  n_timesteps: !!float 4e6
  policy: 'MlpPolicy'

dmc/cartpole-balance-v0:  # official: 8
  <<: *dmc-defaults

dmc/pendulum-swingup-v0:  # official: 4
  <<: *dmc-defaults

dmc/acrobot-swingup-v0:  # official: 4
  <<: *dmc-defaults

dmc/reacher-easy-v0:  # official: 4
  <<: *dmc-defaults

dmc/reacher-hard-v0:  # official: 4
  <<: *dmc-defaults

dmc/finger-spin-v0:  # official: 2
  <<: *dmc-defaults

dmc/cup-catch-v0:  # official: 4
  <<: *dmc-defaults

dmc/walker-stand-v0:  # official: 2
  <<: *dmc-defaults

dmc/walker-walk-v0:  # official: 2
  <<: *dmc-defaults

dmc/walker-run-v0:  # official: 2
  <<: *dmc-defaults

dmc/cheetah-run-v0:  # official: 4
  <<: *dmc-defaults

dmc/hopper-stand-v0:  # official: 4
  <<: *dmc-defaults

dmc/hopper-hop-v0:  # official: 4
  <<: *dmc-defaults

dmc/quadruped-walk-v0:  # official: 4
  <<: *dmc-defaults

# cfgs/tasks/humanoid.yaml: iterations 12, latent_dim 100 (official action repeat: 2)
dmc/humanoid-walk-v0:
  <<: *dmc-defaults
  n_timesteps: !!float 14e6
  iterations: 12
  policy_kwargs: "dict(latent_dim=100)"

# cfgs/tasks/dog.yaml: iterations 8, latent_dim 100, batch_size 2048, lr 3e-4 (official action repeat: 2)
dmc/dog-run-v0:
  <<: *dmc-defaults
  n_timesteps: !!float 14e6
  iterations: 8
  batch_size: 2048
  learning_rate: !!float 3e-4
  policy_kwargs: "dict(latent_dim=100)"

# === Meta-World v3 MT1 (sb3_tdmpc.envs: action repeat 2, 100 agent steps, goal observable) ===
# The official repository has no Meta-World configuration: the defaults (seed steps: 1000, 10 episodes).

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

# === Gymnasium-Robotics (imported on demand; Dict observations) ===

FetchReach-v4:
  n_timesteps: 20000
  policy: 'MultiInputPolicy'
  monitor_kwargs: "dict(info_keywords=('is_success',))"

FetchPush-v4:
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  monitor_kwargs: "dict(info_keywords=('is_success',))"

# === Task groups (sb3_tdmpc.envs.MULTITASK_GROUPS: one VecEnv, n_envs columns per task) ===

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
