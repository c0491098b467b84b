# EMAC (Kuznetsov & Filchenkov, IJCAI 2021) on the ERSAC paper's tasks, Gymnasium -v5 ids
# (the papers used -v2/-v3 with mujoco-py). See docs/emac.md.
#
# The shared block follows the paper's Table 2 and EMAC's public scripts; it is also the fallback
# ("default") for any env not listed. alpha: 0.05 Hopper, 0.1 otherwise; return-prioritised
# sampling (return_priority = beta) only where EMAC's scripts turn it on.
default: &shared
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  batch_size: 256
  gamma: 0.99
  buffer_size: 100000
  learning_starts: 1000
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
  alpha: 0.1
  n_neighbors: 2
  key_dim: 4
  return_priority: 0.0

Hopper-v5:
  <<: *shared
  alpha: 0.05
  return_priority: 0.1

HalfCheetah-v5:
  <<: *shared

Walker2d-v5:
  <<: *shared
  return_priority: 0.5

InvertedPendulum-v5:
  <<: *shared
  n_timesteps: 20000
  return_priority: 0.5

Pusher-v5:
  <<: *shared

LunarLanderContinuous-v3:
  <<: *shared

# Not a paper task (a quick look; EMAC's memory term can hold it back at short budgets: docs/emac.md).
Pendulum-v1:
  <<: *shared
  n_timesteps: 20000
