# Heterogeneous sensor network (MARBLER / Robotarium). Capability: sensing radius.
# Every other setting: capcli.schema.EnvConfig's defaults.
name: hsn
# The study's budget (capcli.study.PAPER_TOTAL_STEPS), spelled here because experiment=paper reads it
# by interpolation, before the schema fills it in.
paper_total_steps: 20000000
