# Optuna's CMA-ES sampler (needs the cmaes package: pip install cmaes)
_target_: optuna.samplers.CmaEsSampler
seed: null
n_startup_trials: 1
