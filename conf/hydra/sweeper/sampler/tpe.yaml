# Optuna's TPE sampler (the default); any other argument of optuna.samplers.TPESampler: +hydra.sweeper.sampler.KEY=...
_target_: optuna.samplers.TPESampler
seed: null
n_startup_trials: 10
n_ei_candidates: 24
multivariate: false
