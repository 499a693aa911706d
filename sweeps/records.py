"""Reading a sweep cell's records back: every consumer (Gymnasium evaluation, statistics, videos,
tuning) reads them through here, and the per-cell evaluations store their results through it."""

from __future__ import annotations

import argparse
import json
import os

from mjx_race.atomic import write_atomic


def short_version(version: str) -> str:
    """A code version as reports print it: 12 hex digits, and `+dirty` where the record has it."""
    return version[:12] + ("+dirty" if version.endswith("+dirty") else "")


def read_jsonl(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f]


def final_record(folder: str) -> dict:
    """A finished cell's `final.json`."""
    with open(os.path.join(folder, "final.json")) as f:
        return json.load(f)


def evaluations(folder: str) -> list[dict]:
    """Every evaluation record of a cell (`evals.jsonl`: one per evaluation and seed)."""
    return read_jsonl(os.path.join(folder, "evals.jsonl"))


def final_evaluations(folder: str) -> tuple[int, list[dict]]:
    """(the cell's last evaluated update, its records there in seed order)."""
    records = evaluations(folder)
    last = max(r["update"] for r in records)
    return last, sorted((r for r in records if r["update"] == last), key=lambda r: r["seed"])


def cached(folder: str, name: str, **expected) -> dict | None:
    """The cell's JSON result `name` (as `gym_eval.json`), if its fields hold `expected` (the
    update and settings it was computed for), else None: absent or stale."""
    path = os.path.join(folder, name)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        result = json.load(f)
    return result if all(result.get(k) == v for k, v in expected.items()) else None


def store(folder: str, name: str, result: dict) -> dict:
    """Writes the cell's JSON result `name` (what `cached` reads back) from process 0 alone, whole
    or not at all; returns `result`."""
    import jax  # only where a result is computed: reading records stays light

    if jax.process_index() == 0:
        write_atomic(os.path.join(folder, name), json.dumps(result, indent=1))
    return result


def final_policies(folder: str, update: int):
    """(trainer, seed-batched state) of the cell's newest checkpoint, which must be at `update`, the
    last one its records evaluate (else ValueError: the cell has not finished)."""
    from ppo import checkpoint  # orbax: loaded only where a checkpoint is read

    path = checkpoint.resolve(folder)
    if checkpoint.update_of(path) != update:
        raise ValueError(f"{path} is at update {checkpoint.update_of(path)}, but {folder}/evals.jsonl "
                         f"ends at update {update}: finish the cell first")
    trainer, state, _ = checkpoint.load(path)
    return trainer, state


def evaluate_cells_main(argv, prog: str, doc: str, example: str, evaluate_cell, describe) -> list:
    """The command line of a per-cell evaluation (`python -m sweeps.race_eval CELL [CELL ...]`):
    `evaluate_cell(folder)` for each cell folder, `describe(folder, result)` printed for each."""
    parser = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("cells", nargs="+", help=f"sweep cell folders, e.g. {example}")
    args = parser.parse_args(argv)
    results = [evaluate_cell(folder) for folder in args.cells]
    for folder, result in zip(args.cells, results):
        print(describe(folder, result))
    return results
