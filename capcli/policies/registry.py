"""The architectures: one ``ArchSpec`` per name (adding one means one entry in ``ARCHS``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import nn

from capcli import study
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
        return study.uses_ids(self.name)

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


def _extra(name: str) -> Extra:
    """ID architectures (``capcli.study.ID_ARCHS``) append the pool id; the others the capability."""
    return Extra.ID if study.uses_ids(name) else Extra.CAPABILITY


ARCHS: dict[str, ArchSpec] = {
    spec.name: spec
    for spec in [
        ArchSpec("id_mlp", _extra("id_mlp"), False, _mlp(_extra("id_mlp")), "ID(MLP): own obs + one-hot pool id"),
        ArchSpec(
            "id_gnn", _extra("id_gnn"), True, _gnn(_extra("id_gnn"), True), "ID(GNN): one-hot pool id communicated"
        ),
        ArchSpec("ca_mlp", _extra("ca_mlp"), False, _mlp(_extra("ca_mlp")), "CA(MLP): own obs + capability"),
        ArchSpec(
            "ca_gnn", _extra("ca_gnn"), True, _gnn(_extra("ca_gnn"), False), "CA(GNN): capability only at the head"
        ),
        ArchSpec(
            "ca_cc_gnn",
            _extra("ca_cc_gnn"),
            True,
            _gnn(_extra("ca_cc_gnn"), True),
            "CA+CC(GNN): capability communicated",
        ),
    ]
}


def get_arch(arch: str) -> ArchSpec:
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; valid: {', '.join(ARCHS)}")
    return ARCHS[arch]


def make_actor(arch: str, obs_dim: int, cap_dim: int, hidden: int = 64, aggregation: str = "paper") -> nn.Module:
    """The shared actor of ``arch``: ``forward(obs (B,N,obs_dim), team, adjacency (B,N,N) bool) -> logits (B,N,5)``."""
    return get_arch(arch).builder(obs_dim, cap_dim, hidden, aggregation)


def make_critic(arch: str, obs_dim: int, cap_dim: int, team_size: int, hidden: int = 64) -> CentralCritic:
    """Centralised critic over the actor inputs of ``arch``: ``forward(obs, team) -> values (B, N)``."""
    return CentralCritic(obs_dim, cap_dim, get_arch(arch).extra, team_size, hidden)

