# @package _global_
# issue 21's study in an hour, hmt half; its twin is hour_hsn.yaml. The settings that learn fastest
# in wall time (docs/performance.md, `capcli bench to-target`), at a budget that fits the whole study, trained,
# evaluated and reported, in about an hour on 2 cores. Pinned like converged_*.yaml: every setting named,
# only arch and seed left to the command line. Results: docs/results/hour/README.md.
defaults:
  - override /env: hmt
  - override /algo: mappo
experiment:
  name: hour
  description: "HMT to 3M env steps with 32 envs per rollout: issue 21's one-hour study (converged_hmt: 10M with 64)"
  revision: b6b2584  # the capcli revision these runs were trained at (run.json has the exact one)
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
  total_steps: 3000000
  num_envs: 32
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
