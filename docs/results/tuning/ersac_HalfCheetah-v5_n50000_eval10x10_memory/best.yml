# tuned: 16 trials (11 pruned) of 50000 steps, study ersac_HalfCheetah-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 3081.1 (trial 0)
HalfCheetah-v5:
  <<: *shared
  eta: 1.0868098835819309
  n_neighbors: 3
  trajectory_length: 3
  key_dim: 4
  past_features_dim: 64
  return_horizon: 5
  neighbor_weighting: 'uniform'
