"""Is the cluster engine that a sweep asks for installed and reachable? One message if not.

``check_launcher(overrides)`` is what ``capcli train`` calls before it hands the sweep to Hydra:
it reads ``hydra/launcher=...`` from the overrides and, for Slurm (``submitit_slurm``) or Ray
(``ray`` = hydra-ray-launcher, ``capcli_ray`` = capcli's own plugin), raises ``UserError``
with what to install or start. Other launchers (basic, joblib, submitit_local) need nothing.
No check imports torch, and the Ray check does not connect to Ray (a TCP probe of its GCS).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from collections.abc import Mapping, Sequence
from importlib.util import find_spec
from pathlib import Path

from capcli.errors import UserError

SLURM_LAUNCHERS = ("submitit_slurm",)
RAY_LAUNCHERS = ("ray", "capcli_ray")
SLURM_START = "scripts/slurm/start.sh"


def requested_launcher(overrides: Sequence[str]) -> str | None:
    """The ``hydra/launcher`` option named in the overrides (last one wins), or None."""
    name = None
    for override in overrides:
        key, sep, value = override.lstrip("+~").partition("=")
        if sep and key in ("hydra/launcher", "hydra.launcher"):
            name = value.strip()
    return name


def _override(overrides: Sequence[str], *keys: str) -> str | None:
    value = None
    for override in overrides:
        key, sep, v = override.lstrip("+").partition("=")
        if sep and key in keys:
            value = v.strip().strip("'\"")
    return value


def check_launcher(overrides: Sequence[str], env: Mapping[str, str] | None = None) -> None:
    """Raise ``UserError`` if the launcher the overrides ask for cannot be used here."""
    env = os.environ if env is None else env
    launcher = requested_launcher(overrides)
    if launcher in SLURM_LAUNCHERS:
        check_slurm(env)
    elif launcher in RAY_LAUNCHERS:
        address = _override(overrides, "hydra.launcher.ray.init.address", "hydra.launcher.address")
        if address is None and launcher == "capcli_ray":
            address = "auto"  # capcli_ray's default; hydra-ray-launcher's is null (a private local Ray)
        check_ray(launcher, address, env)


# --- Slurm ------------------------------------------------------------------------------------


def check_slurm(env: Mapping[str, str] | None = None, timeout_s: float = 15.0) -> None:
    env = dict(os.environ if env is None else env)
    if find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        raise UserError("hydra/launcher=submitit_slurm needs hydra-submitit-launcher: "
                        "pip install hydra-submitit-launcher")
    missing = [tool for tool in ("sbatch", "squeue", "scontrol") if shutil.which(tool, path=env.get("PATH")) is None]
    if missing:
        raise UserError(
            f"hydra/launcher=submitit_slurm needs Slurm's commands, and {', '.join(missing)} is not on PATH: run "
            "capcli on a node of your Slurm cluster (a login node), or install Slurm (Debian/Ubuntu: "
            f"apt-get install slurm-wlm munge) and start a single-node cluster with {SLURM_START}"
        )
    try:
        ping = subprocess.run(["scontrol", "ping"], capture_output=True, text=True, timeout=timeout_s, env=env)
        answer = (ping.stdout + ping.stderr).strip()
        up = ping.returncode == 0 and "is UP" in answer
    except (OSError, subprocess.TimeoutExpired) as err:
        up, answer = False, str(err)
    if not up:
        conf = env.get("SLURM_CONF") or "/etc/slurm/slurm.conf"
        raise UserError(
            f"hydra/launcher=submitit_slurm: the Slurm controller does not answer ({_first_line(answer)}; "
            f"config {conf}). Start it (on this machine: {SLURM_START}, then export the SLURM_CONF it prints), "
            "or point SLURM_CONF at your cluster's slurm.conf"
        )


def _first_line(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0][:200] if lines else "no answer"


# --- Ray ----------------------------------------------------------------------------------------


def check_ray(launcher: str, address: str | None, env: Mapping[str, str] | None = None,
              timeout_s: float = 3.0) -> None:
    env = os.environ if env is None else env
    if find_spec("ray") is None:
        raise UserError(f"hydra/launcher={launcher} needs Ray: pip install 'capcli[ray]' "
                        "(or pip install 'ray[default]'), then start a cluster with `ray start --head`")
    plugin = "hydra_plugins.hydra_ray_launcher" if launcher == "ray" else "hydra_plugins.capcli_ray_launcher"
    if find_spec(plugin) is None:
        what = "pip install hydra-ray-launcher" if launcher == "ray" else "pip install 'capcli[ray]'"
        raise UserError(f"hydra/launcher={launcher} needs its Hydra plugin {plugin}: {what}")
    if address in (None, "", "null", "local"):
        address = env.get("RAY_ADDRESS") or None
        if address is None:
            return  # ray.init() starts a private local Ray in the capcli process: nothing to reach
    target = resolve_ray_address(address, env)
    if target is None:
        raise UserError(
            f"hydra/launcher={launcher} with address={address}: no running Ray cluster was found on this machine. "
            "Start one with `ray start --head` (or set RAY_ADDRESS / the launcher's address to your cluster's head)"
        )
    host, port = target
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as err:
        raise UserError(
            f"hydra/launcher={launcher}: the Ray cluster at {host}:{port} does not answer ({err.strerror or err}). "
            "Start it with `ray start --head` on the head node, or fix the address"
        ) from None


def resolve_ray_address(address: str, env: Mapping[str, str] | None = None) -> tuple[str, int] | None:
    """(host, port) of the Ray cluster that ``address`` names (``auto``: the last ``ray start`` here)."""
    env = os.environ if env is None else env
    if env.get("RAY_ADDRESS"):
        address = env["RAY_ADDRESS"]
    if address == "auto":
        current = _current_cluster(env)
        if current is None:
            return None
        address = current
    address = address.removeprefix("ray://").removeprefix("http://").removeprefix("https://")
    host, _, port = address.rpartition(":")
    if not host:
        host, port = port, "6379"
    try:
        return host, int(port.split("/")[0])
    except ValueError:
        return None


def _current_cluster(env: Mapping[str, str]) -> str | None:
    # Ray writes the GCS address of the last `ray start --head` here (ray._private.utils.read_ray_address).
    temp = Path(env.get("RAY_TMPDIR") or "/tmp") / "ray" / "ray_current_cluster"
    try:
        text = temp.read_text().strip()
    except OSError:
        return None
    return text or None
