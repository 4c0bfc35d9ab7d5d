"""Timing helpers shared by the benchmarks: GC kept out of the timed calls, one stats summary."""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray


@contextlib.contextmanager
def gc_out_of_timing(*, freeze: bool = True) -> Iterator[None]:
    """As in the control loop: the heap frozen, automatic collection off (collect untimed inside)."""
    was_on = gc.isenabled()
    gc.collect()
    if freeze:
        gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        if freeze:
            gc.unfreeze()
        if was_on:
            gc.enable()


def stats_ms(ms: NDArray[np.float64] | list[float]) -> dict[str, float]:
    """Median, p99 and max of timings [ms]."""
    a = np.asarray(ms, dtype=float)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(np.max(a))}
