"""`python -m sweep GRID --plan`: the grid's cells in the order they run, what each costs in robot
samples, what is done, and how long the rest will take at the speed measured so far (`step_costs`)."""

from __future__ import annotations

import heapq
import json
import os

import numpy as np
from scipy import optimize
from tabulate import tabulate

from ppo import checkpoint
from sweeps.grids import GRIDS
from sweeps.records import evaluations

UNKNOWN = "?"


def cell_status(folder: str) -> tuple[str, int, dict | None]:
    """("done" | "started" | "to do", updates done by a started cell, final record or None)."""
    final_path = os.path.join(folder, "final.json")
    if os.path.exists(final_path):
        with open(final_path) as f:
            final = json.load(f)
        return "done", 0, final
    latest = checkpoint.latest(os.path.join(folder, "ckpt"))
    return ("started", checkpoint.update_of(latest), None) if latest else ("to do", 0, None)


MIN_INTERVALS = 3  # evaluation intervals a cell needs to measure its speed: a median of 3 leaves out one pause


def step_cost(folder: str, final: dict) -> float | None:
    """Seconds per env step and seed (all seeds step together) of a finished cell: the median over
    its evaluation intervals of wall time per env step, so evaluations and checkpoints count and
    compilation does not, nor a pause of the process (each lands in one interval). A cell of
    fewer than MIN_INTERVALS intervals gives its training speed instead (`final.json`'s
    `steps_per_second`, evaluations left out), or None without one."""
    records = sorted((r for r in evaluations(folder) if r["seed"] == 0), key=lambda r: r["update"])
    if len(records) < MIN_INTERVALS + 1:
        return 1.0 / final["steps_per_second"] if final.get("steps_per_second") else None
    wall, steps = (np.array([r[k] for r in records], dtype=float) for k in ("wall_s", "env_steps"))
    return float(np.median(np.diff(wall) / np.diff(steps))) / final["seeds"]


def step_costs(finished: list[tuple[dict, str]]) -> dict[str, tuple[float, float]]:
    """{task: (a, b)}: `step_cost` as a + b * N for N racers, fitted per task by non-negative least
    squares over its finished cells ((final record, folder) each): a part that does not grow with
    the racers and one that does (physics, the policy and the learner on each racer's samples).
    Contention on the machine while a cell ran shows up as its cost. A task measured at one N only
    is taken as all per racer (a = 0): an upper bound for larger N, as the fixed part was as large
    as the per-racer one or larger on every task of the `table` grid."""
    rows: dict[str, list[tuple[int, float]]] = {}
    for final, folder in finished:
        cost = step_cost(folder, final)
        if cost is not None:
            rows.setdefault(final["task"], []).append((final["num_racers"], cost))
    costs = {}
    for task, points in rows.items():
        racers, seconds = np.array(points, dtype=float).T
        if len(set(racers)) == 1:
            costs[task] = (0.0, float(np.mean(seconds / racers)))
        else:
            (a, b), _ = optimize.nnls(np.stack([np.ones_like(racers), racers], axis=1), seconds)
            costs[task] = (float(a), float(b))
    return costs


def _finished_in(folder: str) -> list[tuple[dict, str]]:
    """(final record, folder) of every cell finished under `folder` (a grid's output)."""
    names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
    found = [(cell_status(os.path.join(folder, n)), os.path.join(folder, n)) for n in names]
    return [(final, d) for (state, _, final), d in found if state == "done" and final is not None]


def sibling_costs(out: str) -> dict[str, tuple[float, float]]:
    """`step_costs` of the cells finished in the other grids of GRIDS beside `out` (OUT/GRID): what
    prices a grid none of whose cells of a task has finished yet (seconds per env step and racer
    hardly depend on the run's length or its mechanism)."""
    root, own = os.path.split(os.path.normpath(out))
    return step_costs([found for name in sorted(GRIDS) if name != own for found in _finished_in(os.path.join(root, name))])


def _statuses(cells: list, out: str, reuse: str | None) -> list[tuple[str, int, dict | None]]:
    """cell_status of each cell, where a cell not begun under `out` but finished in `reuse` (the
    `--reuse` grid, whose copy costs no training) reads "reused"."""
    statuses = []
    for cell in cells:
        status = cell_status(os.path.join(out, cell.name))
        if reuse and status[0] == "to do" and cell_status(os.path.join(reuse, cell.name))[0] == "done":
            status = ("reused", 0, None)
        statuses.append(status)
    return statuses


