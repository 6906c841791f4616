"""The roofline of ``capcli bench train``: how much arithmetic a PPO update asks of the core, and how fast the
core can do it.

- FLOPs per env step of the networks' rollout and update work, counted from the shapes of their matrix
  products (torch's ``FlopCounterMode``, which counts 2 m n k per m x k by k x n product, backward included;
  element-wise work is not counted, so the shares below are of the products' arithmetic).
- The core's FP32 and BF16 peaks: a large square matmul (2048^3 by default), timed on the current torch thread
  count, the fastest of a few repeats.

``achieved / peak`` then says what share of the hardware's arithmetic the training loop uses, not only what
PyTorch's speed on these shapes is.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import torch

from capcli.ppo.parts import has_bf16_instructions  # noqa: F401 (the roofline's name for it)


class Peaks(NamedTuple):
    fp32_gflops: float
    bf16_gflops: float
    threads: int


def count_flops(work: Callable[[], object]) -> int:
    """The matrix products' FLOPs of one call of ``work`` (forward and backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        work()
    return int(counter.get_total_flops())


def matmul_gflops(dtype: torch.dtype, n: int = 2048, repeats: int = 3) -> float:
    """GFLOP/s of an n x n by n x n matmul in ``dtype`` on this process's torch threads (fastest of ``repeats``)."""
    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    torch.mm(a, b)  # the first call allocates and picks a kernel
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def measure_peaks(n: int = 2048, repeats: int = 3) -> Peaks:
    """The core's FP32 and BF16 matmul peaks on the current thread count."""
    return Peaks(matmul_gflops(torch.float32, n, repeats), matmul_gflops(torch.bfloat16, n, repeats),
                 torch.get_num_threads())
