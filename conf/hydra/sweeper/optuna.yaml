# hydra/sweeper=optuna: capcli's own hyper-parameter search (capcli/orchestration/search.py; README "Searching").
# The keys are those of Hydra's Optuna sweeper (hydra-optuna-sweeper 1.3), which capcli no longer needs: capcli
# runs the ask-train-tell loop itself and never instantiates this node (_target_ only marks it as a search).
defaults:
  - sampler: tpe

_target_: capcli.orchestration.search.OptunaSearch
# minimize or maximize; left out, the objective's own direction (train/return: maximize)
direction: null
# an Optuna storage URL; left out, STORE/<experiment>/search/optuna.db (SQLite)
storage: null
# left out, <env>.<arch>.<digest of what is searched>, so that the same command finds its study again
study_name: null
# the study's total number of trials (a rerun asks only for those still missing)
n_trials: 20
# trials asked for at a time, launched together through hydra/launcher
n_jobs: 2
# the search space: KEY: interval(LOW,HIGH) | tag(log,interval(...)) | range(...) | choice(...) | a,b,c
params: null
# Hydra's Optuna sweeper's other keys, refused by capcli's search (give the space as overrides or params)
search_space: null
custom_search_space: null
max_failure_rate: 0.0
