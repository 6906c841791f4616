# Heterogeneous material transport (MPE). Capability: (lumber, concrete) capacity.
# Every other setting: capcli.orchestration.schema.EnvConfig's defaults.
name: hmt
paper_total_steps: 40000000
