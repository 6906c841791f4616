# The paper's setting: 5-step returns from a target critic hard-updated every 200 updates,
# full-batch updates.
name: mappo_paper
advantage: nstep
nstep: 5
target_update_every: 200
num_minibatches: 1
