# ER-TQC for rl-zoo3: the default config of `python -m rl_zoo3.train --algo ertqc --env <task>`.
# tqc.yml's settings plus the paper's memory settings (K 2, key 10, d 2, eta per task), untuned for this
# algorithm: a tuned block of ersac.yml is ERSAC's alone and is not copied here.
default: &shared
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  ent_coef: 'auto'
  top_quantiles_to_drop_per_net: 2
  policy_kwargs: "dict(net_arch=[256, 256], n_critics=2, n_quantiles=25)"
  # episodic memory (ersac.yml's): K neighbours, key size, trajectory length d, past-reward weight eta
  n_neighbors: 2
  key_dim: 10
  trajectory_length: 2
  eta: 0.5

Hopper-v5:
  <<: *shared
  eta: 0.25

HalfCheetah-v5:
  <<: *shared

Walker2d-v5:
  <<: *shared

InvertedPendulum-v5:
  <<: *shared
  n_timesteps: 20000

Pusher-v5:
  <<: *shared

LunarLanderContinuous-v3:
  <<: *shared
  eta: 1.0

Pendulum-v1:
  <<: *shared
  n_timesteps: 20000
