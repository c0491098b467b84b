# SAC with the shared settings of ersac.yml (paper Table 2), for a fair comparison with ERSAC:
#   python -m rl_zoo3.train --algo sac --env Hopper-v5 --conf-file <this file>
# (rl-zoo3's own sac.yml has no -v5 MuJoCo entries: without --conf-file, `--algo sac` falls back to
# its `default` entry, learning_starts=100 and 1e6 steps.) `default` is the shared block.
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
