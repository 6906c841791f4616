env:
  name: hsn
  variant: paper
  team_size: 4
  comm_radius: null
  safety: true
  paper_total_steps: 20000000
arch:
  name: ca_mlp
  hidden: 8
  aggregation: paper
algo:
  name: mappo
  total_steps: 256
  num_envs: 8
  num_steps: 32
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
  checkpoint_every: 256
  log_every: 1
  log_stdout: false
experiment:
  name: smoke
  description: tiny budget for plumbing checks
store:
  root: /tmp/oldstore8
seed: 0
device: cpu
torch_threads: 1
force: false
