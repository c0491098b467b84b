# TQC for the 100k-step comparison with ER-TQC (ertqc.yml holds the same settings plus the memory's):
#   python -m rl_zoo3.train --algo tqc --env Hopper-v5 --conf-file <this file>
# sb3-contrib's defaults (the TQC paper's: 2 critics of 25 quantiles, 2 dropped per net, lr 3e-4, batch 256),
# which rl-zoo3 uses for MuJoCo too, with a 100k budget, a 100k buffer (ERSAC's memory size) and 1000 random
# steps first, as ersac.yml.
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

Hopper-v5:
  <<: *shared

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

Pendulum-v1:
  <<: *shared
  n_timesteps: 20000
