"""Reading a sweep cell's records back: every consumer (Gymnasium evaluation, statistics, videos,
tuning) reads them through here, and the per-cell evaluations store their results through it.

A cell's per-update training metrics are `metrics.jsonl` while it trains (rewritten whole after
each chunk) and `metrics.parquet` once it has finished (`compact_metrics`: zstd Parquet, the
same numbers, checked); `read_metrics` reads either. `python -m sweep compact RESULTS_DIR`
compacts every finished cell under RESULTS_DIR.

A finished cell's results read back typed: `CellResult.from_final` (its `final.json`, with its
policies' evaluations through `CellResult.with_evaluations`), each number under one name; `load`
gives every seed of every finished cell under a folder as one pandas DataFrame.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import struct
from typing import TYPE_CHECKING, Any

import numpy as np

from mjx_race.atomic import atomic_path, write_atomic

if TYPE_CHECKING:
    import pandas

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


PRIMARY_SHARE = 0.1  # the primary endpoint: each seed's mean over its last tenth of evaluations (docs/methods.md)


def primary_count(evaluated: int) -> int:
    """How many of a seed's `evaluated` evaluations the primary endpoint averages: the last
    PRIMARY_SHARE of them, rounded up (so never none)."""
    return max(1, int(np.ceil(round(evaluated * PRIMARY_SHARE, 9))))  # round: 0.1 x 30 is 3.0000000000000004


def primary_returns(folder: str, until: int | None = None) -> np.ndarray:
    """[S] the primary endpoint of each seed, in seed order: its mean evaluation return over its
    last `primary_count` evaluations (each evaluation's return is already the mean over the
    episodes it ran, so a final evaluation of more episodes counts with its own lower noise).
    `until`: of the run cut at that many env steps, its evaluations up to there (ValueError where
    it has none there)."""
    records = evaluations(folder)
    if until is not None:
        records = [r for r in records if r["env_steps"] <= until]
        if not records:
            raise ValueError(f"{folder}: no evaluation at or before {until:,} env steps")
    updates = sorted({r["update"] for r in records})
    last = set(updates[-primary_count(len(updates)) :])
    returns = collections.defaultdict(list)
    for r in records:
        if r["update"] in last:
            returns[r["seed"]].append(r["eval_return"])
    return np.array([np.mean(returns[s]) for s in sorted(returns)])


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


GYM_EPISODES = 10
"""Episodes per seed: the Gymnasium env's own reset noise, reset seeds 0..E-1 for every policy."""
# a cell's policy evaluations (sweeps.gym_eval, race_eval, racer_eval): the file each caches its result in
EVALUATION_FILES = {"gym": "gym_eval.json", "race": "race_eval.json", "racers": "racer_eval.json"}
# CellResult's name of each number an evaluation's file holds: {field: its key in the file}
EVALUATION_FIELDS = {
    "gym": {"gym_return_mean": "gym_return_mean", "gym_return_std": "gym_return_std", "gym_ratio": "ratio"},
    "race": {"race_return_mean": "race_return_mean", "race_return_std": "race_return_std", "race_ratio": "ratio"},
    "racers": {
        "racers_alone_return": "racer_return_mean",
        "racers_alone_mean": "mean_over_racers",
        "racers_alone_std": "mean_over_racers_std",
    },
}
# each file's per-seed returns, in seed order (racer_eval.json's: a list per seed, one per racer)
EVALUATION_SEEDS = {"gym": "gym_return", "race": "race_return", "racers": "racer_return"}


def gym_file(integrator: str | None = None) -> str:
    """The file caching a Gymnasium evaluation: EVALUATION_FILES["gym"] in Gymnasium's own physics,
    else one per integrator set in its env (`sweeps.gym_eval --integrator`)."""
    return EVALUATION_FILES["gym"] if integrator is None else f"gym_eval_{integrator}.json"


def cached_evaluation(
    folder: str, kind: str, update: int, episodes: int = GYM_EPISODES, integrator: str | None = None
) -> dict | None:
    """The cell's cached policy evaluation of `kind` (EVALUATION_FILES) if it is fresh: computed at
    `update`, the cell's final one, and Gymnasium's of `episodes` per seed (under `integrator`, None:
    Gymnasium's own); else None. The one freshness rule of the evaluations' caches, for the
    evaluators and the pages alike."""
    if kind != "gym":
        return cached(folder, EVALUATION_FILES[kind], update=update)
    return cached(folder, gym_file(integrator), update=update, episodes=episodes, integrator=integrator)


