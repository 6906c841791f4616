"""The study's vocabulary: envs, architectures, splits, team sizes, episode lengths, capability dims.

Torch-free and import-free on purpose: the envs, the policies, evaluation, the teams module,
the report and its synthetic data all read these facts from here, so each is written once.
"""

from __future__ import annotations

ENVS: tuple[str, ...] = ("hsn", "hmt")
"""Heterogeneous sensor network, heterogeneous material transport."""
EPISODE_STEPS: dict[str, int] = {"hsn": 81, "hmt": 100}
"""Decision steps per episode (the time limit)."""
CAP_DIMS: dict[str, int] = {"hsn": 1, "hmt": 2}
"""Capability dims per robot: HSN sensing radius; HMT (lumber, concrete) capacity."""
PAPER_TOTAL_STEPS: dict[str, int] = {"hsn": 20_000_000, "hmt": 40_000_000}
"""The paper's training budget per run, in env steps: what a report's budget share is measured against."""

ARCHS: tuple[str, ...] = ("id_mlp", "id_gnn", "ca_mlp", "ca_gnn", "ca_cc_gnn")
"""Architectures in the study's order (ID baselines first)."""
ID_ARCHS: tuple[str, ...] = ("id_mlp", "id_gnn")
"""Architectures that carry a pool ID instead of a capability: they cannot act for new robots."""

SPLITS: tuple[str, ...] = ("train", "new-teams", "new-robots", "large-teams")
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


def uses_ids(arch: str) -> bool:
    return arch in ID_ARCHS


def applies(env: str, split: str, arch: str) -> bool:
    """ID architectures have no ID for a robot never seen in training, so they skip new-robots."""
    return not (split == "new-robots" and uses_ids(arch))
