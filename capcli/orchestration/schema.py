"""The typed config moved to ``capcli.schema`` (a leaf, so the trainer need not import orchestration);
this name stays for code and tests written against it."""

from capcli.schema import (
    ADVANTAGES,
    AlgoConfig,
    ArchConfig,
    EnvConfig,
    ExperimentConfig,
    StoreConfig,
    TrainConfig,
    arch_config_class,
    check_name,
    config_type_problem,
)

__all__ = ["ADVANTAGES", "AlgoConfig", "ArchConfig", "EnvConfig", "ExperimentConfig", "StoreConfig", "TrainConfig",
           "arch_config_class", "check_name", "config_type_problem"]
