# @package _global_
# The converged reproduction (issue 17), hsn half; its twin is converged_hmt.yaml.
# Every setting is pinned here, so that a later change of capcli's defaults cannot change what
# this preset trains: only arch and seed are left to the command line. Results and commands:
# docs/results/converged/README.md.
defaults:
  - override /env: hsn
  - override /algo: mappo
experiment:
  name: converged
  description: "HSN to 5M env steps (25% of the paper's 20M); the CA GNNs still gain 2-3.5% per 0.5M there"
  # the capcli revision these runs were trained at (run.json has the exact one). They were trained to 3M
  # first, then continued to 5M with `capcli train --extend`, which equals training to 5M from the start.
  revision: 7d71f87
env:
  variant: paper
  team_size: 4
  comm_radius: null
  safety: true
  paper_total_steps: 20000000
arch:
  hidden: 64
  aggregation: paper
algo:
  name: mappo
  total_steps: 5000000
  num_envs: 64
  num_steps: 81
  learning_rate: 0.0005
  adam_eps: 1.0e-05
  anneal_lr: false
  gamma: 0.99
  advantage: gae
  gae_lambda: 0.95
  nstep: 5
  target_update_every: 200
  update_epochs: 4
  num_minibatches: 4
  clip_coef: 0.2
  clip_vloss: false
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 10.0
  norm_adv: true
  bootstrap_truncation: true
  advantages_per_epoch: false
  resample_every: 10
  precision: fp32
  checkpoint_every: 200000
  log_every: 1
  log_stdout: false
torch_threads: 1
device: cpu
