# PPO hyperparameters per environment (rl-baselines3-zoo style). `predkin train --config FILE`
# replaces this file. Keys that are not predkin's own (n_timesteps, action_repeat, action_centre,
# env_kwargs, n_envs, normalize, eval_freq, n_eval_episodes, checkpoint_freq, policy,
# policy_kwargs) are keyword arguments of stable_baselines3.PPO; an unknown key or a wrong type is
# an error. Floats need a dot for YAML: 3.0e-4, not 3e-4.
Arm28Toss-v0: &toss
  n_timesteps: 1000000      # decision steps
  action_repeat: 5          # 50-ms decisions, 40 per episode; the controller stays a 10-ms series
  action_centre: static     # action 0 = the activations that hold the start pose
  env_kwargs:
    dense_reward: true      # potential-based: the same return as the sparse reward
    penalty_weight: 50.0    # m/s per unit violation; 10 left the elbow pressed into its stop
  n_envs: 4
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  eval_freq: 10000
  checkpoint_freq: 50000
  policy: MlpPolicy
  policy_kwargs: {net_arch: [64, 64], activation_fn: tanh, log_std_init: -2.0}  # std 0.14: the start pose is a fine balance
  n_steps: 128              # x 4 envs = 512 decisions (~13 episodes) per update
  batch_size: 128
  n_epochs: 10
  gamma: 1.0                # the task is the undiscounted total
  gae_lambda: 0.95
  learning_rate: 3.0e-4
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5

Arm26Toss-v0: *toss
