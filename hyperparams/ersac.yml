# ERSAC for rl-zoo3: the default config of `python -m rl_zoo3.train --algo ersac --env <task>`
# (a --conf-file of your own always wins). Shared settings: the paper's Table 2, identical in
# sac.yml, td3.yml and ddpg.yml (Adam is SB3's optimizer for all four).
# `default` is the shared block and rl-zoo3's fallback for tasks not listed here. A task block under a
# "# tuned:" line holds the best trial of its tuning study (docs/results/tuning/, python -m sb3_ersac.study
# tune); the others hold the paper's memory settings.
default: &shared
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  batch_size: 256
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  ent_coef: 'auto_0.1'
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"
  # episodic memory: K neighbours, key size, trajectory length d, past-reward weight eta
  n_neighbors: 2
  key_dim: 10
  trajectory_length: 2
  eta: 0.5

# tuned: 16 trials (7 pruned) of 50000 steps, study ersac_Hopper-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 2914.2 (trial 9)
Hopper-v5:
  <<: *shared
  eta: 0.026717304144980025
  n_neighbors: 7
  trajectory_length: 4
  key_dim: 4
  past_features_dim: 32
  return_horizon: 'episode'
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=0.011787815749729163)"

# tuned: 16 trials (11 pruned) of 50000 steps, study ersac_HalfCheetah-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 3081.1 (trial 0)
HalfCheetah-v5:
  <<: *shared
  eta: 1.0868098835819309
  n_neighbors: 3
  trajectory_length: 3
  key_dim: 4
  past_features_dim: 64
  return_horizon: 5
  neighbor_weighting: 'uniform'

# tuned: 16 trials (8 pruned) of 50000 steps, study ersac_Walker2d-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 1282.3 (trial 10)
Walker2d-v5:
  <<: *shared
  eta: 1.0269253609035345
  n_neighbors: 6
  trajectory_length: 5
  key_dim: 8
  past_features_dim: 16
  return_horizon: 1
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=20.099028250106777)"

# tuned: 16 trials (8 pruned) of 10000 steps, study ersac_InvertedPendulum-v5_n10000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 1000.0 (trial 2; 4 trials tie, optuna keeps the first)
InvertedPendulum-v5:
  <<: *shared
  n_timesteps: 20000
  eta: 0.5013904582767919
  n_neighbors: 3
  trajectory_length: 5
  key_dim: 4
  past_features_dim: 16
  return_horizon: 'episode'
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=0.09685979037666147)"

# tuned: 16 trials (7 pruned) of 50000 steps, study ersac_Pusher-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best -33.7 (trial 1)
Pusher-v5:
  <<: *shared
  eta: 1.0327972554048923
  n_neighbors: 5
  trajectory_length: 1
  key_dim: 32
  past_features_dim: 16
  return_horizon: 3
  neighbor_weighting: 'inverse'

# tuned: 16 trials (9 pruned) of 50000 steps, study ersac_LunarLanderContinuous-v3_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 197.3 (trial 8)
LunarLanderContinuous-v3:
  <<: *shared
  eta: 1.0503784199138724
  n_neighbors: 6
  trajectory_length: 2
  key_dim: 16
  past_features_dim: 64
  return_horizon: 3
  neighbor_weighting: 'inverse'

# The quick task: a few minutes on one CPU core.
Pendulum-v1:
  <<: *shared
  n_timesteps: 20000
