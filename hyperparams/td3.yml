# TD3 with the shared settings of ersac.yml (paper Table 2; TD3's learning rate: 3e-4),
# for a fair comparison with ERSAC:
#   python -m rl_zoo3.train --algo td3 --env Hopper-v5 --conf-file <this file>
# Exploration: Gaussian action noise, std 0.1. `default` is the shared block.
default: &shared
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 256
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_delay: 2
  target_policy_noise: 0.2
  target_noise_clip: 0.5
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
