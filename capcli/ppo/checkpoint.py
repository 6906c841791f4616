"""Checkpoints of a training run: save (atomically), restore into freshly built parts, and every
RNG state as plain tensors/lists. Everything here round-trips through ``torch.load(weights_only=True)``.

Every checkpoint carries ``"identity"`` (``capcli.store.identity``): the run's experiment, env, arch,
seed, steps and config digest as plain str/int values, so a checkpoint copied into another run's
folder is refused by evaluate and resume instead of being credited to that folder.
"""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capcli.ppo.parts import Parts
from capcli.ppo.rollout import EpisodeStats
from capcli.schema import TrainConfig
from capcli.store.checksum import read_verified, write_checked
from capcli.store.identity import identity_of


def config_dict(cfg: TrainConfig) -> dict:
    """Plain nested dict of the config."""
    return dataclasses.asdict(cfg)


def checkpoint(
    parts: Parts, cfg: TrainConfig, obs: torch.Tensor, stats: EpisodeStats, steps: int, updates: int
) -> dict:
    env = parts.env
    meta = {"arch": cfg.arch.name, "env": cfg.env.name, "variant": cfg.env.variant, "obs_dim": env.obs_dim,
            "cap_dim": env.cap_dim, "hidden": cfg.arch.hidden, "aggregation": cfg.arch.aggregation,
            "team_size": cfg.env.team_size, "steps": steps,
            "comm_radius": cfg.env.comm_radius, "seed": cfg.seed,
            "arch_config": dataclasses.asdict(cfg.arch)}  # every setting of the actor, a plugin's own included
    config = config_dict(cfg)
    return {
        "meta": meta,
        "identity": identity_of(config, steps),
        "config": config,
        "actor": parts.actor.state_dict(),
        "critic": parts.critic.state_dict(),
        "target_critic": parts.target_critic.state_dict(),
        "optimizer": parts.optimizer.state_dict(),
        "counters": {"steps": steps, "updates": updates},
        "env": env.state_dict(),
        "resampler": parts.resampler.state_dict(),
        "obs": obs.clone(),
        "stats": stats.state_dict(),
        "rng": rng_state(parts.generator),
    }


def restore(ckpt: dict, parts: Parts, cfg: TrainConfig, stats: EpisodeStats) -> tuple[torch.Tensor, int, int]:
    """Load a checkpoint into freshly built parts; returns (obs, steps, updates)."""
    meta = ckpt["meta"]
    saved = ckpt["config"]
    mismatch = [
        f"{key}: checkpoint {old!r}, config {new!r}"
        for key, old, new in [
            ("arch", meta["arch"], cfg.arch.name), ("env", meta["env"], cfg.env.name),
            ("team_size", meta["team_size"], cfg.env.team_size), ("hidden", meta["hidden"], cfg.arch.hidden),
            ("num_envs", saved["algo"]["num_envs"], cfg.algo.num_envs),
            ("num_steps", saved["algo"]["num_steps"], cfg.algo.num_steps),
        ]
        if old != new
    ]
    if mismatch:
        raise ValueError("cannot resume: the checkpoint was made with another setup (" + "; ".join(mismatch) + ")")
    parts.actor.load_state_dict(ckpt["actor"])
    parts.critic.load_state_dict(ckpt["critic"])
    parts.target_critic.load_state_dict(ckpt["target_critic"])
    parts.optimizer.load_state_dict(ckpt["optimizer"])
    parts.env.load_state_dict(ckpt["env"])
    parts.resampler.load_state_dict(ckpt["resampler"])
    stats.load_state_dict(ckpt["stats"])
    load_rng_state(ckpt["rng"], parts.generator)
    return ckpt["obs"].to(parts.device), int(ckpt["counters"]["steps"]), int(ckpt["counters"]["updates"])


def save(state: dict, path: Path) -> None:
    """Write a checkpoint atomically (a reader never sees half a file), with its sha256 sidecar."""
    import io

    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_checked(path, buffer.getvalue())


def load(path: Path, device: torch.device) -> dict:
    """A checkpoint, after checking it against its checksum (``CorruptCheckpointError`` names the file)."""
    import io

    data, _ = read_verified(path)
    return torch.load(io.BytesIO(data), map_location=device, weights_only=True)


def rng_state(generator: torch.Generator) -> dict[str, Any]:
    """Every random stream the training loop may touch, in weights_only-loadable form."""
    np_state = np.random.get_state()  # the legacy tuple (legacy=True, the default), never the dict form
    assert isinstance(np_state, tuple)
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np_state
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": {"name": np_name, "keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                  "has_gauss": int(np_has_gauss), "gauss": float(np_gauss)},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def load_rng_state(state: dict[str, Any], generator: torch.Generator) -> None:
    # RNG states are CPU byte tensors even when the checkpoint was mapped onto a GPU.
    torch.set_rng_state(state["torch"].cpu())
    generator.set_state(state["generator"].cpu())
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
