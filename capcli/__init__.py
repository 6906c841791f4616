"""capcli: experiment orchestration and a result store for heterogeneous multi-robot policies."""

__version__ = "0.1.0"
