# TD-MPC (v1) in RL Baselines3 Zoo format (python -m sb3_tdmpc.train --algo tdmpc --env <id>), for the same env ids as
# tdmpc2.yml and sac.yml, with the same budgets (n_timesteps are agent steps).
# The TDMPC class defaults are the official code's cfgs/default.yaml (github.com/nicklashansen/tdmpc): latent 50,
# horizon 5 (scheduled from 1 over 25k steps), MPPI 6 iterations x (512 + 25 policy) samples with momentum 0.1,
# prioritized replay, seed steps "auto" (5000 for episodes of 500 steps or more, else 10 episodes, at least 1000).
# Entries add what the official cfgs/tasks/*.yaml change for a domain (humanoid: 12 iterations and latent 100;
# dog: 8 iterations, latent 100, batch 2048, learning rate 3e-4).
#
# DMControl entries follow the official protocol (cfgs/default.yaml, cfgs/tasks/*.yaml, src/train.py): the official
# action repeat of the domain (env_kwargs: 8 on cartpole; 2 on walker, finger, humanoid and dog; 4 elsewhere), so an
# episode is 1000 / action_repeat agent steps; 5000 random seed steps (agent steps), then 5000 updates in one burst,
# then one update per agent step collected, done after each episode (train_freq [1, episode], gradient_steps -1);
# 500k environment steps (3M on humanoid, 5M on dog); evaluation of 10 episodes every 20k environment steps
# (eval_freq in agent steps: 20000 / action_repeat; the train command uses eval_freq and eval_episodes unless
# --eval-freq / --eval-episodes are given), after the updates of the episode under way at the evaluation step.
# The tdmpc2.yml and sac.yml entries of the same ids use action repeat 2 (the TD-MPC2 paper's protocol); to compare
# SAC at the official TD-MPC repeat, give it the same env_kwargs, e.g. --env-kwargs action_repeat:4.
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

# === DeepMind Control Suite (sb3_tdmpc.envs, at the official TD-MPC protocol above) ===

dmc/reacher-easy-v0: &dmc-repeat-4  # 250 agent steps per episode
  n_timesteps: 125000  # 500k environment steps
  policy: 'MlpPolicy'
  env_kwargs:
    action_repeat: 4
  learning_starts: 5000
  train_freq: [1, "episode"]
  gradient_steps: -1
  eval_freq: 5000  # 20k environment steps
  eval_episodes: 10

dmc/reacher-hard-v0:
  <<: *dmc-repeat-4

dmc/cup-catch-v0:
  <<: *dmc-repeat-4

dmc/pendulum-swingup-v0:
  <<: *dmc-repeat-4

dmc/acrobot-swingup-v0:
  <<: *dmc-repeat-4

dmc/cheetah-run-v0:
  <<: *dmc-repeat-4

dmc/hopper-stand-v0:
  <<: *dmc-repeat-4

dmc/hopper-hop-v0:
  <<: *dmc-repeat-4

dmc/quadruped-walk-v0:
  <<: *dmc-repeat-4

# cfgs/tasks/cartpole.yaml: action repeat 8 (125 agent steps per episode)
dmc/cartpole-swingup-v0: &dmc-repeat-8
  <<: *dmc-repeat-4
  n_timesteps: 62500
  env_kwargs:
    action_repeat: 8
  eval_freq: 2500

dmc/cartpole-balance-v0:
  <<: *dmc-repeat-8

# cfgs/tasks/walker.yaml, finger.yaml: action repeat 2 (500 agent steps per episode)
dmc/walker-walk-v0: &dmc-repeat-2
  <<: *dmc-repeat-4
  n_timesteps: 250000
  env_kwargs:
    action_repeat: 2
  eval_freq: 10000

dmc/walker-stand-v0:
  <<: *dmc-repeat-2

dmc/walker-run-v0:
  <<: *dmc-repeat-2

dmc/finger-spin-v0:
  <<: *dmc-repeat-2

# cfgs/tasks/humanoid.yaml: action repeat 2, 3M environment steps, iterations 12, latent_dim 100
dmc/humanoid-walk-v0:
  <<: *dmc-repeat-2
  n_timesteps: 1500000
  iterations: 12
  policy_kwargs: "dict(latent_dim=100)"

# cfgs/tasks/dog.yaml: action repeat 2, 5M environment steps, iterations 8, latent_dim 100, batch_size 2048, lr 3e-4
dmc/dog-run-v0:
  <<: *dmc-repeat-2
  n_timesteps: 2500000
  iterations: 8
  batch_size: 2048
  learning_rate: !!float 3e-4
  policy_kwargs: "dict(latent_dim=100)"

# === DeepMind Control Suite from pixels (sb3_tdmpc.envs, at the official TD-MPC protocol from pixels) ===
# cfgs/modality/pixels.yaml: 84x84 RGB frames, the last 3 stacked (env_kwargs render_size: 84; the ids' 3 frames),
# learning rate 3e-4, batch size 256, the official 4-conv encoder with random-shift augmentation (TDMPC's CnnPolicy),
# at the action repeat of the domain and the budgets, seed steps and evaluations of the state entries above. The
# six DMControl-100k tasks the paper reports from pixels. The prioritized replay buffer stores each frame once
# (PrioritizedImageSequenceReplayBuffer, chosen for uint8 images) and holds the whole run.

dmc/reacher-easy-pixels-v0: &dmc-pixels-repeat-4
  <<: *dmc-repeat-4
  policy: 'CnnPolicy'
  buffer_size: 125000
  env_kwargs:
    action_repeat: 4
    render_size: 84
  learning_rate: !!float 3e-4
  batch_size: 256

dmc/cup-catch-pixels-v0:
  <<: *dmc-pixels-repeat-4

dmc/cheetah-run-pixels-v0:
  <<: *dmc-pixels-repeat-4

dmc/cartpole-swingup-pixels-v0:
  <<: *dmc-pixels-repeat-4
  n_timesteps: 62500
  buffer_size: 62500
  env_kwargs:
    action_repeat: 8
    render_size: 84
  eval_freq: 2500

dmc/finger-spin-pixels-v0:
  <<: *dmc-pixels-repeat-4
  n_timesteps: 250000
  buffer_size: 250000
  env_kwargs:
    action_repeat: 2
    render_size: 84
  eval_freq: 10000

dmc/walker-walk-pixels-v0:
  <<: *dmc-pixels-repeat-4
  n_timesteps: 250000
  buffer_size: 250000
  env_kwargs:
    action_repeat: 2
    render_size: 84
  eval_freq: 10000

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
