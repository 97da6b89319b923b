"""MARL baselines (MAPPO, MA-A2C, QMIX) from BenchMARL 1.5.2 on torchrl 0.11, set to the papers.

Only `envs` imports without the `marl` extra (it needs pettingzoo, and mpe2 for the
validation task); `task`, `mappo`, `settings` and `bench` need benchmarl/torchrl.

- `envs`: the ParallelEnv factories BenchMARL builds its envs from (`"module:callable"`
  strings: a callable does not survive BenchMARL's pickling of the task).
- `task`: a BenchMARL TaskClass over any such factory.
- `mappo`: Mappo with Yu et al. 2022's value normalisation, advantage normalisation, Huber
  value loss and agent-specific critic input (BenchMARL hard-codes or lacks these).
- `settings`: the per-algorithm YAML files in `configs/` (each value beside the paper's).
- `bench`: train one (algorithm, env, seed) arm, with evaluation checkpoints on fixed episodes.
- `scenario_env`: `sim.env`'s fire world on a scenario the caller builds (the scalability tiles).
"""
