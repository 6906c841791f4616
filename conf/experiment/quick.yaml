# @package _global_
# Meaningful results on a laptop in about an hour for a whole sweep (2 envs x 5 archs x
# 3 seeds = 30 runs x 2M env steps at ~16k steps/s per core: ~60 min on one core, ~30 min
# with hydra/launcher=joblib hydra.launcher.n_jobs=2). At 2M steps HSN already separates the
# architectures on training teams (ID(GNN), CA+CC(GNN) best; CA(MLP) worst).
experiment:
  name: quick
  description: about an hour per full sweep on a laptop
algo:
  total_steps: 2000000
