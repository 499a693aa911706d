"""Timing shared by the side-by-side benchmarks."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np


def interleaved_medians(timers: Sequence[Callable[[], float]], repeats: int) -> list[float]:
    """Each timer's median over `repeats` rounds, the timers taking turns (so that a slow spell of
    a shared machine falls on all of them alike)."""
    rates: list[list[float]] = [[] for _ in timers]
    for _ in range(repeats):
        for r, timed in zip(rates, timers):
            r.append(timed())
    return [float(np.median(r)) for r in rates]
