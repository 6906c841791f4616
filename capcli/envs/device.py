"""The device a command runs on, from its name ("cpu", "cuda", "cuda:1", "auto"), checked before anything is built."""

from __future__ import annotations

import torch


def resolve_device(name: str) -> torch.device:
    """``torch.device`` of ``name``; "auto" is CUDA where there is one. ValueError naming what would be right for a
    name torch does not know, or CUDA asked for where there is none."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {name!r}; use cpu, cuda, cuda:<index> or auto") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but CUDA is not available here; use device=cpu or device=auto")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"device {name!r} asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device {name!r}: capcli runs on cpu or cuda")
    return device
