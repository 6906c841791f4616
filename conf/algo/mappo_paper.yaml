# The paper's setting: 5-step returns (algo.nstep, default 5) from a target critic hard-updated
# every algo.target_update_every (default 200) updates, full-batch updates.
name: mappo_paper
advantage: nstep
num_minibatches: 1
