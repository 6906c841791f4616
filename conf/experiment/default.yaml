# @package _global_
# The small built-in default: a budget that trains in a minute or two per run on 2 cores.
experiment:
  name: default
  description: small built-in default (README's main job)
algo:
  total_steps: 200000
