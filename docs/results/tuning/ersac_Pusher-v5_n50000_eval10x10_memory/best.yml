# tuned: 16 trials (7 pruned) of 50000 steps, study ersac_Pusher-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best -33.7 (trial 1)
Pusher-v5:
  <<: *shared
  eta: 1.0327972554048923
  n_neighbors: 5
  trajectory_length: 1
  key_dim: 32
  past_features_dim: 16
  return_horizon: 3
  neighbor_weighting: 'inverse'
