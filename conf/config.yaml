# capcli's primary config. Groups: env, arch, algo, experiment. Validated against
# capcli.schema.TrainConfig (a typo or a wrong type fails at composition).
# Defaults live in those dataclasses; a group option's YAML holds only what it changes.
# The CLI always sets hydra.run.dir and hydra.sweep.dir (under STORE/.hydra/).
defaults:
  - capcli_schema
  - _self_
  - env: hsn
  - arch: ca_cc_gnn
  - algo: mappo
  - experiment: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none

hydra:
  output_subdir: null
  job:
    chdir: false
  sweep:
    subdir: job_${hydra.job.num}
