"""A trained cell's policy in the race it trained in, beside its solo evaluation (the paper's).

The paper evaluates a policy alone, the competitive part of its input zero (`RaceEnv.eval_env`),
so a policy trained on its rivals' gaps (`Comp`) or on noise (`Noi`) meets there an input it never
saw in training; a `Decent` policy saw zeros all along. `python -m sweep eval race CELL [CELL ...]`
runs every seed's final policy deterministically in its training race (N racers, the cell's own
competition mode, the solo evaluation's episodes: `ppo.evaluate` with solo=False, the mean over
racers) and writes CELL/race_eval.json, read back while the cell's final update is unchanged
(the policies: the cell's newest checkpoint's, else its policy file's, `sweeps.export.cell_policies`).
race / alone near 1 says the zero input costs the policy nothing; below it, that the solo number
understates what the policy learned in the race.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from ppo.evaluate import evaluate
from sweeps.export import cell_policies
from sweeps.records import EVALUATION_FILES, cached_evaluation, evaluate_cells_main, final_evaluations, final_record, store

RESULT_FILE = EVALUATION_FILES["race"]
RACE_EVAL_KEY = 0
"""Seed s's race starts from split(key(RACE_EVAL_KEY), S)[s]: the same starts for every cell."""


def race_returns(trainer, state) -> tuple[np.ndarray, np.ndarray]:
    """([S] mean return over racers and episodes, [S] non-finite racers) of each seed's policy
    (`state` seed-batched [S, ...]) in its own race."""
    seeds = int(np.asarray(state.update).shape[0])
    keys = jax.random.split(jax.random.key(RACE_EVAL_KEY), seeds)
    out = jax.vmap(functools.partial(evaluate, trainer, solo=False))(state, keys)
    return np.asarray(out["eval_return"], np.float64), np.asarray(out["eval_nonfinite"])


def evaluate_cell(folder: str) -> dict | None:
    """The cell's race returns per seed beside its solo ones, and their ratio (None for a cell of
    one racer, whose race is its solo run); cached in `folder/race_eval.json` for the final update."""
    update, finals = final_evaluations(folder)
    if _racers(folder) == 1:
        return None
    done = cached_evaluation(folder, "race", update)
    if done:
        return done
    trainer, state = cell_policies(folder, update)  # the checkpoint's, else the policy file's
    race, nonfinite = race_returns(trainer, state)
    alone = np.array([r["eval_return"] for r in finals])
    result = {
        "update": update,
        "num_racers": trainer.env.num_racers,
        "episodes": trainer.cfg.eval_episodes,
        "race_return": race.tolist(),
        "race_return_mean": float(race.mean()),
        "race_return_std": float(race.std()),
        "alone_return": alone.tolist(),
        "alone_return_mean": float(alone.mean()),
        "ratio": float(race.mean() / alone.mean()),
        "race_nonfinite": float(nonfinite.sum()),
    }
    return store(folder, RESULT_FILE, result)


def _racers(folder: str) -> int:
    return int(final_record(folder)["num_racers"])


def _describe(folder: str, r: dict | None) -> str:
    if r is None:
        return f"{folder}: one racer, no race to run"
    return (
        f"{folder}: in the race {r['race_return_mean']:.0f} ± {r['race_return_std']:.0f}, "
        f"alone {r['alone_return_mean']:.0f}, race / alone {r['ratio']:.3f}"
    )


def main(argv=None) -> list[dict | None]:
    return evaluate_cells_main(
        argv, "python -m sweep eval race", __doc__, "results/table/MultiAnt__2A-Sh-Decent-Comp", evaluate_cell, _describe
    )


if __name__ == "__main__":
    main()
