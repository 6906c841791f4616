"""Shared-parameter PPO with a centralised critic: the trainer. ``ppo.train(cfg, run)`` trains one run.

Reads top to bottom: ``parts`` (what a run holds) -> ``rollout`` (collect T steps) ->
``functional`` (GAE, n-step returns, losses) -> ``train`` (the loop and the update) ->
``checkpoint`` (save, restore, RNG state) -> ``logger`` (progress.csv, TensorBoard); ``callbacks`` (what a
caller sees of the loop, and its stop).
"""

from capcli.ppo.callbacks import Callback, TrainInfo
from capcli.ppo.parts import Parts, build_parts, resolve_device
from capcli.ppo.train import TrainResult, advantages, train, update

__all__ = ["Callback", "Parts", "TrainInfo", "TrainResult", "advantages", "build_parts", "resolve_device", "train",
           "update"]
