# Heterogeneous material transport (MPE). Capability: (lumber, concrete) capacity.
# Every other setting: capcli.schema.EnvConfig's defaults.
name: hmt
paper_total_steps: 40000000
