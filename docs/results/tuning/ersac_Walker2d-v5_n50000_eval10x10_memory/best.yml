# tuned: 4 trials (0 pruned) of 50000 steps, study ersac_Walker2d-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 968.8 (trial 8)
Walker2d-v5:
  <<: *shared
  eta: 0.017129595496758077
  n_neighbors: 8
  trajectory_length: 3
  key_dim: 16
  past_features_dim: 32
  return_horizon: 1
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=0.3681780548718549)"
