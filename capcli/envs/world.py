"""World geometry of each env (arena, zones, seconds per decision step), from the env modules.

Written into every episode file's metadata so Foxglove and ``capcli replay`` draw an episode
from the file alone; ``store.episodes.scene`` falls back to it for files that lack it.
"""

from __future__ import annotations

from typing import Any

from capcli.envs import hmt, hsn


def world_geometry(env_name: str) -> dict[str, Any]:
    """Arena ``[x0, x1, y0, y1]``, zones (name, centre, radius) and ``step_seconds`` of ``env_name``."""
    if env_name == "hsn":
        (x, y) = hsn.ARENA
        return {"arena": [-x, x, -y, y], "zones": [], "step_seconds": hsn.SUBSTEPS * hsn.DT}
    if env_name == "hmt":
        zones = [("lumber depot", hmt.LUMBER_DEPOT), ("concrete depot", hmt.CONCRETE_DEPOT),
                 ("construction site", hmt.SITE)]
        return {
            "arena": [-1.0, 1.0, -1.0, 1.0],
            "zones": [{"name": name, "center": list(centre), "radius": hmt.ZONE_RADIUS} for name, centre in zones],
            "step_seconds": hmt.DT,
        }
    raise ValueError(f"no world geometry for env {env_name!r}; expected hsn or hmt")
