# MA-A2C: MAPPO's multi-agent actor-critic (firefleet.marl.mappo, same critic, value
# normalisation, advantage normalisation and Huber loss) with no ratio clipping and one
# gradient step per batch: the advantage actor-critic of Mnih et al. 2016 with a centralised
# critic (the MAA2C of Papoudakis et al. 2021, EPyMARL), BenchMARL having no A2C of its own.
# Each line: our value, then the reference's.
algorithm:
  share_param_critic: true      # MAA2C: shared parameters
  clip_epsilon: 1000000.0       # A2C: no clipping (the ratio is 1 at the only step anyway)
  entropy_coef: 0.01            # MAA2C (EPyMARL): entropy_coef 0.01
  critic_coef: 1.0
  loss_critic_type: l2          # not used (Huber below)
  huber_delta: 10.0             # as MAPPO (EPyMARL: squared TD error)
  value_clip: 0.0               # A2C: none
  value_norm: true              # as MAPPO (EPyMARL MAA2C: standardise returns)
  normalize_advantage: true     # as MAPPO
  lmbda: 0.95                   # as MAPPO (EPyMARL: n-step returns, q_nstep 5 / GAE off)
  scale_mapping: biased_softplus_1.0
  use_tanh_normal: true
  minibatch_advantage: false
experiment:
  gamma: 0.99                   # MAA2C: 0.99
  lr: 0.0005                    # MAA2C (EPyMARL): lr 5e-4
  adam_eps: 0.00001
  clip_grad_norm: true
  clip_grad_val: 10.0           # MAA2C: grad_norm_clip 10
  share_policy_params: true
  on_policy_n_minibatch_iters: 1   # A2C: one pass
  minibatches: 1                # A2C: one step on the whole batch
model:
  num_cells: [64, 64]           # EPyMARL: hidden_dim 64 (128 in the published tables)
  activation: relu
envs:
  simple_spread:
    frames_per_batch: 3200
    n_envs: 8
  firefleet:
    frames_per_batch: 240
    n_envs: 1
