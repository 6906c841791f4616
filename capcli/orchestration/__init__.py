"""Orchestration of ``capcli train``: the typed config (``schema``), its Hydra composition
(``config``), the sweep and its jobs (``sweep``), and what people see while it runs (``progress``).

It drives the trainer, the store and the envs; nothing below it imports it except for the
typed config (``schema``), which the trainer receives.
"""
