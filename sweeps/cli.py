"""`python -m sweep [GRID] [--budget cpu|paper] [--seeds K] [--out DIR] [--only PATTERN]`."""

from __future__ import annotations

import argparse
import fnmatch
import os

from tqdm.auto import tqdm

from sweeps import report
from sweeps.grids import GRIDS
from sweeps.runner import make_cell, run_cell
from sweeps.variants import parse


def cells_of(grid_name: str, budget: str, seeds: int | None, only: str | None):
    if grid_name not in GRIDS:
        raise SystemExit(f"unknown grid {grid_name!r}; known grids: {sorted(GRIDS)}")
    grid = GRIDS[grid_name]
    if budget not in grid.budgets:
        raise SystemExit(f"unknown budget {budget!r}; allowed: {sorted(grid.budgets)}")
    if seeds is not None and seeds < 1:
        raise SystemExit(f"--seeds must be >= 1, got {seeds}")
    cells = [make_cell(t, parse(v), seeds or grid.seeds, grid.budgets[budget], budget == "paper")
             for t in grid.tasks for v in grid.variants]
    if only:
        cells = [c for c in cells if fnmatch.fnmatch(c.name, only)]
        if not cells:
            raise SystemExit(f"--only {only!r} matches no cell of grid {grid_name!r}")
    return cells


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m sweep", description=__doc__)
    parser.add_argument("grid", nargs="?", default="quick", help=f"one of {sorted(GRIDS)}")
    parser.add_argument("--budget", default="cpu", help="cpu (minutes-hours here) or paper (30M/50M steps)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per cell (default: the grid's)")
    parser.add_argument("--out", default="results", help="results root; the grid writes to OUT/GRID")
    parser.add_argument("--only", default=None, help="glob on cell names, e.g. 'MultiHopper__SA'")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    cells = cells_of(args.grid, args.budget, args.seeds, args.only)
    out = os.path.join(args.out, args.grid)
    os.makedirs(out, exist_ok=True)
    finals = []
    for cell in tqdm(cells, desc=f"grid {args.grid}", unit="cell", disable=args.no_progress):
        finals.append(run_cell(cell, os.path.join(out, cell.name), progress=not args.no_progress))
    paths = report.write_report(out, args.grid, finals)
    print(report.table_markdown(finals))
    print(f"\nreport: {paths['report']}\nplots: {', '.join(paths['plots'])}")
    return paths
