"""The architectures' actors and critics, built from their specs in ``capcli.registry``.

An architecture is an ``ArchSpec`` there (name, label, colour, input kind, graph, config class, builder);
adding one to capcli is its actor module plus one entry in ``capcli.registry.BUILTIN_ARCHS``, and a plugin's
is registered the same way (``capcli.plugins``). This module only turns a spec into networks.
"""

from __future__ import annotations

from typing import Any

from capcli import registry
from capcli.policies.critic import CentralCritic
from capcli.policies.protocol import Actor
from capcli.specs import ArchSpec, resolve

ARCHS: dict[str, ArchSpec] = {spec.name: spec for spec in registry.BUILTIN_ARCHS}
"""capcli's own architectures, in the study's order; ``get_arch`` answers for a plugin's too."""


def get_arch(arch: str) -> ArchSpec:
    """The spec of ``arch`` (capcli's or a plugin's); ``ValueError`` naming the known ones."""
    return registry.get_arch(arch)


def arch_config(arch: str, **settings: Any) -> Any:
    """The config of ``arch`` (its spec's config class) with ``settings``; checked by its ``__post_init__``."""
    from capcli.schema import arch_config_class

    return arch_config_class(arch)(name=arch, **settings)


def build_actor(config: Any, obs_dim: int, cap_dim: int) -> Actor:
    """The shared actor of ``config.name`` with its settings (``capcli.policies.protocol.Actor``)."""
    return resolve(get_arch(config.name).builder)(obs_dim, cap_dim, config)


def make_actor(arch: str, obs_dim: int, cap_dim: int, hidden: int = 64, aggregation: str = "paper",
               **settings: Any) -> Actor:
    """The shared actor of ``arch``: ``forward(obs (B,N,obs_dim), team, adjacency (B,N,N) bool) -> logits (B,N,5)``.
    ``settings``: an architecture's own hyper-parameters (its config class's fields)."""
    return build_actor(arch_config(arch, hidden=hidden, aggregation=aggregation, **settings), obs_dim, cap_dim)


def make_critic(arch: str, obs_dim: int, cap_dim: int, team_size: int, hidden: int = 64) -> CentralCritic:
    """Centralised critic over the actor inputs of ``arch``: ``forward(obs, team) -> values (B, N)``."""
    return CentralCritic(obs_dim, cap_dim, get_arch(arch).extra, team_size, hidden)