def cached_evaluations(folder: str, update: int) -> dict[str, dict | None]:
    """{kind: result} of the cell's cached policy evaluations (EVALUATION_FILES) at `update`, the
    cell's final one (`cached_evaluation`; Gymnasium's of GYM_EPISODES episodes); None for one
    absent or stale. Reads only: nothing is computed."""
    return {kind: cached_evaluation(folder, kind, update) for kind in EVALUATION_FILES}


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


@dataclasses.dataclass(frozen=True, kw_only=True)
class CellResult:
    """A finished cell's results, each number under one name: its final record (`final.json`, as
    `runner._final_record` writes it: `from_final`) and its policies' evaluations where they are
    cached (`with_evaluations`). The results pages read its fields; `as_record` gives it as the
    dict a grid's summary.csv writes."""

    folder: str
    """The cell's folder (GRID_FOLDER/TASK__VARIANT)."""
    task: str
    """The task, as `MultiHopper`."""
    variant: str
    """The variant's name, as `3A-Sh-Decent-Comp` (`sweeps.variants.parse` reads it)."""
    num_racers: int
    """Racers in the cell's race: 1 for SA."""
    seeds: int
    """Seeds trained."""
    eval_return_mean: float
    """The final evaluation's return alone (rivals' part zero), mean over seeds."""
    eval_return_std: float
    """The final evaluation's return alone, std over seeds (ddof 0)."""
    env_steps: int
    """Env steps of each seed at the final update (`PPOConfig.samples_after`)."""
    robot_samples: int
    """Robot samples of each seed at the final update: env steps times racers."""
    wall_s: float
    """Seconds from the run's start to its last evaluation, summed over resumed sessions."""
    compile_s: float
    """Seconds the last training chunk took to compile."""
    steps_per_second: float
    """Env steps per second, the median over seed 0's evaluation records."""
    finite: bool
    """Whether every float of the training and evaluation records is finite (False: the run failed)."""
    nonfinite: int
    """Training racers put out by a non-finite action or physics state, over all updates and seeds."""
    eval_nonfinite: int
    """Evaluation racers put out by a non-finite action or physics state, over all evaluations and seeds."""
    config: dict
    """The PPOConfig the cell ran, as a dict."""
    env: dict
    """What `mjx_race.make` needs to build the cell's race again (`RaceEnv.spec`)."""
    physics: dict | None = None
    """The task's physics options; None in a record that predates them."""
    platform: dict
    """Where and with what it ran (`runner.platform_record`): code version, libraries, backend, devices, CPU."""
    gym_return_mean: float | None = None
    """The final policies' return in Gymnasium's own v5 env (`sweeps.gym_eval`), mean over seeds
    and episodes; None where not cached."""
    gym_return_std: float | None = None
    """The std over seeds of each seed's mean Gymnasium return; None where not cached."""
    gym_ratio: float | None = None
    """gym_return_mean / the final evaluation's mean return: the share of its return a policy keeps
    in Gymnasium; None where not cached."""
    race_return_mean: float | None = None
    """The final policies' return in their own training race (`sweeps.race_eval`), mean over seeds;
    None where not cached or of one racer."""
    race_return_std: float | None = None
    """The race return's std over seeds; None where not cached or of one racer."""
    race_ratio: float | None = None
    """race_return_mean / the final evaluation's mean return alone; None where not cached or of one racer."""
    racers_alone_return: list[float] | None = None
    """With one policy per racer, each racer's policy alone (`sweeps.racer_eval`), mean over seeds,
    one per racer; None where not cached or of one shared policy."""
    racers_alone_mean: float | None = None
    """The mean over seeds of each seed's mean over its racers' returns alone; None as racers_alone_return."""
    racers_alone_std: float | None = None
    """The std over seeds of each seed's mean over its racers' returns alone; None as racers_alone_return."""

    @property
    def grid(self) -> str:
        """The name of the grid folder the cell lies in, as `table`."""
        return os.path.basename(os.path.dirname(os.path.normpath(self.folder)))

    @classmethod
    def from_final(cls, final: dict, folder: str) -> CellResult:
        """The cell in `folder` from its final record `final`: `final.json`'s keys, and those
        `as_record` adds for the evaluations. A key it lacks or has no field for is a ValueError
        naming the folder: reading it back must lose nothing."""
        fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "folder"}
        missing = [n for n, f in fields.items() if n not in final and f.default is dataclasses.MISSING]
        unknown = [k for k in final if k not in fields]
        if missing or unknown:
            raise ValueError(f"{folder}: final record lacks {missing} and has no field for {unknown}")
        return cls(folder=folder, **final)

    def with_evaluations(self, gym: dict | None, race: dict | None, racers: dict | None) -> CellResult:
        """This cell with its policies' evaluations: the results of `sweeps.gym_eval`, `race_eval`
        and `racer_eval` (as their files hold them; EVALUATION_FIELDS names each number here), each
        None where absent or not of this cell, which leaves its fields as they are."""
        results: dict[str, dict | None] = {"gym": gym, "race": race, "racers": racers}
        found = {
            name: result[key]
            for kind, result in results.items()
            if result is not None
            for name, key in EVALUATION_FIELDS[kind].items()
        }
        return dataclasses.replace(self, **found)

    def as_record(self) -> dict:
        """The final record with its evaluations, as a grid's summary.csv writes it
        (`report.write_summary`): the keys of `final.json` and then the evaluations' in field
        order, less the optional ones that are None (an evaluation not cached, a field an older
        record lacks); not the folder."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "folder" and not (f.default is None and getattr(self, f.name) is None)
        }


# `load`'s columns: {name: what it holds}
SEED_COLUMNS = {
    "grid": "the name of the grid folder the cell lies in (CellResult.grid)",
    "folder": "the cell's folder",
    "task": "the task",
    "variant": "the variant's name",
    "num_racers": "racers in the cell's race",
    "seed": "the seed",
    "eval_return": "the seed's final evaluation return alone (its last update in evals.jsonl)",
    "primary_return": "the seed's primary endpoint (`primary_returns`)",
    "gym_return": "the seed's mean return in Gymnasium (gym_eval.json); NaN where not cached",
    "race_return": "the seed's return in its own race (race_eval.json); NaN where not cached",
    "racers_alone_mean": "the seed's mean over its racers' policies alone (racer_eval.json); NaN where not cached",
    "code_version": "the code version of its final record's platform",
    "cpu": "the CPU it ran on (platform); None where the record predates the field",
    "backend": "the physics backend it ran (platform's physics_backend)",
}


def load(root: str) -> pandas.DataFrame:
    """Every seed of every finished cell under `root` (`finished_cells`: `results`, a grid's
    folder or one cell's) as one DataFrame: a row per cell and seed, in folder and seed order,
    columns SEED_COLUMNS."""
    import pandas as pd  # only where records are tabulated: reading one stays light

    rows = [row for folder in finished_cells(root) for row in _seed_rows(folder)]
    return pd.DataFrame(rows, columns=list(SEED_COLUMNS))


def _seed_rows(folder: str) -> list[dict[str, Any]]:
    """`load`'s rows of the finished cell in `folder`, one per seed of its final evaluation."""
    cell = CellResult.from_final(final_record(folder), folder)
    update, finals = final_evaluations(folder)
    primary = primary_returns(folder)
    cached_seeds = {
        kind: _per_seed(folder, kind, result, len(finals)) for kind, result in cached_evaluations(folder, update).items()
    }
    return [
        {
            "grid": cell.grid,
            "folder": folder,
            "task": cell.task,
            "variant": cell.variant,
            "num_racers": cell.num_racers,
            "seed": r["seed"],
            "eval_return": r["eval_return"],
            "primary_return": float(primary[i]),
            "gym_return": cached_seeds["gym"][i],
            "race_return": cached_seeds["race"][i],
            "racers_alone_mean": cached_seeds["racers"][i],
            "code_version": cell.platform.get("code_version"),
            "cpu": cell.platform.get("cpu"),
            "backend": cell.platform.get("physics_backend"),
        }
        for i, r in enumerate(finals)
    ]


def _per_seed(folder: str, kind: str, result: dict | None, seeds: int) -> list[float]:
    """A cached evaluation's return of each seed, in seed order (racer_eval.json's: the mean over
    the seed's racers); NaN for each where it is not cached. Another seed count is a ValueError."""
    if result is None:
        return [math.nan] * seeds
    values = [float(np.mean(v)) for v in result[EVALUATION_SEEDS[kind]]]
    if len(values) != seeds:
        raise ValueError(f"{folder}: {EVALUATION_FILES[kind]} has {len(values)} seeds, its final evaluation {seeds}")
    return values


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
