# @package _global_
# Meaningful results on a laptop in about an hour for a whole sweep
# (2 envs x 5 archs x 3 seeds).
experiment:
  name: quick
  description: about an hour per full sweep on a laptop
algo:
  total_steps: 1000000