def plan_rows(
    cells: list, out: str, reuse: str | None = None, hours_each: list | None = None
) -> tuple[list[list], int, float | None]:
    """Rows (cell, robot samples, status, ETA), the count of cells done (reused ones included) and
    the hours left over all cells (None if a task has no finished cell, here or in `reuse`, to
    measure its speed by); `hours_each`, if given, gets each cell's hours left (None where unknown)."""
    statuses = _statuses(cells, out, reuse)
    finished = [(f, os.path.join(out, c.name)) for c, (_, _, f) in zip(cells, statuses) if f]
    here = {os.path.basename(d) for _, d in finished}  # a reused cell copied here counts once
    costs = step_costs(finished + [(f, d) for f, d in (_finished_in(reuse) if reuse else []) if os.path.basename(d) not in here])
    if any(cell.task not in costs for cell in cells):  # a new grid: its tasks' speed in the others
        costs = {**sibling_costs(out), **costs}
    rows: list[list] = []
    left_s: float | None = 0.0
    for cell, (status, done, _) in zip(cells, statuses):
        samples = cell.cfg.total_env_steps * cell.variant.num_racers * cell.seeds
        steps_left = (
            0 if status in ("done", "reused") else cell.seeds * (cell.cfg.total_env_steps - done * cell.cfg.env_steps_per_update)
        )
        cost = costs.get(cell.task)
        eta = steps_left * (cost[0] + cost[1] * cell.variant.num_racers) if cost else None
        left_s = None if left_s is None or (steps_left and eta is None) else left_s + (eta or 0.0)
        if hours_each is not None:
            hours_each.append(None if steps_left and eta is None else (eta or 0.0) / 3600)
        label = {"started": f"started (update {done} of {cell.cfg.num_updates})", "reused": f"done in {reuse} (reused)"}.get(
            status, status
        )
        rows.append([cell.name, f"{samples:,}", label, UNKNOWN if eta is None else f"{eta / 3600:.2f} h"])
    done_cells = sum(status in ("done", "reused") for status, _, _ in statuses)
    return rows, done_cells, None if left_s is None else left_s / 3600


def plan_text(grid_name: str, cells: list, out: str, reuse: str | None = None, cluster: dict | None = None) -> str:
    """The `--plan` page; with `reuse` (`--reuse DIR`), DIR's finished cells count as done and
    measure speed too; with `cluster` (`--executor ray`: `ray_executor.cluster_for_plan`), the time
    left on that cluster too, its cells side by side."""
    each: list = []
    rows, done, hours = plan_rows(cells, out, reuse, each)
    table = tabulate(rows, ["cell (in run order)", "robot samples", "status", "time left"], tablefmt="github")
    total = UNKNOWN if hours is None else f"{hours:.1f} h"
    where = "its finished cells" + (f" and {reuse}'s" if reuse else "") + " (else the other grids')"
    text = (
        f"grid {grid_name}: {done} of {len(rows)} cells done, about {total} left at the speed of "
        f"{where} (per task; {UNKNOWN} where a task has none yet)"
    )
    if cluster is not None:  # --executor ray
        wall = parallel_hours(each, cluster["slots"])
        n, at_once = cluster["nodes"], cluster["slots"]
        text += (
            f"\non the Ray cluster ({n} node{'s' * (n != 1)}, {cluster['cpus']} CPUs: {at_once} "
            f"cell{'s' * (at_once != 1)} at once, {cluster['cpus_per_cell']} CPUs each): about "
            f"{UNKNOWN if wall is None else f'{wall:.1f} h'} left, if a cell trains there at the speed it did here"
        )
    return f"{text}\n\n{table}"


def parallel_hours(hours: list[float | None], at_once: int) -> float | None:
    """Hours until the last of cells taking `hours` each (None: unknown, then so is the answer)
    ends, `at_once` side by side, each next one in run order starting where one ends: how a Ray
    cluster places tasks of one shape."""
    known = [h for h in hours if h is not None]
    if len(known) < len(hours):
        return None
    free = [0.0] * max(1, at_once)
    for h in known:
        heapq.heappush(free, heapq.heappop(free) + h)
    return max(free)
