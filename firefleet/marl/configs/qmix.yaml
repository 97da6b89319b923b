# QMIX as Rashid et al. 2018, "QMIX: Monotonic Value Function Factorisation for Deep
# Multi-Agent Reinforcement Learning" (ICML), with pymarl's qmix.yaml defaults. BenchMARL's
# Qmix uses torchrl's QMixer: hypernetworks from the global state produce the mixing
# network's non-negative weights (abs) and biases, V(s) a two-layer hypernetwork, as pymarl.
# Each line: our value, then the paper's.
algorithm:
  mixing_embed_dim: 32          # paper: mixing embedding 32
  delay_value: true             # paper: a target network
  loss_function: l2             # paper: squared TD error
experiment:
  gamma: 0.99                   # paper: 0.99
  lr: 0.0005                    # paper: RMSprop lr 5e-4, alpha 0.99, eps 1e-5 -- BenchMARL offers
  adam_eps: 0.00001             #   only Adam: Adam with the same lr and eps (not the paper's optimiser)
  clip_grad_norm: true
  clip_grad_val: 10.0           # paper (pymarl): grad_norm_clip 10
  share_policy_params: true     # paper: agent network shared, agent id one-hot in the input (not added here)
  soft_target_update: false     # paper: hard target updates
  hard_target_update_frequency: 200  # paper: every 200 episodes; one optimiser step per episode
                                #   collected (below), so every 200 optimiser steps
  exploration_eps_init: 1.0     # paper: epsilon 1.0 ...
  exploration_eps_end: 0.05     # ... annealed to 0.05
  exploration_anneal_frames: 50000  # ... over 50k steps: capped at half the run's frames (the
                                #   2k-20k budgets here are far below the paper's 10M steps)
  off_policy_use_prioritized_replay_buffer: false  # paper: uniform (torchrl's C++ extension does
                                #   not load on torch 2.13, so prioritised replay is not available anyway)
  buffer_episodes: 5000         # paper: buffer of 5000 episodes (stored here as transitions)
  batch_episodes: 32            # paper: batch of 32 episodes (sampled here as 32 x episode length transitions)
  optimizer_steps_per_episode: 1  # paper: one training step per episode collected
model:
  num_cells: [64]               # paper: a 64-unit GRU agent network -- an MLP here (GRU QMIX runs
  activation: relu              #   ~20x slower in BenchMARL on 2 cores: marl-baselines note)
envs:
  simple_spread:
    episodes_per_batch: 8
    n_envs: 8
  firefleet:
    episodes_per_batch: 4
    n_envs: 1
