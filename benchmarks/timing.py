"""Timing shared by the side-by-side benchmarks (import it after `request_host_devices`)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

import ppo
from sweeps import grids
from sweeps.runner import make_cell, trainer_for
from sweeps.variants import parse

SEEDS = 10  # a sweep cell's


def interleaved_medians(timers: Sequence[Callable[[], float]], repeats: int) -> list[float]:
    """Each timer's median over `repeats` rounds, the timers taking turns (so that a slow spell of
    a shared machine falls on all of them alike)."""
    rates: list[list[float]] = [[] for _ in timers]
    for _ in range(repeats):
        for r, timed in zip(rates, timers):
            r.append(timed())
    return [float(np.median(r)) for r in rates]


def cell_parser(doc: str) -> argparse.ArgumentParser:
    """The options of a benchmark that times sweep cells' updates (`update_timer`)."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["MultiHalfCheetah", "MultiWalker2d"])
    parser.add_argument("--variant", default="3A-Sh-Decent")
    parser.add_argument("--grid", default="table", help="whose cpu budget sets the cell's config")
    parser.add_argument("--updates", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timing rounds")
    return parser


def update_timer(task: str, variant: str, grid: str, updates: int, **overrides):
    """(timer, compile s, the cell's PPOConfig): each call of the timer returns the seconds per
    update of `updates` updates of the sweep cell's programs (the cpu budget of `grid`, its task's
    overrides and then `overrides`, SEEDS seeds over the host devices) from the same start."""
    cell = make_cell(task, parse(variant), SEEDS, grids.GRIDS[grid].budgets["cpu"])
    cfg = cell.cfg.replace(**overrides)
    programs = ppo.seed_programs(trainer_for(cell.task, cell.variant.num_racers, cfg), SEEDS, tuple(jax.devices()))
    state = programs.init(ppo.seed_keys(0, SEEDS), 0)
    start = time.perf_counter()
    programs.prepare(updates)
    compile_s = time.perf_counter() - start

    def timed() -> float:
        start = time.perf_counter()
        jax.block_until_ready(programs.run(state, updates))
        return (time.perf_counter() - start) / updates

    return timed, compile_s, cfg
