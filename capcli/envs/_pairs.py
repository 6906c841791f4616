"""Pair geometry for HSN on the P = N (N - 1) / 2 robot pairs i < j, batched over leading dims.

Working on pairs rather than N x N matrices halves the work and keeps every tensor
contiguous; team-dependent pair constants are computed once per reset (``PairRadii``).
Nothing here uses matmul except connectivity, whose 0/1 sums are exact in any order, so
env b's numbers do not depend on the batch it sits in.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch


class Pairs(NamedTuple):
    i: torch.Tensor  # (P,) first robot of each pair
    j: torch.Tensor  # (P,) second robot
    ends: torch.Tensor  # (2P,) i then j: both ends of every pair
    others: torch.Tensor  # (2P,) j then i: the robot at the other end
    to_matrix: torch.Tensor  # (P, N*N) float: pair flags -> symmetric N x N flags
    eye: torch.Tensor  # (N*N,) float identity, flattened


@functools.lru_cache(maxsize=64)
def pairs(n: int, device: torch.device) -> Pairs:
    i, j = torch.triu_indices(n, n, 1, device=device)
    to_matrix = torch.zeros(len(i), n * n, device=device)
    p = torch.arange(len(i), device=device)
    to_matrix[p, i * n + j] = 1.0
    to_matrix[p, j * n + i] = 1.0
    eye = torch.eye(n, device=device).flatten()
    return Pairs(i, j, torch.cat([i, j]), torch.cat([j, i]), to_matrix, eye)


class PairRadii(NamedTuple):
    """Team constants of every pair: radius sums ``(..., P)`` and what the lens area needs.

    The two discs' terms of the lens formula are stacked on a dim of 2 ``(..., 2, P)`` so
    both acos terms cost one op each.
    """

    total: torch.Tensor  # r1 + r2
    total_sq: torch.Tensor  # (r1 + r2)^2
    diff_sq: torch.Tensor  # (r1 - r2)^2
    sq_gap: torch.Tensor  # (r1^2 - r2^2, r2^2 - r1^2), (..., 2, P)
    two_r: torch.Tensor  # (2 r1, 2 r2), (..., 2, P)
    r_sq: torch.Tensor  # (r1^2, r2^2), (..., 2, P)


def norm2(v: torch.Tensor) -> torch.Tensor:
    """Length of 2-vectors ``(..., 2)`` -> ``(...)``; hypot beats a reduction over a dim of 2."""
    x, y = v.unbind(-1)
    return torch.hypot(x, y)


def dot2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dot product of 2-vectors ``(..., 2)`` -> ``(...)``."""
    ax, ay = a.unbind(-1)
    bx, by = b.unbind(-1)
    return torch.addcmul(ax * bx, ay, by)


def pair_radii(radii: torch.Tensor) -> PairRadii:
    p = pairs(radii.shape[-1], radii.device)
    r = torch.stack([radii.index_select(-1, p.i), radii.index_select(-1, p.j)], -2)  # (..., 2, P)
    r1, r2 = r.unbind(-2)
    r_sq = r * r
    sq_gap = r_sq - r_sq.flip(-2)
    total, diff = r1 + r2, r1 - r2
    return PairRadii(total, total * total, diff * diff, sq_gap, 2 * r, r_sq)


def pair_distances(positions: torch.Tensor) -> torch.Tensor:
    """Centre distances of the pairs ``(..., P)``."""
    p = pairs(positions.shape[-2], positions.device)
    return norm2(positions.index_select(-2, p.j) - positions.index_select(-2, p.i))


def reward(d: torch.Tensor, pr: PairRadii) -> torch.Tensor:
    """sum_{i<j} r_ij with D = d - (c_i + c_j): 0.05 - 0.9 |D| if D < 0 else -0.05 - 1.1 |D|."""
    # r_ij = -|D| - 0.1 D + 0.05 (D < 0) - 0.05 (D >= 0): both branches in one expression
    gap = d - pr.total
    overlapping = (gap < 0).sum(-1, dtype=d.dtype)
    return (0.1 * overlapping - 0.05 * d.shape[-1]) - torch.add(gap.abs(), gap, alpha=0.1).sum(-1)


def overlap(d: torch.Tensor, pr: PairRadii) -> torch.Tensor:
    """Sum of the lens areas of the pairs' sensing discs.

    Lens area = r1^2 acos((d^2 + r1^2 - r2^2) / (2 d r1)) + (same for r2) - kite / 2. One
    formula covers all cases: with the acos arguments clamped to [-1, 1] and the kite term
    clamped at 0, discs apart give 0 and a disc inside the other gives pi min(r)^2.
    """
    dd = d.clamp_min(1e-9)
    d2 = dd * dd
    angles = ((d2.unsqueeze(-2) + pr.sq_gap) / (dd.unsqueeze(-2) * pr.two_r)).clamp_(-1, 1).acos_()
    kite = ((pr.total_sq - d2) * (d2 - pr.diff_sq)).clamp_min_(0).sqrt_()
    return (angles * pr.r_sq).sum((-2, -1)) - 0.5 * kite.sum(-1)


