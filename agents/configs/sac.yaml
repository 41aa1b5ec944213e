# SAC hyperparameters per environment (rl-baselines3-zoo style). `predkin train --config FILE`
# replaces this file. Keys that are not predkin's own (n_timesteps, action_repeat, action_centre,
# env_kwargs, n_envs, normalize, eval_freq, n_eval_episodes, checkpoint_freq, policy,
# policy_kwargs) are keyword arguments of stable_baselines3.SAC; an unknown key or a wrong type is
# an error. Floats need a dot for YAML: 3.0e-4, not 3e-4.
Arm28Toss-v0: &toss
  n_timesteps: 300000       # decision steps
  action_repeat: 5          # 50-ms decisions, 40 per episode; the controller stays a 10-ms series
  action_centre: static     # action 0 = the activations that hold the start pose
  env_kwargs:
    dense_reward: true      # potential-based: the same return as the sparse reward
    penalty_weight: 50.0    # m/s per unit violation (as PPO)
  n_envs: 2
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  eval_freq: 5000
  checkpoint_freq: 25000
  policy: MlpPolicy
  policy_kwargs: {net_arch: [256, 256], activation_fn: relu}
  learning_rate: 3.0e-4
  buffer_size: 300000
  learning_starts: 2000
  batch_size: 256
  tau: 0.005
  gamma: 1.0                # the task is the undiscounted total; time remaining is observed
  train_freq: 1
  gradient_steps: 1
  ent_coef: auto_0.1        # start the entropy bonus low: the start pose is a fine balance

Arm26Toss-v0: *toss
