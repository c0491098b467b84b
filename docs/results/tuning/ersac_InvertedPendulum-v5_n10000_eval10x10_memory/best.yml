# tuned: 16 trials (8 pruned) of 10000 steps, study ersac_InvertedPendulum-v5_n10000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 1000.0 (trial 2; 4 trials tie, optuna keeps the first)
InvertedPendulum-v5:
  <<: *shared
  n_timesteps: 20000
  eta: 0.5013904582767919
  n_neighbors: 3
  trajectory_length: 5
  key_dim: 4
  past_features_dim: 16
  return_horizon: 'episode'
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=0.09685979037666147)"
