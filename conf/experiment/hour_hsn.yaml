# @package _global_
# issue 21's study in an hour, hsn half; its twin is hour_hmt.yaml. The settings that learn fastest
# in wall time (docs/performance.md, `capcli bench to-target`), at a budget that fits the whole study, trained,
# evaluated and reported, in about an hour on 2 cores. Pinned like converged_*.yaml: every setting named,
# only arch and seed left to the command line. Results: docs/results/hour/README.md.
defaults:
  - override /env: hsn
  - override /algo: mappo
experiment:
  name: hour
  description: "HSN to 2M env steps at Adam 1e-3: issue 21's one-hour study (converged_hsn: 5M at 5e-4)"
  revision: b6b2584  # the capcli revision these runs were trained at (run.json has the exact one)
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
  total_steps: 2000000
  num_envs: 64
  num_steps: 81
  learning_rate: 0.001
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
