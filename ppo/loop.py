"""The thin host loop: jitted chunks of updates, then evaluation, logging, checkpoints, progress.

Numbers do not depend on the chunk size (`Trainer.run(state, k)` scans the same update), so a
run cut off and resumed from its latest checkpoint ends where an uninterrupted one would.
"""

from __future__ import annotations

import time

import jax
import numpy as np
from tqdm.auto import tqdm

from ppo import checkpoint
from ppo.evaluate import evaluate
from ppo.train import Trainer, TrainState


def fit(
    trainer: Trainer,
    key: jax.Array,
    chunk: int = 10,
    ckpt_dir: str | None = None,
    log=None,
    progress: bool = True,
) -> tuple[TrainState, list[dict]]:
    """Trains to `cfg.num_updates`, evaluating after every chunk of `chunk` updates.

    Resumes from the newest checkpoint in `ckpt_dir` (if any) and saves one after every chunk.
    `log(record)` receives each chunk's record: the last update's metrics, the evaluation and
    `steps_per_second`. Returns the final state and all records of this call.
    """
    cfg = trainer.cfg
    init_key, eval_key = jax.random.split(key)
    state = jax.jit(trainer.init)(init_key)
    path = checkpoint.latest(ckpt_dir) if ckpt_dir else None
    if path:
        state = checkpoint.restore(path, state)
    records = []
    bar = tqdm(total=cfg.num_updates, initial=int(state.update), unit="update", disable=not progress)
    while int(state.update) < cfg.num_updates:
        k = min(chunk, cfg.num_updates - int(state.update))
        start = time.perf_counter()
        state, metrics = jax.block_until_ready(trainer.run(state, k))
        seconds = time.perf_counter() - start
        record = {name: float(np.asarray(v)[-1]) for name, v in metrics.items()}
        evaluation = evaluate(trainer, state, jax.random.fold_in(eval_key, int(state.update)))
        record.update({name: float(v) for name, v in evaluation.items()})
        record.update(update=int(state.update), steps_per_second=k * cfg.env_steps_per_update / seconds)
        records.append(record)
        if ckpt_dir:
            checkpoint.save(ckpt_dir, state, cfg)
        if log:
            log(record)
        bar.update(k)
        bar.set_postfix(sps=f"{record['steps_per_second']:,.0f}", eval=f"{record['eval_return']:.1f}")
    bar.close()
    return state, records