_TABLE_MAX_ROBOTS = 6
"""Up to 6 robots (15 pairs, 32768 graphs) connectivity is a table lookup of the edge pattern."""


def _connected_by_squaring(edges: torch.Tensor, n: int) -> torch.Tensor:
    """Edge flags ``(M, P)`` float -> connected ``(M,)``, by repeated squaring of (A + I).

    k squarings cover paths of up to 2^k edges, and N - 1 edges reach every robot of a
    connected team. Boolean products by broadcasting: bmm on many tiny matrices is slower.
    """
    p = pairs(n, edges.device)
    reach = torch.addmm(p.eye, edges, p.to_matrix).view(-1, n, n) > 0
    for _ in range(max(n - 2, 0).bit_length()):
        reach = (reach.unsqueeze(-1) & reach.unsqueeze(-3)).any(-2)
    return reach[:, 0].all(-1)


@functools.lru_cache(maxsize=16)
def _connected_table(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Bit weights ``(P,)`` and connectedness of every edge pattern ``(2^P,)``."""
    n_pairs = n * (n - 1) // 2
    weights = 2.0 ** torch.arange(n_pairs, dtype=torch.float32)
    codes = torch.arange(2**n_pairs)
    patterns = ((codes.unsqueeze(-1) >> torch.arange(n_pairs)) & 1).to(torch.float32)
    return weights.to(device), _connected_by_squaring(patterns, n).to(device)


def connected(d: torch.Tensor, pr: PairRadii, n: int) -> torch.Tensor:
    """One component in the graph with an edge where d_ij < c_i + c_j -> bool ``(...)``."""
    lead = d.shape[:-1]
    if n <= 1:
        return torch.ones(lead, dtype=torch.bool, device=d.device)
    edges = (d < pr.total).to(torch.float32).reshape(-1, d.shape[-1])
    if n <= _TABLE_MAX_ROBOTS:
        weights, table = _connected_table(n, d.device)
        return table.index_select(0, (edges @ weights).long()).reshape(lead)
    return _connected_by_squaring(edges, n).reshape(lead)


def safe_displacement(positions: torch.Tensor, move: torch.Tensor, half_extent: torch.Tensor,
                      safety_distance: float) -> torch.Tensor:
    """Straight-line moves ``(B, N, 2)`` filtered so pairs stay >= ``safety_distance`` (see ``hsn``).

    1. Slide: each end of a pair may close in along the pair's unit vector by half the slack;
       a robot's move becomes the mean of its single-constraint projections over the
       constraints it breaks (a mean of vectors no longer than the move is no longer).
    2. Box: the slid end point is clamped into ``|x| <= hx, |y| <= hy`` (a projection onto a
       box that holds the start, so again no longer).
    3. Scale back by the largest factor in [0, 1] that meets every half-plane budget; the
       box holds the start and the end, so it holds the scaled end too.
    """
    b, n = move.shape[:2]
    p = pairs(n, move.device)
    # One row per pair end ``(B, 2P, ...)``: the robot at this end and the robot at the other.
    rel = positions.index_select(1, p.others) - positions.index_select(1, p.ends)
    d = norm2(rel)
    unit = rel / d.clamp_min(1e-9).unsqueeze(-1)
    budget = d.mul(0.5).sub_(0.5 * safety_distance).clamp_min_(1e-12)  # half the slack; eps: no 0/0 below
    excess = (dot2(move.index_select(1, p.ends), unit) - budget).clamp_min_(0)
    push = torch.cat([excess.unsqueeze(-1) * unit, excess.sign().unsqueeze(-1)], -1)  # 3rd: count
    total = torch.zeros(b, n, 3, dtype=move.dtype, device=move.device).index_add_(1, p.ends, push)
    slid = move - total[..., :2] / total[..., 2:].clamp_min(1.0)
    slid = torch.minimum(torch.maximum(positions + slid, -half_extent), half_extent) - positions
    # ratio == 1 exactly where a budget is met, else budget / toward
    ratio = budget / torch.maximum(dot2(slid.index_select(1, p.ends), unit), budget)
    scale = torch.ones(b, n, dtype=move.dtype, device=move.device).scatter_reduce_(
        1, p.ends.expand(b, -1), ratio, "amin"
    )
    return slid * scale.unsqueeze(-1)
