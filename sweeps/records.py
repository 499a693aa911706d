"""Reading a sweep cell's records back: every consumer (Gymnasium evaluation, statistics, videos,
tuning) reads them through here."""

from __future__ import annotations

import json
import os


def read_jsonl(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f]


def evaluations(folder: str) -> list[dict]:
    """Every evaluation record of a cell (`evals.jsonl`: one per evaluation and seed)."""
    return read_jsonl(os.path.join(folder, "evals.jsonl"))


def final_evaluations(folder: str) -> tuple[int, list[dict]]:
    """(the cell's last evaluated update, its records there in seed order)."""
    records = evaluations(folder)
    last = max(r["update"] for r in records)
    return last, sorted((r for r in records if r["update"] == last), key=lambda r: r["seed"])
