!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 256
  - - buffer_size
    - 100000
  - - callback
    - - sb3_ersac.common.callbacks.CSVLogCallback:
          folder: /tmp/sb3-ersac-study-0/10905-qo88j8vr
      - sb3_ersac.common.callbacks.QBiasCallback:
          eval_freq: 10000
          reward_scale: 3.4937010348053756
  - - ent_coef
    - auto_0.1
  - - env_wrapper
    - sb3_ersac.study.wrappers.ScaleReward:
        scale: 3.4937010348053756
  - - gamma
    - 0.99
  - - gradient_steps
    - 1
  - - learning_rate
    - 0.001
  - - learning_starts
    - 1000
  - - n_timesteps
    - 100000.0
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - dict(net_arch=[256, 256], activation_fn=nn.ReLU)
  - - tau
    - 0.005
  - - train_freq
    - 1
