"""Each racer's own policy alone, for a cell of one policy per racer (`Sp`).

Alone, and in Gymnasium, such a cell is evaluated by racer 0's policy (`ppo.evaluate`; the paper
does not say which), as one policy is what a solo evaluation runs. Racer 0 is one draw of N
policies trained side by side, so `python -m sweep eval racers CELL [CELL ...]` runs each of them
the same way (`ppo.evaluate`, solo, the solo evaluation's episodes, the same starts for all N) and
writes CELL/racer_eval.json, read back while the cell's final update is unchanged: whether racer
0 stands for the others, and the mean over all N policies, a number with less spread from the
pick of policy (its spread over seeds stays).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ppo.evaluate import evaluate
from sweeps.export import cell_policies
from sweeps.records import EVALUATION_FILES, cached_evaluation, evaluate_cells_main, final_evaluations, final_record, store

RESULT_FILE = EVALUATION_FILES["racers"]
RACER_EVAL_KEY = 0
"""Seed s's episodes start from split(key(RACER_EVAL_KEY), S)[s], for each of its racers' policies."""


def racer_returns(trainer, state) -> tuple[np.ndarray, np.ndarray]:
    """([S, N] mean solo return over episodes, [S, N] non-finite steps) of each seed's (state
    seed-batched [S, ...]) racer i's policy, each from the seed's same starts."""
    seeds = int(np.asarray(state.update).shape[0])
    keys = jax.random.split(jax.random.key(RACER_EVAL_KEY), seeds)
    racers = jnp.arange(trainer.env.num_racers)
    run = functools.partial(evaluate, trainer, solo=True)
    per_racer = jax.vmap(lambda s, k: jax.vmap(lambda i: run(s, k, racer=i))(racers))
    out = per_racer(state, keys)
    return np.asarray(out["eval_return"], np.float64), np.asarray(out["eval_nonfinite"])


def evaluate_cell(folder: str) -> dict | None:
    """Each racer's policy alone, per seed, beside racer 0's (the page's), cached in
    `folder/racer_eval.json` for the final update; None for a cell of one shared policy."""
    if final_record(folder)["config"]["policy_sharing"] != "separate":
        return None
    update, _ = final_evaluations(folder)
    done = cached_evaluation(folder, "racers", update)
    if done:
        return done
    trainer, state = cell_policies(folder, update)  # the checkpoint's, else the policy file's
    returns, nonfinite = racer_returns(trainer, state)
    over_racers = returns.mean(axis=1)
    result = {
        "update": update,
        "num_racers": trainer.env.num_racers,
        "episodes": trainer.cfg.eval_episodes,
        "racer_return": returns.tolist(),
        "racer_return_mean": returns.mean(axis=0).tolist(),
        "mean_over_racers": float(over_racers.mean()),
        "mean_over_racers_std": float(over_racers.std()),
        "racer_nonfinite": float(nonfinite.sum()),
    }
    return store(folder, RESULT_FILE, result)


def _describe(folder: str, r: dict | None) -> str:
    if r is None:
        return f"{folder}: one shared policy, evaluated alone already"
    each = ", ".join(f"{m:.0f}" for m in r["racer_return_mean"])
    return (
        f"{folder}: each racer's policy alone {each} (mean over seeds); over racers "
        f"{r['mean_over_racers']:.0f} ± {r['mean_over_racers_std']:.0f}"
    )


def main(argv=None) -> list[dict | None]:
    return evaluate_cells_main(
        argv, "python -m sweep eval racers", __doc__, "results/ablation/MultiHopper__3A-Sp-Decent-Comp", evaluate_cell, _describe
    )


if __name__ == "__main__":
    main()
