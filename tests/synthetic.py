"""Finished cells on disk whose answers are known, for the tests of the results pages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ppo.config import CPU_1M
from sweeps.records import CellResult

STEPS_PER_UPDATE = 1000
"""Env steps per update of a synthetic cell."""


def write_cell(root: Path, task: str, variant: str, racers: int, finals, *, updates: int, slope: float = 1.0):
    """Writes `root/task__variant/evals.jsonl`, in which seed s evaluates to
    `finals[s] * (update / updates) ** slope` after each update (slope 0: flat curves).

    Returns `((task, variant), cell)`: the key and the CellResult of the final record the grids
    keep, every field set (c physics, code version "abc123", finite) so that every page can read it.
    """
    folder = root / f"{task}__{variant}"
    folder.mkdir(parents=True)
    lines = [
        json.dumps(
            dict(
                update=u,
                seed=s,
                env_steps=u * STEPS_PER_UPDATE,
                robot_samples=u * STEPS_PER_UPDATE * racers,
                eval_return=float(final) * (u / updates) ** slope,
            )
        )
        for u in range(1, updates + 1)
        for s, final in enumerate(finals)
    ]
    (folder / "evals.jsonl").write_text("\n".join(lines) + "\n")
    final = dict(
        task=task,
        variant=variant,
        num_racers=racers,
        seeds=len(finals),
        eval_return_mean=float(np.mean(finals)),
        eval_return_std=float(np.std(finals)),
        env_steps=updates * STEPS_PER_UPDATE,
        robot_samples=updates * STEPS_PER_UPDATE * racers,
        wall_s=0.0,
        compile_s=0.0,
        steps_per_second=0.0,
        config=CPU_1M.to_record(),
        env={"backend": "c"},
        physics=dict(integrator="euler", solver="newton", iterations=100, ls_iterations=50),
        platform=dict(code_version="abc123", devices=2),
        finite=True,
        nonfinite=0,
        eval_nonfinite=0,
    )
    return (task, variant), CellResult.from_final(final, str(folder))
