# @package _global_
# The converged reproduction (issue 17), hmt half; its twin is converged_hsn.yaml.
# Every setting is pinned here, so that a later change of capcli's defaults cannot change what
# this preset trains: only arch and seed are left to the command line. Results and commands:
# docs/results/converged/README.md.
defaults:
  - override /env: hmt
  - override /algo: mappo
experiment:
  name: converged
  description: "HMT to 10M env steps (25% of the paper's 40M), per_unit as fixed in issue 17, entropy 0.03"
  revision: 7d71f87  # the capcli revision these runs were trained at (run.json has the exact one)
env:
  variant: per_unit
  team_size: 4
  comm_radius: null
  safety: true
  paper_total_steps: 40000000
arch:
  hidden: 64
  aggregation: paper
algo:
  name: mappo
  total_steps: 10000000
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
  ent_coef: 0.03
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
