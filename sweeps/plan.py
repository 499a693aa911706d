"""`python -m sweep GRID --plan`: the grid's cells in the order they run, what each costs in robot
samples, what is done, and how long the rest will take at the speed measured so far."""

from __future__ import annotations

import json
import os

from tabulate import tabulate

from ppo import checkpoint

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


def robot_sample_rates(finals: list[dict]) -> dict[str, float]:
    """{task: robot samples per second} of the grid's finished cells, all seeds together,
    compilation excluded (the median over chunks that `final.json` records, times N)."""
    rates: dict[str, list[float]] = {}
    for f in finals:
        rates.setdefault(f["task"], []).append(f["steps_per_second"] * f["num_racers"])
    return {task: sum(r) / len(r) for task, r in rates.items()}


def _finished_in(folder: str) -> list[dict]:
    """The final records of every cell finished under `folder` (a grid's output)."""
    names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
    return [s[2] for s in (cell_status(os.path.join(folder, n)) for n in names) if s[0] == "done"]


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


def plan_rows(cells: list, out: str, reuse: str | None = None) -> tuple[list[list], int, float | None]:
    """Rows (cell, robot samples, status, ETA), the count of cells done (reused ones included) and
    the hours left over all cells (None if a task has no finished cell, here or in `reuse`, to
    measure its speed by)."""
    statuses = _statuses(cells, out, reuse)
    rates = robot_sample_rates([f for _, _, f in statuses if f] + (_finished_in(reuse) if reuse else []))
    rows, left_s = [], 0.0
    for cell, (status, done, _) in zip(cells, statuses):
        samples = cell.cfg.total_env_steps * cell.variant.num_racers * cell.seeds
        remaining = 0 if status in ("done", "reused") else samples * (
            1 - done * cell.cfg.env_steps_per_update / cell.cfg.total_env_steps)
        rate = rates.get(cell.task)
        eta = remaining / rate if rate else None
        left_s = None if left_s is None or (remaining and eta is None) else left_s + (eta or 0.0)
        label = {"started": f"started (update {done} of {cell.cfg.num_updates})",
                 "reused": f"done in {reuse} (reused)"}.get(status, status)
        rows.append([cell.name, f"{samples:,}", label, UNKNOWN if eta is None else f"{eta / 3600:.2f} h"])
    done_cells = sum(status in ("done", "reused") for status, _, _ in statuses)
    return rows, done_cells, None if left_s is None else left_s / 3600


def plan_text(grid_name: str, cells: list, out: str, reuse: str | None = None) -> str:
    """The `--plan` page; with `reuse` (`--reuse DIR`), DIR's finished cells count as done and
    measure speed too."""
    rows, done, hours = plan_rows(cells, out, reuse)
    table = tabulate(rows, ["cell (in run order)", "robot samples", "status", "time left"], tablefmt="github")
    total = UNKNOWN if hours is None else f"{hours:.1f} h"
    where = "its finished cells" + (f" and {reuse}'s" if reuse else "")
    return (f"grid {grid_name}: {done} of {len(rows)} cells done, about {total} left at the speed of "
            f"{where} (per task; {UNKNOWN} where a task has none yet)\n\n{table}")
