"""Policy architectures: one actor shared by every robot, plus the centralised critic.

Adding an architecture means one ``ArchSpec`` entry in ``ARCHS``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import nn

from capcli.envs.api import Team
from capcli.policies.critic import CentralCritic
from capcli.policies.features import Extra, check_team
from capcli.policies.gnn import GNNActor
from capcli.policies.mlp import MLPActor

ActorBuilder = Callable[[int, int, int, str], nn.Module]
"""(obs_dim, cap_dim, hidden, aggregation) -> actor with forward(obs, team, adjacency) -> logits (B, N, 5)."""


@dataclass(frozen=True)
class ArchSpec:
    name: str
    extra: Extra
    """What is appended to each robot's observation (pool id or capability)."""
    graph: bool
    """Communicates over the env's graph (GNN)."""
    builder: ActorBuilder
    description: str

    @property
    def uses_ids(self) -> bool:
        return self.extra is Extra.ID

    @property
    def uses_capabilities(self) -> bool:
        return self.extra is Extra.CAPABILITY

    def check_team(self, team: Team) -> None:
        """ValueError if this architecture cannot run the team (ID architectures and robots outside the pool)."""
        check_team(self.extra, team)


def _mlp(extra: Extra) -> ActorBuilder:
    return lambda obs_dim, cap_dim, hidden, aggregation: MLPActor(obs_dim, cap_dim, extra, hidden)


def _gnn(extra: Extra, extra_in_encoder: bool) -> ActorBuilder:
    return lambda obs_dim, cap_dim, hidden, aggregation: GNNActor(obs_dim, cap_dim, extra, extra_in_encoder, hidden,
                                                                 aggregation)


ARCHS: dict[str, ArchSpec] = {
    spec.name: spec
    for spec in [
        ArchSpec("id_mlp", Extra.ID, False, _mlp(Extra.ID), "ID(MLP): own obs + one-hot pool id"),
        ArchSpec("id_gnn", Extra.ID, True, _gnn(Extra.ID, True), "ID(GNN): one-hot pool id communicated"),
        ArchSpec("ca_mlp", Extra.CAPABILITY, False, _mlp(Extra.CAPABILITY), "CA(MLP): own obs + capability"),
        ArchSpec("ca_gnn", Extra.CAPABILITY, True, _gnn(Extra.CAPABILITY, False), "CA(GNN): capability only at the head"),
        ArchSpec("ca_cc_gnn", Extra.CAPABILITY, True, _gnn(Extra.CAPABILITY, True), "CA+CC(GNN): capability communicated"),
    ]
}


def get_arch(arch: str) -> ArchSpec:
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; valid: {', '.join(ARCHS)}")
    return ARCHS[arch]


def make_actor(arch: str, obs_dim: int, cap_dim: int, hidden: int = 64, aggregation: str = "paper") -> nn.Module:
    """The shared actor of ``arch``: ``forward(obs (B,N,obs_dim), team, adjacency (B,N,N) bool) -> logits (B,N,5)``.

    ``aggregation`` ('paper' or 'reference', GNNs only): see ``capcli.policies.gnn``."""
    return get_arch(arch).builder(obs_dim, cap_dim, hidden, aggregation)


def make_critic(arch: str, obs_dim: int, cap_dim: int, team_size: int, hidden: int = 64) -> CentralCritic:
    """Centralised critic over the actor inputs of ``arch``: ``forward(obs, team) -> values (B, N)``."""
    return CentralCritic(obs_dim, cap_dim, get_arch(arch).extra, team_size, hidden)


__all__ = ["ARCHS", "ArchSpec", "CentralCritic", "get_arch", "make_actor", "make_critic"]
