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
