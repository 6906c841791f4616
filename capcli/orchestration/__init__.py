"""Orchestration of ``capcli train``: the Hydra composition of the typed config (``config``; the schema itself
is the leaf ``capcli.schema``), the sweep and its jobs (``sweep``), and what people see while it runs
(``progress``).

It drives the trainer, the store and the envs; nothing below it imports it (``orchestration.schema`` only
re-exports ``capcli.schema`` for older code).
"""
