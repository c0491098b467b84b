# ER-TD3 for rl-zoo3: the default config of `python -m rl_zoo3.train --algo ertd3 --env <task>`.
# TD3's settings of td3.yml (the paper's shared Table 2 settings, TD3's learning rate 3e-4, Gaussian action
# noise 0.1) plus the paper's memory settings (K 2, key 10, d 2; eta 0.25 on Hopper, 1.0 on LunarLander, 0.5
# otherwise), untuned for this algorithm: a tuned block of ersac.yml is ERSAC's alone and is not copied here.
# The comparison: --algo td3 --conf-file <sb3_ersac/hyperparams/td3.yml>, the same settings without the memory.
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
