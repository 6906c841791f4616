"""World geometry of each env (arena, zones, seconds per decision step), from the env modules.

Written into every episode file's metadata so Foxglove and ``capcli replay`` draw an episode
from the file alone; ``store.episodes.scene`` falls back to it for files that lack it.
"""

from __future__ import annotations

import copy
from typing import Any

from capcli import registry
from capcli.envs import hmt, hsn
from capcli.specs import GENERIC_WORLD, resolve


def hsn_geometry() -> dict[str, Any]:
    (x, y) = hsn.ARENA
    return {"arena": [-x, x, -y, y], "zones": [], "step_seconds": hsn.SUBSTEPS * hsn.DT}


def hmt_geometry() -> dict[str, Any]:
    zones = [("lumber depot", hmt.LUMBER_DEPOT), ("concrete depot", hmt.CONCRETE_DEPOT),
             ("construction site", hmt.SITE)]
    return {
        "arena": [-1.0, 1.0, -1.0, 1.0],
        "zones": [{"name": name, "center": list(centre), "radius": hmt.ZONE_RADIUS} for name, centre in zones],
        "step_seconds": hmt.DT,
    }


def world_geometry(env_name: str) -> dict[str, Any]:
    """Arena ``[x0, x1, y0, y1]``, zones (name, centre, radius) and ``step_seconds`` of ``env_name``: its spec's
    ``geometry``, or the generic square (``capcli.specs.GENERIC_WORLD``) when it gives none."""
    spec = registry.get_env(env_name)  # ValueError for an env the registry does not know
    geometry = resolve(spec.geometry)
    return dict(geometry()) if geometry is not None else copy.deepcopy(GENERIC_WORLD)
