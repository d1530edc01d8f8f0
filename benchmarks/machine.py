"""The machine's own limit that the benchmarks report their rates against."""

from __future__ import annotations

import time

import torch


def matmul_gflops(dtype: torch.dtype, max_size: int = 2048, seconds: float = 1.0) -> float:
    """Measured matrix-multiply peak [GFLOP/s]: the best of square multiplies for `seconds`.

    The size doubles from 256 up to `max_size` while one multiply takes under 0.1 s, so that a
    dtype the CPU only emulates (bfloat16 without AVX-512: about 1 GFLOP/s on one core) is
    measured in seconds rather than in the tens of minutes 2048³ would take there.
    """
    size = 256
    while True:
        a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
        start = time.perf_counter()
        torch.mm(a, b)
        if size >= max_size or time.perf_counter() - start >= 0.1:
            break
        size *= 2
    best, start = 0.0, time.perf_counter()
    while best == 0.0 or time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = max(best, 2 * size**3 / (time.perf_counter() - t0) / 1e9)
    return best
