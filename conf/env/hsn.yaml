# Heterogeneous sensor network (MARBLER / Robotarium). Capability: sensing radius.
name: hsn
variant: paper
team_size: 4
comm_radius: null
safety: true
paper_total_steps: 20000000
