# CrossQ for the 100k-step comparison with ER-CrossQ (ercrossq.yml holds the same settings plus the memory's):
#   python -m rl_zoo3.train --algo crossq --env Hopper-v5 --conf-file <this file>
# rl-zoo3's MuJoCo settings of CrossQ (the CrossQ paper's: lr 1e-3, policy delay 3, 5000 random steps, critics
# of 2048-2048, batch renormalisation) with a 100k budget and a 100k buffer (ERSAC's memory size).
default: &shared
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  buffer_size: 100000
  learning_starts: 5000
  batch_size: 256
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  policy_delay: 3
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[2048, 2048]))"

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
