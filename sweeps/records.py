"""Reading a sweep cell's records back: every consumer (Gymnasium evaluation, statistics, videos,
tuning) reads them through here, and the per-cell evaluations store their results through it.

A cell's per-update training metrics are `metrics.jsonl` while it trains (rewritten whole after
each chunk) and `metrics.parquet` once it has finished (`compact_metrics`: zstd Parquet, the
same numbers, checked); `read_metrics` reads either. `python -m sweep compact RESULTS_DIR`
compacts every finished cell under RESULTS_DIR.
"""

from __future__ import annotations

import argparse
import json
import os
import struct

import numpy as np

from mjx_race.atomic import atomic_path, write_atomic

METRICS_JSONL = "metrics.jsonl"  # a training cell's metrics: rewritten whole after each chunk
METRICS_PARQUET = "metrics.parquet"  # a finished cell's: the same records, compact
PARQUET_COMPRESSION = "zstd"
INT_TYPES = ("int8", "int16", "int32", "int64")  # a column's ints take the first that holds them all


def short_version(version: str) -> str:
    """A code version as reports print it: 12 hex digits, and `+dirty` where the record has it."""
    return version[:12] + ("+dirty" if version.endswith("+dirty") else "")


def read_jsonl(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f]


class MetricsDiffer(ValueError):
    """`metrics.parquet` would not read back as the records it was written from (the message names
    the folder and the first difference): it is not written, and `metrics.jsonl` is kept."""


def read_metrics(folder: str) -> list[dict]:
    """The cell's training metrics, one record per update and seed in the order written: those of
    `metrics.parquet` where the cell has one, else of `metrics.jsonl` (the same keys, order and
    Python values either way; FileNotFoundError if it has neither). The files are tried, not looked
    for: another process may swap one for the other meanwhile, and writes the new before it
    removes the old (`write_metrics`, a resume's `runner._metrics_so_far`)."""
    parquet = os.path.join(folder, METRICS_PARQUET)
    try:
        return _parquet_records(parquet)
    except FileNotFoundError:
        pass
    try:
        return read_jsonl(os.path.join(folder, METRICS_JSONL))
    except FileNotFoundError:
        return _parquet_records(parquet)  # compacted since the first try


def has_metrics(folder: str) -> bool:
    """Whether the cell has training metrics in either file."""
    return any(os.path.exists(os.path.join(folder, name)) for name in (METRICS_PARQUET, METRICS_JSONL))


def compact_metrics(folder: str) -> int | None:
    """Stores the cell's `metrics.jsonl` as `metrics.parquet` (`write_metrics`: checked to read back
    as the same records, else MetricsDiffer and the JSONL kept); the records stored, or None where
    the cell has no JSONL (compacted already)."""
    path = os.path.join(folder, METRICS_JSONL)
    if not os.path.exists(path):
        return None
    records = read_jsonl(path)
    write_metrics(folder, records)
    return len(records)


def write_metrics(folder: str, records: list[dict]) -> str:
    """Writes `records` as the cell's `metrics.parquet`, whole or not at all, once reading the
    written file back gives exactly `records` (keys, their order, types, every float's bits; else
    MetricsDiffer naming the folder); then removes the `metrics.jsonl` it replaces. Its path."""
    import pyarrow as pa  # only where metrics are stored or read: other records stay light
    import pyarrow.parquet as pq

    path = os.path.join(folder, METRICS_PARQUET)
    with atomic_path(path) as tmp:
        table = _metrics_table(folder, records)
        floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
        # floats byte-split (their sign and exponent bytes repeat, which zstd then finds), ints as a dictionary
        pq.write_table(
            table,
            tmp,
            compression=PARQUET_COMPRESSION,
            use_byte_stream_split=floats,
            use_dictionary=[n for n in table.column_names if n not in floats],
        )
        difference = _first_difference(records, _parquet_records(tmp))
        if difference:
            raise MetricsDiffer(
                f"{folder}: {METRICS_PARQUET} would not read back as the records it was "
                f"written from ({difference}); kept {METRICS_JSONL}"
            )
    if os.path.exists(os.path.join(folder, METRICS_JSONL)):
        os.remove(os.path.join(folder, METRICS_JSONL))
    return path


def _parquet_records(path: str) -> list[dict]:
    import pyarrow.parquet as pq

    # a null is a key its record lacks (`_metrics_table` refuses a None value)
    return [{k: v for k, v in r.items() if v is not None} for r in pq.read_table(path).to_pylist()]


