"""Counter-based random numbers: every draw is a hash of (seed, env index, episode, stream, k).

Why not one ``torch.Generator``: with a shared stream, env b's start state would depend on
how many envs sit before it in the batch and on which envs a masked reset touched. Hashing
the counters makes env b's draws a function of its own identity and history only, so env b
of a B=512 batch equals the same env run alone (``env_offset=b``), a masked reset leaves the
other envs' futures unchanged, and ``state_dict`` only needs the per-env episode counters.

The hash is Chris Wellons' ``lowbias32`` on uint32 values held in int64 tensors (torch has no
full uint32 arithmetic); products wrap in int64 and are masked back to 32 bits.
"""

from __future__ import annotations

import torch

_M32 = 0xFFFFFFFF


def mix32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit avalanche hash of int64 tensors holding values in [0, 2**32)."""
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _M32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)


def episode_keys(seed: int, env_index: torch.Tensor, episode: torch.Tensor, stream: int) -> torch.Tensor:
    """One 32-bit key per env ``(B,)`` for draws of one ``stream`` in one episode."""
    base = torch.tensor(
        [(seed & _M32) ^ (stream * 0x9E3779B9 & _M32), (seed >> 32) & _M32], dtype=torch.long, device=env_index.device
    )
    key = mix32(mix32(base[0:1]) ^ base[1:2])
    key = mix32(key ^ (env_index & _M32))
    return mix32(key ^ (episode & _M32))


def uniform(keys: torch.Tensor, n: int) -> torch.Tensor:
    """``(B, n)`` float32 in [0, 1) from per-env keys ``(B,)``; draw k depends only on (key, k)."""
    k = torch.arange(n, dtype=torch.long, device=keys.device)
    h = mix32(mix32(keys[:, None] ^ (k * 0x85EBCA6B & _M32)) ^ 0x27D4EB2F)
    return (h >> 8).to(torch.float32) * (1.0 / (1 << 24))
