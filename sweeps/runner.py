"""Running one cell of a grid: its seeds vmapped in one compiled program, resumable.

A cell's folder holds `metrics.jsonl` (one record per chunk and seed), `ckpt/` (orbax, the
seed-batched TrainState after the latest chunk) and, once done, `final.json`. Files are written
to a temporary name and renamed, so a crash leaves the last complete version.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np
from tqdm.auto import tqdm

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


def _read_records(path: str, upto: int) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [r for r in map(json.loads, f) if r["update"] <= upto]


def run_cell(cell: Cell, folder: str, progress: bool = True) -> dict:
    """Trains (or resumes) `cell` into `folder`; returns its final record."""
    final_path = os.path.join(folder, "final.json")
    if os.path.exists(final_path):
        with open(final_path) as f:
            return json.load(f)
    os.makedirs(folder, exist_ok=True)
    env = mjx_race.make(cell.task, cell.variant.num_racers, cell.variant.competition)
    trainer = ppo.make_train(env, cell.cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), cell.seeds)
    init = jax.jit(jax.vmap(trainer.init))
    run = jax.jit(jax.vmap(trainer.run, in_axes=(0, None)), static_argnums=1)
    evaluate = jax.jit(jax.vmap(lambda s, k: ppo.evaluate(trainer, s, k)))
    state = init(keys)
    ckpt_dir = os.path.join(folder, "ckpt")
    path = checkpoint.latest(ckpt_dir)
    if path:
        state = checkpoint.restore(path, state)
    done = int(state.update[0])
    metrics_path = os.path.join(folder, "metrics.jsonl")
    records = _read_records(metrics_path, done)
    start = time.perf_counter()
    wall = records[-1]["wall_s"] if records else 0.0
    bar = tqdm(total=cell.cfg.num_updates, initial=done, desc=cell.name, unit="upd", leave=False,
               disable=not progress)
    while done < cell.cfg.num_updates:
        k = min(cell.chunk, cell.cfg.num_updates - done)
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(run(state, k))
        rate = cell.seeds * k * cell.cfg.env_steps_per_update / (time.perf_counter() - t0)
        done = int(state.update[0])
        ev = evaluate(state, jax.vmap(lambda k_: jax.random.fold_in(k_, done))(keys))
        new = _chunk_records(metrics, ev, done, cell.seeds, rate, wall + time.perf_counter() - start)
        records += new
        checkpoint.save(ckpt_dir, state, cell.cfg)
        write_atomic(metrics_path, "".join(json.dumps(r) + "\n" for r in records))
        bar.update(k)
        bar.set_postfix(sps=f"{new[0]['steps_per_second']:,.0f}",
                        eval=f"{np.mean([r['eval_return'] for r in new]):.1f}")
    bar.close()
    final = _final_record(cell, records)
    write_atomic(final_path, json.dumps(final, indent=1))
    return final


def _chunk_records(metrics, ev, update, seeds, rate, wall) -> list[dict]:
    """One record per seed: the chunk's last-update metrics and this evaluation."""
    out = []
    for seed in range(seeds):
        rec = {name: float(np.asarray(v)[seed, -1]) for name, v in metrics.items()}
        rec.update({name: float(np.asarray(v)[seed]) for name, v in ev.items()})
        rec.update(seed=seed, update=update, wall_s=wall, steps_per_second=rate)
        out.append(rec)
    return out


def _final_record(cell: Cell, records: list[dict]) -> dict:
    last = max(r["update"] for r in records)
    finals = [r["eval_return"] for r in records if r["update"] == last]
    return {
        "task": cell.task, "variant": cell.variant.name, "num_racers": cell.variant.num_racers,
        "seeds": cell.seeds, "eval_return_mean": float(np.mean(finals)),
        "eval_return_std": float(np.std(finals)), "env_steps": last * cell.cfg.env_steps_per_update,
        "robot_samples": last * cell.cfg.env_steps_per_update * cell.variant.num_racers,
        "wall_s": max(r["wall_s"] for r in records), "config": dataclasses.asdict(cell.cfg),
    }
