"""The study's vocabulary: capcli's own envs and architectures, splits, team sizes, episode lengths, capability
dims, as read from their specs in ``capcli.registry`` (so each fact is written once, in its spec).

Torch-free: the envs, the policies, evaluation, the teams module, the report and its synthetic data read
these. The tuples hold capcli's own (built-in) envs and archs; a plugin's are found through the registry
(``uses_ids`` and ``applies`` answer for those too). The paper's claims name the paper's archs and envs
themselves (``capcli.report.claims``).
"""

from __future__ import annotations

from capcli import registry
from capcli.specs import SPLITS

ENVS: tuple[str, ...] = registry.builtin_env_names()
"""Heterogeneous sensor network, heterogeneous material transport."""
EPISODE_STEPS: dict[str, int] = {s.name: s.episode_steps for s in registry.BUILTIN_ENVS}
"""Decision steps per episode (the time limit)."""
CAP_DIMS: dict[str, int] = {s.name: s.cap_dim for s in registry.BUILTIN_ENVS}
"""Capability dims per robot: HSN sensing radius; HMT (lumber, concrete) capacity."""
PAPER_TOTAL_STEPS: dict[str, int] = {s.name: s.paper_total_steps for s in registry.BUILTIN_ENVS
                                     if s.paper_total_steps}
"""The paper's training budget per run, in env steps: what a report's budget share is measured against."""

ARCHS: tuple[str, ...] = registry.builtin_arch_names()
"""Architectures in the study's order (ID baselines first)."""
ID_ARCHS: tuple[str, ...] = tuple(s.name for s in registry.BUILTIN_ARCHS if s.uses_ids)
"""Architectures that carry a pool ID instead of a capability: they cannot act for new robots."""

TEAM_SIZES: dict[str, tuple[int, ...]] = {
    "train": (4,),
    "new-teams": (3, 4, 5),
    "new-robots": (3, 4, 5),
    "large-teams": (8, 10, 15),
}
"""Default team sizes of each evaluation split."""
TRAINING_TEAM_SIZE = 4
NUM_TRAINING_TEAMS = 5
TRAINING_TEAM_SIZES: dict[str, tuple[int, ...]] = {env: (TRAINING_TEAM_SIZE,) for env in ENVS}
"""The team sizes each env's training pool comes in (``capcli.envs.teams.training_teams``: the paper's 5
teams of 4). A run trains on those teams, so ``env.team_size`` must be one of these; other sizes are for
evaluation (``capcli evaluate --sizes``)."""
MIN_EVAL_TEAM_SIZE: dict[str, tuple[int, str]] = {
    "hsn": (2, "HSN's reward sums over pairs of robots, so a team of 1 scores 0.000, the best possible return, "
               "whatever it does"),
}
"""Per env, the smallest team its metrics mean anything for, and why (envs not listed: 1)."""

__all__ = ["ARCHS", "CAP_DIMS", "ENVS", "EPISODE_STEPS", "ID_ARCHS", "NUM_TRAINING_TEAMS", "PAPER_TOTAL_STEPS",
           "SPLITS", "TEAM_SIZES", "TRAINING_TEAM_SIZE", "applies", "uses_ids"]


def uses_ids(arch: str) -> bool:
    """Whether ``arch`` (capcli's or a plugin's) reads pool ids; False for a name the registry does not know."""
    spec = registry.find_arch(arch)
    return spec is not None and spec.uses_ids


def applies(env: str, split: str, arch: str) -> bool:
    """Whether ``split`` applies to (``env``, ``arch``): ID architectures have no ID for a robot never seen in
    training, so they skip new-robots; an env may leave splits out (``EnvSpec.splits``)."""
    spec = registry.find_env(env)
    if spec is not None and split not in spec.splits:
        return False
    return not (split == "new-robots" and uses_ids(arch))
