"""Each env's columns of an evaluation episode summary (the ``/episode`` topic), from its per-step metrics.

An env spec names its function (``EnvSpec.summary``); HSN's and HMT's are here. Field names are the ones the
report reads (the spec's ``metrics`` and ``by_step``).
Series are time-major ``(T, B)``; entries at ``t >= length[b]`` are not env b's and are masked.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def _at(series: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``series[step[b], b]`` for a ``(T, B)`` series."""
    return series.gather(0, step.unsqueeze(0)).squeeze(0)


def _by_step(series: torch.Tensor, length: torch.Tensor, max_steps: int) -> torch.Tensor:
    """``(max_steps, B)``: the series of each episode, padded with its last value (as the paper's figures do)."""
    t = torch.arange(max_steps).unsqueeze(1)
    return series.gather(0, torch.minimum(t, length.unsqueeze(0) - 1).expand(-1, series.shape[1]))


def _rounded(x: torch.Tensor) -> list:
    """Fractions to 6 decimals: float32 noise in JSON is bytes, not information."""
    return np.round(x.double().numpy(), 6).tolist()


def hsn_columns(m: dict[str, torch.Tensor], length: torch.Tensor, alive: torch.Tensor, terminated: torch.Tensor,
                quotas: torch.Tensor | None, max_steps: int) -> dict[str, list]:
    last = length - 1
    return dict(
        overlap=((m["overlap"] * alive).sum(0) / length).tolist(),
        connected_final=(_at(m["connected"], last) > 0.5).tolist(),
        connected_frac=((m["connected"] * alive).sum(0) / length).tolist(),
        violations=(m["violations"] * alive).sum(0).tolist(),
        collisions=(m["collisions"] * alive).sum(0).tolist(),
        boundary_violations=(m["boundary_violations"] * alive).sum(0).tolist(),
        connected_by_step=(_by_step(m["connected"], length, max_steps) > 0.5).T.tolist(),
    )


def hmt_columns(m: dict[str, torch.Tensor], length: torch.Tensor, alive: torch.Tensor, terminated: torch.Tensor,
                quotas: torch.Tensor | None, max_steps: int) -> dict[str, list]:
    if quotas is None:
        raise ValueError("an HMT episode summary needs the episodes' quotas")
    last = length - 1
    return dict(
        steps_to_quota=torch.where(terminated, length, max_steps).tolist(),
        quota_met=(_at(m["quota_met"], last) > 0.5).tolist(),
        surplus=_at(m["surplus"], last).tolist(),
        quota_lumber=quotas[:, 0].round().long().tolist(),
        quota_concrete=quotas[:, 1].round().long().tolist(),
        quota_met_by_step=(_by_step(m["quota_met"], length, max_steps) > 0.5).T.tolist(),
        lumber_remaining_by_step=_rounded(_by_step(m["lumber_remaining"], length, max_steps).T),
        concrete_remaining_by_step=_rounded(_by_step(m["concrete_remaining"], length, max_steps).T),
    )


SUMMARY_COLUMNS: dict[str, Callable[..., dict[str, list]]] = {"hsn": hsn_columns, "hmt": hmt_columns}
"""capcli's own envs' (the registry's specs name the same functions)."""


def summary_columns(env_name: str, metrics: dict[str, torch.Tensor], length: torch.Tensor, terminated: torch.Tensor,
                    quotas: torch.Tensor | None, max_steps: int) -> dict[str, Any]:
    """The env's own columns, one list entry per episode of the batch ({} for an env whose spec has none)."""
    from capcli import registry
    from capcli.specs import resolve

    columns = resolve(registry.get_env(env_name).summary)  # ValueError for an env the registry does not know
    if columns is None or not metrics:
        return {}
    alive = (torch.arange(next(iter(metrics.values())).shape[0]).unsqueeze(1) < length).float()
    return columns(metrics, length, alive, terminated, quotas, max_steps)
