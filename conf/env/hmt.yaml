# Heterogeneous material transport (MPE). Capability: (lumber, concrete) capacity.
name: hmt
variant: paper
team_size: 4
comm_radius: null
safety: true
paper_total_steps: 40000000
