"""Tasks the benchmarks send to worker processes (importable by ``spawn`` workers)."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["warm", "forward_shard", "matmul_rate"]


def warm(predictor, seconds: float) -> int:
    """Import everything, run the predictor once, then hold the worker ``seconds`` so that the
    next warm task goes to another worker. Returns the worker's pid."""
    import os

    import sparc.simulation  # noqa: F401  (the closed loop's imports)

    predictor.predict(np.zeros((8, predictor.history, predictor.features), np.float32))
    time.sleep(seconds)
    return os.getpid()


def forward_shard(predictor, size: int, steps: int, seed: int) -> float:
    """``steps`` forward passes of ``predictor.predict`` on one float32 window batch
    ``(size, H, F)``, as the closed loop makes for one shard. Returns the seconds spent in them."""
    windows = np.random.default_rng(seed).standard_normal((size, predictor.history, predictor.features))
    windows = windows.astype(np.float32)
    start = time.perf_counter()
    for _ in range(steps):
        predictor.predict(windows)
    return time.perf_counter() - start


def matmul_rate(size: int, repeats: int) -> float:
    """float32 FLOP/s of ``repeats`` products of two ``(size, size)`` matrices in this worker
    (the machine's matrix-multiply peak, one worker per core)."""
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2.0 * size**3 * repeats / (time.perf_counter() - start)
