"""A cell's training metrics as Parquet (sweeps.records): the same records as its JSONL, bit for bit,
or no Parquet file at all."""

from __future__ import annotations

import json
import math
import os
import struct

import numpy as np
import pyarrow.parquet as pq
import pytest

from sweeps import records
from sweeps.records import METRICS_JSONL, METRICS_PARQUET, MetricsDiffer, compact_metrics, read_jsonl, read_metrics

COMMITTED_CELL = os.path.join(os.path.dirname(__file__), "..", "results", "table", "MultiHopper__3A-Sh-Decent-Comp")


def _f32(x: float) -> float:
    """A value as the runner records it: a float32 metric through `float()`."""
    return float(np.float32(x))


def _synthetic() -> list[dict]:
    """Records as `runner.update_records` writes them, and what else a column may hold: a float64-only
    value, NaN, infinities, -0.0, an int past int16, a key one record lacks."""
    out = [
        {
            "update": u,
            "seed": s,
            "policy_loss": _f32(0.1 * u - s),
            "value_loss": _f32(u / 3),
            "lr": 0.1 if (u, s) == (2, 1) else _f32(3e-4),
            "big": 40_000 * u,
        }
        for u in range(1, 4)
        for s in range(2)
    ]
    out[1]["policy_loss"] = math.nan
    out[2]["value_loss"], out[3]["value_loss"], out[4]["value_loss"] = math.inf, -math.inf, -0.0
    out[5].pop("big")
    return out


def _write_jsonl(folder, rows: list[dict]) -> None:
    (folder / METRICS_JSONL).write_text("".join(json.dumps(r) + "\n" for r in rows))


def _bits(rows: list[dict]) -> list[list]:
    """Each record as (key, type, value) in its key order, a float as its 8 bytes: equal lists are
    equal bit for bit (any NaN as one, as JSON writes them)."""

    def value(v):
        return ("nan" if math.isnan(v) else struct.pack("<d", v)) if isinstance(v, float) else v

    return [[(k, type(v).__name__, value(v)) for k, v in r.items()] for r in rows]


def test_compact_keeps_every_record_bit_for_bit(tmp_path):
    _write_jsonl(tmp_path, _synthetic())
    from_jsonl = read_jsonl(str(tmp_path / METRICS_JSONL))
    assert compact_metrics(str(tmp_path)) == len(from_jsonl)
    assert not (tmp_path / METRICS_JSONL).exists() and (tmp_path / METRICS_PARQUET).exists()
    assert _bits(read_metrics(str(tmp_path))) == _bits(from_jsonl)
    schema = pq.read_schema(tmp_path / METRICS_PARQUET)
    types = {name: str(schema.field(name).type) for name in schema.names}
    assert types == {
        "update": "int8",
        "seed": "int8",
        "policy_loss": "float",
        "value_loss": "float",
        "lr": "double",
        "big": "int32",
    }  # lr holds 0.1, no float32
    assert compact_metrics(str(tmp_path)) is None  # compacted already: left as it is


def test_compact_keeps_the_jsonl_when_the_parquet_would_differ(tmp_path, monkeypatch):
    _write_jsonl(tmp_path, _synthetic())
    before = (tmp_path / METRICS_JSONL).read_text()
    table = records._metrics_table
    monkeypatch.setattr(records, "_metrics_table", lambda folder, rows: table(folder, rows[:-1]))
    with pytest.raises(MetricsDiffer, match=f"{tmp_path}: .*6 records, 5 read back.*kept {METRICS_JSONL}"):
        compact_metrics(str(tmp_path))
    assert (tmp_path / METRICS_JSONL).read_text() == before
    assert sorted(os.listdir(tmp_path)) == [METRICS_JSONL]  # no parquet file, no temporary one


def test_compact_finds_a_float_whose_bits_changed(tmp_path, monkeypatch):
    _write_jsonl(tmp_path, _synthetic())
    table = records._metrics_table

    def nudged(rows):
        first = dict(rows[0], value_loss=_f32(np.nextafter(np.float32(rows[0]["value_loss"]), np.float32(1))))
        return [first, *rows[1:]]

    monkeypatch.setattr(records, "_metrics_table", lambda folder, rows: table(folder, nudged(rows)))
    with pytest.raises(MetricsDiffer, match="record 0: value_loss="):
        compact_metrics(str(tmp_path))
    assert (tmp_path / METRICS_JSONL).exists() and not (tmp_path / METRICS_PARQUET).exists()


