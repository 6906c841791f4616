# @package _global_
# The authors' code (GT-STAR-Lab/cap-comm), as closely as capcli can: their reward rules, their
# MAPPO (5-step returns from a target critic hard-copied every 200 updates, no advantage
# normalisation, full-batch epochs), their GNN aggregation and their team resampling. See
# docs/reproduction.md for the table of differences from experiment=paper.
defaults:
  - override /algo: mappo_paper
experiment:
  name: reference
  description: the authors' code's settings (reward rules, n-step MAPPO, GNN aggregation)
env:
  variant: reference
arch:
  aggregation: reference
algo:
  norm_adv: false
  bootstrap_truncation: false
  advantages_per_epoch: true
  num_envs: 64
  num_steps: 100
  resample_every: 5
  total_steps: 10000000