def _metrics_table(folder: str, records: list[dict]):
    """A pyarrow Table of `records`: a column per key in order of first appearance, a null where a
    record lacks it, each of the narrowest type that holds its values exactly (`_column_type`)."""
    import pyarrow as pa

    if not records:
        raise ValueError(f"{folder}: no metrics records to store")
    names = list(dict.fromkeys(k for r in records for k in r))
    columns = {}
    for name in names:
        values = [r.get(name) for r in records]
        if any(name in r and r[name] is None for r in records):
            raise ValueError(
                f"{folder}: a metrics record has {name}=None: a record's values must be "
                f"bool, int, float or str (a null in Parquet is a key the record lacks)"
            )
        columns[name] = pa.array(values, type=_column_type(folder, name, [v for v in values if v is not None]))
    return pa.table(columns)


def _column_type(folder: str, name: str, values: list):
    """float32 where every value is a float that float32 holds bit for bit (JAX's float32 metrics
    through `float()`), else float64; ints in the first of `INT_TYPES` that holds them; bool; str."""
    import pyarrow as pa

    kinds = {type(v) for v in values}
    if kinds == {float}:
        wide = np.array(values, np.float64)
        narrow = wide.astype(np.float32).astype(np.float64)
        return pa.float32() if np.array_equal(narrow.view(np.uint64), wide.view(np.uint64)) else pa.float64()
    if kinds == {int}:
        lo, hi = min(values), max(values)
        for kind in INT_TYPES:
            if np.iinfo(kind).min <= lo and hi <= np.iinfo(kind).max:
                return pa.from_numpy_dtype(np.dtype(kind))
        raise ValueError(f"{folder}: metrics column {name} has ints outside int64 ({lo} to {hi})")
    if kinds == {bool}:
        return pa.bool_()
    if kinds == {str}:
        return pa.string()
    raise ValueError(
        f"{folder}: metrics column {name} holds {sorted(k.__name__ for k in kinds)}; a column "
        f"holds one of bool, int, float or str"
    )


def _first_difference(records: list[dict], back: list[dict]) -> str | None:
    """Where `back` differs from `records` (their count, a record's keys or their order, a value:
    `_same`), or None where it does not."""
    if len(back) != len(records):
        return f"{len(records)} records, {len(back)} read back"
    for i, (r, b) in enumerate(zip(records, back)):
        if list(r) != list(b):
            return f"record {i} has keys {list(r)}, read back {list(b)}"
        for k, v in r.items():
            if not _same(v, b[k]):
                return f"record {i}: {k}={v!r} ({type(v).__name__}) read back as {b[k]!r} ({type(b[k]).__name__})"
    return None


def _same(value, back) -> bool:
    """The same type and value; a float the same bits (-0.0 is not 0.0), any NaN any NaN (JSON
    writes every NaN as `NaN`)."""
    if type(value) is not type(back):
        return False
    if isinstance(value, float):
        return (value != value and back != back) or struct.pack("<d", value) == struct.pack("<d", back)
    return value == back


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
        raise ValueError(
            f"{path} is at update {checkpoint.update_of(path)}, but {folder}/evals.jsonl "
            f"ends at update {update}: finish the cell first"
        )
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


def finished_cells(results: str) -> list[str]:
    """Every finished cell folder under `results` (one with `final.json` and training metrics),
    sorted; a folder without `final.json` may be training now, and is left out."""
    return sorted(
        root
        for root, _, files in os.walk(results)
        if "final.json" in files and (METRICS_JSONL in files or METRICS_PARQUET in files)
    )


def compact_results(results: str) -> dict[str, int]:
    """`compact_metrics` of every finished cell under `results`: {folder: records stored} of those
    it compacted (a cell compacted already is left as it is)."""
    done = {}
    for folder in finished_cells(results):
        stored = compact_metrics(folder)
        if stored is not None:
            done[folder] = stored
    return done


def main(argv=None) -> dict[str, int]:
    """`python -m sweep compact RESULTS`: every finished cell's metrics.jsonl under RESULTS as metrics.parquet."""
    parser = argparse.ArgumentParser(
        prog="python -m sweep compact",
        description="store every finished cell's metrics.jsonl (a folder with final.json) "
        "as metrics.parquet, checked to read back the same records",
    )
    parser.add_argument("results", help="a results folder, a grid's folder or one cell's, e.g. results")
    args = parser.parse_args(argv)
    done = compact_results(args.results)
    print(f"compacted {len(done)} cells ({sum(done.values())} records) under {args.results}")
    return done


if __name__ == "__main__":
    main()
