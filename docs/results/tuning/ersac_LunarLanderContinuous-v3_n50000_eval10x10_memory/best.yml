# tuned: 16 trials (9 pruned) of 50000 steps, study ersac_LunarLanderContinuous-v3_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 197.3 (trial 8)
LunarLanderContinuous-v3:
  <<: *shared
  eta: 1.0503784199138724
  n_neighbors: 6
  trajectory_length: 2
  key_dim: 16
  past_features_dim: 64
  return_horizon: 3
  neighbor_weighting: 'inverse'
