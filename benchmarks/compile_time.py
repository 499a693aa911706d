"""Seconds to trace, lower and compile each program of sweep cells, and what a second cell reuses.

    python benchmarks/compile_time.py [--task MultiHopper] [--variants 2A-Sh-Decent 2A-Sh-Decent-Comp SA]
                                      [--grid smoke] [--seeds 2]

For each cell in turn (the sweep's own `trainer_for` and `SeedPrograms`, sharded over one host
device per core), the init, one chunk of updates and the evaluation are traced, lowered and
compiled with JAX's ahead-of-time stages; a cell whose programs were built by an earlier cell
reports the time it actually spent (near zero). XLA's persistent cache is off unless
JAX_COMPILATION_CACHE_DIR is set, so these are cold numbers.
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices

request_host_devices()  # before JAX's first use; XLA_FLAGS that set a count win

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
from tabulate import tabulate  # noqa: E402

import ppo  # noqa: E402
from sweeps import grids  # noqa: E402
from sweeps.runner import make_cell, trainer_for  # noqa: E402
from sweeps.variants import parse  # noqa: E402


def stages(jitted, *args):
    """(trace, lower, compile) seconds of `jitted` on abstract args, and the compiled program."""
    t0 = time.perf_counter()
    traced = jitted.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    return (t1 - t0, t2 - t1, time.perf_counter() - t2), compiled


def cell_rows(cell, seen: set[int]) -> list[list]:
    trainer = trainer_for(cell.task, cell.variant.num_racers, cell.cfg)
    programs = ppo.seed_programs(trainer, cell.seeds, tuple(jax.devices()))
    # a host-physics env's DeviceGroups compile the same programs once per device: time the first
    programs = getattr(programs, "groups", [programs])[0]
    if id(programs) in seen:  # what the sweep spends on this cell: its programs are built
        before = programs.compile_seconds
        programs.prepare(cell.chunk)
        spent = programs.compile_seconds - before
        return [[cell.name, "all (shared with an earlier cell)", "-", "-", f"{spent:.2f}"]]
    seen.add(id(programs))
    labels = {
        "init": "init",
        ("run", cell.chunk): f"run ({cell.chunk} updates)",
        "evaluate": "evaluate",
        "evaluate_final": "evaluate (last update)",
    }
    rows = []
    for name, (jitted, args) in programs.jobs(cell.chunk).items():
        (trace, lower, compile_), compiled = stages(jitted, *args)
        programs.set_compiled(name, compiled)  # the next cell of these programs reuses them
        rows.append([cell.name, labels[name], f"{trace:.1f}", f"{lower:.1f}", f"{compile_:.1f}"])
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="MultiHopper")
    parser.add_argument("--variants", nargs="+", default=["2A-Sh-Decent", "2A-Sh-Decent-Comp", "SA"])
    parser.add_argument("--grid", default="smoke", help="whose cpu budget sets the batch shapes")
    parser.add_argument("--seeds", type=int, default=2)
    args = parser.parse_args()
    budget = grids.GRIDS[args.grid].budgets["cpu"]
    seen: set[int] = set()  # ids of the programs already built
    rows: list[list] = []
    for v in args.variants:
        rows += cell_rows(make_cell(args.task, parse(v), args.seeds, budget), seen)
    print(f"{len(jax.devices())} devices, {args.seeds} seeds, {args.grid} budget shapes")
    print(tabulate(rows, ["cell", "program", "trace s", "lower s", "compile s"], tablefmt="github"))


if __name__ == "__main__":
    main()
