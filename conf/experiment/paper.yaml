# @package _global_
# The paper's budgets: 20M env steps on HSN, 40M on HMT, with its n-step MAPPO.
defaults:
  - override /algo: mappo_paper
experiment:
  name: paper
  description: the paper's budgets and algorithm
algo:
  total_steps: ${env.paper_total_steps}
