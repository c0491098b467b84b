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
