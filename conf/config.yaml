# capcli's primary config. Groups: env, arch, algo, experiment. Validated against
# capcli.schema.TrainConfig (a typo or a wrong type fails at composition).
defaults:
  - capcli_schema
  - _self_
  - env: hsn
  - arch: ca_cc_gnn
  - algo: mappo
  - experiment: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

seed: 0
device: cpu
torch_threads: 1
store:
  root: runs

hydra:
  output_subdir: null
  job:
    chdir: false
  run:
    dir: ${store.root}/.hydra/run/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${store.root}/.hydra/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: job_${hydra.job.num}
