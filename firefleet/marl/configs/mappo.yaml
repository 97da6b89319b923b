# MAPPO as Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent
# Games" (NeurIPS Datasets & Benchmarks), MPE settings of the official repository
# (marlbenchmark/on-policy, train_mpe_spread.sh + config.py). Each line: our value, then the
# paper's. `algorithm` -> firefleet.marl.mappo.YuMappoConfig, `experiment` -> BenchMARL's
# ExperimentConfig, `model` -> the actor's and critic's MLP, `envs` -> per-env batch sizes.
algorithm:
  share_param_critic: true      # paper: parameter sharing across agents (share_policy)
  clip_epsilon: 0.2             # paper: clip_param 0.2
  entropy_coef: 0.01            # paper: entropy_coef 0.01
  critic_coef: 1.0              # paper: value_loss_coef 1
  loss_critic_type: l2          # not used: YuPPOLoss's Huber below (BenchMARL default l2)
  huber_delta: 10.0             # paper: use_huber_loss, huber_delta 10
  value_clip: 0.2               # paper: use_clipped_value_loss, clip_param 0.2
  value_norm: true              # paper: use_valuenorm (ValueNorm, beta 0.99999)
  normalize_advantage: true     # paper: advantages normalised per batch
  lmbda: 0.95                   # paper: gae_lambda 0.95
  scale_mapping: biased_softplus_1.0  # continuous actions only (unused: discrete)
  use_tanh_normal: true         # continuous actions only (unused)
  minibatch_advantage: false
experiment:
  gamma: 0.99                   # paper: 0.99
  lr: 0.0007                    # paper: lr = critic_lr = 7e-4 (MPE)
  adam_eps: 0.00001             # paper: opti_eps 1e-5
  clip_grad_norm: true          # paper: use_max_grad_norm
  clip_grad_val: 10.0           # paper: max_grad_norm 10
  share_policy_params: true     # paper: share_policy
  on_policy_n_minibatch_iters: 10  # paper: ppo_epoch 10 (MPE; 15 on some SMAC maps)
  minibatches: 1                # paper: num_mini_batch 1 (minibatch size = the whole batch)
model:
  num_cells: [64, 64]           # paper: hidden_size 64, layer_N 1 (64 -> 64), ReLU
  activation: relu              # paper: use_ReLU
  # not reproduced: orthogonal init with gain 0.01 on the policy head, input LayerNorm,
  # the recurrent (rMAPPO) variant; separate Adam per actor and critic is BenchMARL's too.
envs:
  simple_spread:
    frames_per_batch: 3200      # paper: n_rollout_threads 128 x episode_length 25
    n_envs: 8                   # collection only (the batch is the same)
  firefleet:
    frames_per_batch: 240       # reduced: 4 episodes of 60 steps per update (2k-20k step budgets)
    n_envs: 1
