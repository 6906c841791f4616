_target_: optuna.samplers.QMCSampler
seed: null
qmc_type: sobol
scramble: true
