"""Using a trained actor: load it from a checkpoint, sample or pick its actions."""

from __future__ import annotations

from pathlib import Path

import torch

from capcli.envs.api import Team
from capcli.policies.protocol import Actor
from capcli.policies.registry import arch_config, build_actor


def sample_actions(logits: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Categorical samples by the Gumbel-max trick (one rand call, reproducible with ``generator``)."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    gumbel = -torch.log(-torch.log(u.clamp_(1e-20, 1.0 - 1e-7)))
    return (logits + gumbel).argmax(-1)


def load_actor(checkpoint_path: str | Path, device: str | torch.device = "cpu") -> tuple[Actor, dict]:
    """The trained actor of a checkpoint (eval mode, on ``device``) and the checkpoint's meta; ``UserError`` naming the
    file when it is not a capcli checkpoint (its ``.sha256`` sidecar, a truncated file, another program's)."""
    from capcli.errors import UserError

    try:
        ckpt = torch.load(checkpoint_path, map_location=device, weights_only=True)
    except Exception as err:  # torch's unpickler raises whatever the bytes lead it to (IndexError for a text file)
        hint = (f"; give the checkpoint itself ({Path(checkpoint_path).with_suffix('')}), not its checksum file"
                if str(checkpoint_path).endswith(".sha256") else "")
        detail = (str(err).strip().splitlines() or [""])[0][:160]  # torch's own can run to a page
        raise UserError(f"{checkpoint_path} is not a capcli checkpoint ({type(err).__name__}: {detail}){hint}"
                        ) from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("meta"), dict) or "actor" not in ckpt:
        raise UserError(f"{checkpoint_path} is not a capcli checkpoint (no actor and meta in it)")
    return actor_from_checkpoint(ckpt, device), ckpt["meta"]


def actor_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu") -> Actor:
    """The trained actor of a loaded checkpoint (eval mode, on ``device``)."""
    meta = ckpt["meta"]
    # ``arch_config`` holds every setting (an architecture's own too); older checkpoints name hidden, aggregation
    settings = dict(meta.get("arch_config") or {"hidden": meta["hidden"], "aggregation": meta.get("aggregation",
                                                                                                  "paper")})
    settings.pop("name", None)
    actor = build_actor(arch_config(meta["arch"], **settings), meta["obs_dim"], meta["cap_dim"]).to(device)
    actor.load_state_dict(ckpt["actor"])
    return actor.eval()


@torch.no_grad()
def act(actor: Actor, obs: torch.Tensor, team: Team, adjacency: torch.Tensor, *, greedy: bool = True,
        generator: torch.Generator | None = None) -> torch.Tensor:
    """Actions ``(B, N)`` long: argmax of the logits, or samples drawn with ``generator``."""
    logits = actor(obs, team, adjacency)
    return logits.argmax(-1) if greedy else sample_actions(logits, generator)
