# @package _global_
# The small built-in default: a budget that trains in a minute or two per run on 2 cores.
# A checkpoint every 20k env steps (a few seconds of training): a preempted or killed run loses
# little (ppo.train also checkpoints at least every 5 minutes, whatever the setting).
experiment:
  name: default
  description: small built-in default (README's main job)
algo:
  total_steps: 200000
  checkpoint_every: 20000
