# tuned: 5 trials (0 pruned) of 50000 steps, study ersac_Hopper-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 1039.5 (trial 4)
Hopper-v5:
  <<: *shared
  eta: 0.5013904582767919
  n_neighbors: 3
  trajectory_length: 5
  key_dim: 4
  past_features_dim: 16
  return_horizon: 'episode'
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=0.09685979037666147)"
