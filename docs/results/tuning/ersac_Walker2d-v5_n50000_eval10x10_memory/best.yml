# tuned: 2 trials (0 pruned) of 50000 steps, study ersac_Walker2d-v5_n50000_eval10x10_memory; objective: mean return of the last evaluation (at the trial's last step); best 715.8 (trial 2)
Walker2d-v5:
  <<: *shared
  eta: 0.8642224112018051
  n_neighbors: 2
  trajectory_length: 1
  key_dim: 4
  past_features_dim: 128
  neighbor_weighting: 'softmin'
  replay_buffer_kwargs: "dict(temperature=8.898462516866301)"