def test_read_metrics_prefers_the_parquet_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_metrics(str(tmp_path))
    rows = _synthetic()
    _write_jsonl(tmp_path, rows[:2])
    assert _bits(read_metrics(str(tmp_path))) == _bits(rows[:2])  # JSONL alone: read
    records.write_metrics(str(tmp_path), rows)
    _write_jsonl(tmp_path, rows[:2])  # both (a resume swapping them): the parquet file's
    assert _bits(read_metrics(str(tmp_path))) == _bits(rows)


@pytest.mark.parametrize(
    "rows,match",
    [
        ([{"update": 1, "x": None}], "x=None"),
        ([{"update": 1, "x": 1.5}, {"update": 2, "x": 2}], r"column x holds \['float', 'int'\]"),
        ([{"update": 2**63}], "update has ints outside int64"),
        ([], "no metrics records"),
    ],
)
def test_records_parquet_cannot_hold_are_refused(tmp_path, rows, match):
    _write_jsonl(tmp_path, rows)
    with pytest.raises(ValueError, match=match):
        compact_metrics(str(tmp_path))
    assert (tmp_path / METRICS_JSONL).exists() and not (tmp_path / METRICS_PARQUET).exists()


def test_records_whose_key_order_parquet_cannot_keep_are_refused(tmp_path):
    _write_jsonl(tmp_path, [{"update": 1, "x": 1.0}, {"x": 2.0, "update": 2}])
    with pytest.raises(MetricsDiffer, match="record 1 has keys"):
        compact_metrics(str(tmp_path))
    assert (tmp_path / METRICS_JSONL).exists()


def test_compact_results_leaves_cells_that_have_not_finished(tmp_path):
    done, training = tmp_path / "grid" / "done", tmp_path / "grid" / "training"
    for folder in (done, training):
        folder.mkdir(parents=True)
        _write_jsonl(folder, _synthetic())
    (done / "final.json").write_text("{}")
    assert records.main([str(tmp_path)]) == {str(done): len(_synthetic())}
    assert sorted(os.listdir(done)) == ["final.json", METRICS_PARQUET]
    assert sorted(os.listdir(training)) == [METRICS_JSONL]
    assert records.compact_results(str(tmp_path)) == {}  # again: nothing left to do


def test_a_finished_cell_trained_on_again_goes_back_to_jsonl(tmp_path):
    """A cell whose final.json was deleted resumes from a checkpoint: its chunks rewrite the JSONL,
    so its parquet file (read first) must not stay behind them."""
    from sweeps import runner

    rows = _synthetic()
    records.write_metrics(str(tmp_path), rows)
    path = str(tmp_path / METRICS_JSONL)
    assert _bits(runner._metrics_so_far(str(tmp_path), path, 2)) == _bits([r for r in rows if r["update"] <= 2])
    assert not (tmp_path / METRICS_PARQUET).exists()
    assert _bits(read_jsonl(path)) == _bits(rows)  # all of them, as the parquet file had them


def test_the_committed_cell_has_every_update_of_every_seed():
    final = records.final_record(COMMITTED_CELL)
    config = final["config"]
    per_update = config["rollout_length"] * config["num_worlds"]
    updates = config["total_env_steps"] // per_update
    assert final["env_steps"] == updates * per_update
    assert os.path.exists(os.path.join(COMMITTED_CELL, METRICS_PARQUET))
    assert not os.path.exists(os.path.join(COMMITTED_CELL, METRICS_JSONL))
    rows = read_metrics(COMMITTED_CELL)
    assert len(rows) == updates * final["seeds"] == 5000
    assert [(r["update"], r["seed"]) for r in rows] == [(u, s) for u in range(1, updates + 1) for s in range(final["seeds"])]
    assert all(r["env_steps"] == r["update"] * per_update for r in rows)
    assert all(math.isfinite(v) for r in rows for v in r.values())
    assert len({tuple(r) for r in rows}) == 1 and "policy_loss" in rows[0]
