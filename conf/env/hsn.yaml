# Heterogeneous sensor network (MARBLER / Robotarium). Capability: sensing radius.
# Every other setting: capcli.orchestration.schema.EnvConfig's defaults.
name: hsn
