"""Running one cell of a grid: its seeds vmapped in one compiled program, resumable.

A cell's folder holds `metrics.jsonl` (one record per update and seed), `evals.jsonl` (one per
evaluation and seed), `ckpt/` (orbax, the seed-batched TrainState after the latest chunks) and,
once done, `final.json`. Files are written to a temporary name and renamed, so a crash leaves the
last complete version; records are written before the checkpoint they lead to, and a resume
drops those past it, so a rerun after a crash repeats the lost chunk and loses nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import jax
import numpy as np

import mjx_race
import ppo
from ppo import checkpoint
from ppo.checkpoint import write_atomic
from sweeps.grids import BETA_TASKS, Budget
from sweeps.variants import Variant


@dataclasses.dataclass(frozen=True)
class Cell:
    task: str
    variant: Variant
    seeds: int
    cfg: ppo.PPOConfig
    chunk: int

    @property
    def name(self) -> str:
        return f"{self.task}__{self.variant.name}"


def make_cell(task: str, variant: Variant, seeds: int, budget: Budget, paper: bool) -> Cell:
    cfg = ppo.PPOConfig(
        rollout_length=budget.rollout_length, num_worlds=budget.num_worlds,
        total_env_steps=budget.steps_for(task, paper), num_epochs=budget.num_epochs,
        policy_sharing=variant.policy_sharing, critic_input=variant.critic_input,
        distribution="beta" if task in BETA_TASKS else "gaussian",
    )
    return Cell(task, variant, seeds, cfg, budget.chunk)


@functools.cache
def trainer_for(task: str, num_racers: int, cfg: ppo.PPOConfig) -> ppo.Trainer:
    """One Trainer per (task, N, config) in this process. The competition mode is data (see
    `ppo.fit_seeds`), so cells that differ only in it, and reruns, reuse compiled programs."""
    return ppo.make_train(mjx_race.make(task, num_racers), cfg)


def _read_records(path: str, upto: int) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [r for r in map(json.loads, f) if r["update"] <= upto]


def _write_records(path: str, records: list[dict]) -> None:
    write_atomic(path, "".join(json.dumps(r) + "\n" for r in records))


def run_cell(cell: Cell, folder: str, progress: bool = True, devices: tuple | None = None) -> dict:
    """Trains (or resumes) `cell` into `folder`; returns its final record.

    `metrics.jsonl`: every update's training metrics per seed; `evals.jsonl`: every evaluation
    per seed, with env steps, robot samples, wall time and steps per second (compilation excluded).
    """
    final_path = os.path.join(folder, "final.json")
    if os.path.exists(final_path):
        with open(final_path) as f:
            return json.load(f)
    os.makedirs(folder, exist_ok=True)
    ckpt_dir = os.path.join(folder, "ckpt")
    latest = checkpoint.latest(ckpt_dir)
    done = checkpoint.update_of(latest) if latest else 0
    paths = {name: os.path.join(folder, f"{name}.jsonl") for name in ("metrics", "evals")}
    records = {name: _read_records(path, done) for name, path in paths.items()}
    wall0 = records["evals"][-1]["wall_s"] if records["evals"] else 0.0
    start = time.perf_counter()
    compile_s = []

    def on_chunk(chunk: dict) -> None:
        records["metrics"] += _update_records(chunk)
        records["evals"] += _eval_records(chunk, cell, wall0 + time.perf_counter() - start)
        compile_s.append(chunk["compile_seconds"])
        if jax.process_index() == 0:
            for name, path in paths.items():
                _write_records(path, records[name])

    trainer = trainer_for(cell.task, cell.variant.num_racers, cell.cfg)
    ppo.fit_seeds(trainer, ppo.seed_keys(0, cell.seeds), cell.chunk, ckpt_dir, on_chunk, progress,
                  devices, desc=cell.name, competition=cell.variant.competition)
    final = _final_record(cell, records["evals"], compile_s[-1] if compile_s else 0.0)
    if jax.process_index() == 0:
        write_atomic(final_path, json.dumps(final, indent=1))
    return final


def _update_records(chunk: dict) -> list[dict]:
    """One record per update of the chunk and seed."""
    metrics = chunk["metrics"]
    seeds, k = next(iter(metrics.values())).shape
    first = chunk["update"] - k + 1
    return [{"update": first + i, "seed": s, **{n: float(v[s, i]) for n, v in metrics.items()}}
            for i in range(k) for s in range(seeds)]


def _eval_records(chunk: dict, cell: Cell, wall: float) -> list[dict]:
    """One record per seed: this evaluation, where it happened, and the chunk's speed."""
    u = chunk["update"]
    out = []
    for s in range(cell.seeds):
        rec = {"update": u, "seed": s, "env_steps": u * cell.cfg.env_steps_per_update,
               "robot_samples": u * cell.cfg.env_steps_per_update * cell.variant.num_racers}
        rec.update({n: float(v[s]) for n, v in chunk["evaluation"].items()})
        rec.update(wall_s=wall, steps_per_second=chunk["steps_per_second"])
        out.append(rec)
    return out


def _final_record(cell: Cell, evals: list[dict], compile_s: float) -> dict:
    last = max(r["update"] for r in evals)
    finals = [r["eval_return"] for r in evals if r["update"] == last]
    rates = [r["steps_per_second"] for r in evals if r["seed"] == 0]
    return {
        "task": cell.task, "variant": cell.variant.name, "num_racers": cell.variant.num_racers,
        "seeds": cell.seeds, "eval_return_mean": float(np.mean(finals)),
        "eval_return_std": float(np.std(finals)), "env_steps": last * cell.cfg.env_steps_per_update,
        "robot_samples": last * cell.cfg.env_steps_per_update * cell.variant.num_racers,
        "wall_s": max(r["wall_s"] for r in evals), "compile_s": compile_s,
        "steps_per_second": float(np.median(rates)), "config": dataclasses.asdict(cell.cfg),
    }
