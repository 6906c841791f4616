# @package _global_
# Tiny budgets that finish in seconds: plumbing checks, not results.
experiment:
  name: smoke
  description: tiny budget for plumbing checks
algo:
  total_steps: 1024
  num_envs: 8
  num_steps: 32
  checkpoint_every: 512
