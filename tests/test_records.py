"""A cell's training metrics as Parquet (sweeps.records): the same records as its JSONL, bit for bit,
or no Parquet file at all."""

from __future__ import annotations

import json
import math
import os
import shutil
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


# --- a finished cell's results, typed (CellResult) and tabulated (load) ---

RESULTS = os.path.join(os.path.dirname(__file__), "..", "results")
COMMITTED_FINALS = sorted(os.path.relpath(root, RESULTS) for root, _, files in os.walk(RESULTS) if "final.json" in files)
# cells of each kind of evaluation: Gymnasium's and the race's; each racer's alone too; Gymnasium's alone (SA)
EVALUATED_CELLS = ("table/MultiHopper__3A-Sh-Decent-Comp", "ablation/MultiHalfCheetah__3A-Sp-Decent-Comp", "sa/MultiHopper__SA")


def _merged_as_before(final: dict, gym: dict | None, race: dict | None, each: dict | None) -> dict:
    """`final` with the evaluations merged in as `cli.with_policy_evals` merged them into a dict
    before there was a CellResult (its code, as it was)."""
    if gym is not None:
        final = dict(final, gym_return_mean=gym["gym_return_mean"], gym_return_std=gym["gym_return_std"], gym_ratio=gym["ratio"])
    if race is not None:
        final = dict(
            final, race_return_mean=race["race_return_mean"], race_return_std=race["race_return_std"], race_ratio=race["ratio"]
        )
    if each is not None:
        final = dict(
            final,
            racers_alone_return=each["racer_return_mean"],
            racers_alone_mean=each["mean_over_racers"],
            racers_alone_std=each["mean_over_racers_std"],
        )
    return final


@pytest.fixture(scope="module")
def table():
    """`records.load` of every committed cell."""
    return records.load(RESULTS)


@pytest.mark.parametrize("cell", COMMITTED_FINALS)
def test_every_committed_final_record_reads_back_unchanged(cell):
    folder = os.path.join(RESULTS, cell)
    final = records.final_record(folder)
    result = records.CellResult.from_final(final, folder)
    assert result.as_record() == final and list(result.as_record()) == list(final)  # the same keys in the same order
    assert records.CellResult.from_final(result.as_record(), folder) == result
    assert result.grid == os.path.basename(os.path.dirname(cell))


@pytest.mark.parametrize("cell", EVALUATED_CELLS)
def test_a_cells_evaluations_read_back_as_with_policy_evals_merged_them(cell):
    from sweeps import cli  # its evaluations read the committed results back: nothing is computed

    folder = os.path.join(RESULTS, cell)
    final = records.final_record(folder)
    cached = records.cached_evaluations(folder, records.final_evaluations(folder)[0])
    before = _merged_as_before(final, cached["gym"], cached["race"], cached["racers"])
    assert cli.with_policy_evals(final, folder).as_record() == before
    result = records.CellResult.from_final(final, folder).with_evaluations(**cached)
    assert result.as_record() == before and records.CellResult.from_final(before, folder) == result
    assert result.gym_ratio == cached["gym"]["ratio"]  # one name for gym_eval.json's `ratio`


def test_a_final_record_of_a_key_it_lacks_or_has_no_field_for_is_refused():
    folder = os.path.join(RESULTS, EVALUATED_CELLS[0])
    final = records.final_record(folder)
    with pytest.raises(ValueError, match=r"lacks \[\] and has no field for \['gym_return'\]"):
        records.CellResult.from_final(dict(final, gym_return=[1.0]), folder)
    with pytest.raises(ValueError, match=r"lacks \['seeds'\]"):
        records.CellResult.from_final({k: v for k, v in final.items() if k != "seeds"}, folder)


def test_load_has_a_row_per_committed_cell_and_seed(table):
    folders = records.finished_cells(RESULTS)
    assert list(table.columns) == list(records.SEED_COLUMNS)
    assert len(table) == sum(records.final_record(f)["seeds"] for f in folders)
    assert sorted(set(table["folder"])) == folders and not table.duplicated(["folder", "seed"]).any()
    grid = records.load(os.path.join(RESULTS, "table"))  # one grid folder: its rows of the whole
    assert (
        set(grid["grid"]) == {"table"}
        and len(grid) == (table["folder"].str.startswith(os.path.join(RESULTS, "table") + os.sep)).sum()
    )


def test_loads_row_of_a_committed_seed_is_its_records(table):
    for cell in EVALUATED_CELLS:
        folder = os.path.join(RESULTS, cell)
        rows = table[table["folder"] == folder].sort_values("seed")
        update, finals = records.final_evaluations(folder)
        assert list(rows["seed"]) == [r["seed"] for r in finals]
        assert list(rows["eval_return"]) == [r["eval_return"] for r in finals]  # the last update's
        assert update == max(r["update"] for r in records.evaluations(folder))
        np.testing.assert_array_equal(rows["primary_return"], records.primary_returns(folder))
        cached = records.cached_evaluations(folder, update)
        assert list(rows["gym_return"]) == cached["gym"]["gym_return"]
        per_racer = [np.mean(r) for r in cached["racers"]["racer_return"]] if cached["racers"] else [math.nan] * len(finals)
        np.testing.assert_array_equal(rows["racers_alone_mean"], per_racer)
        final = records.final_record(folder)
        assert set(rows["code_version"]) == {final["platform"]["code_version"]}
        assert set(rows["backend"]) == {final["platform"]["physics_backend"]} and set(rows["cpu"]) == {final["platform"]["cpu"]}
    folder = os.path.join(RESULTS, EVALUATED_CELLS[0])  # of N > 1: raced too
    race = records.cached_evaluations(folder, records.final_evaluations(folder)[0])["race"]
    assert list(table[table["folder"] == folder].sort_values("seed")["race_return"]) == race["race_return"]


def test_a_cell_without_cached_evaluations_reads_as_none_and_nan(tmp_path):
    source = os.path.join(RESULTS, EVALUATED_CELLS[0])
    cell = tmp_path / "table" / os.path.basename(source)
    shutil.copytree(source, cell, ignore=shutil.ignore_patterns("*_eval.json", "reproduce*.json"))
    final = records.final_record(str(cell))
    result = records.CellResult.from_final(final, str(cell)).with_evaluations(None, None, None)
    assert (result.gym_return_mean, result.race_ratio, result.racers_alone_return) == (None, None, None)
    assert result.as_record() == final  # nothing of them in the record the reports read
    assert records.cached_evaluations(str(cell), records.final_evaluations(str(cell))[0]) == dict.fromkeys(
        records.EVALUATION_FILES
    )
    stale = dict(json.loads(open(os.path.join(source, "gym_eval.json")).read()), update=1)  # of another update
    (cell / "gym_eval.json").write_text(json.dumps(stale))
    rows = records.load(str(tmp_path))
    assert len(rows) == final["seeds"] and rows[["gym_return", "race_return", "racers_alone_mean"]].isna().all().all()
    assert list(rows["eval_return"]) == [r["eval_return"] for r in records.final_evaluations(str(cell))[1]]


def test_the_evaluators_serve_their_cache_by_the_pages_freshness_rule(tmp_path):
    from ppo import checkpoint
    from sweeps import gym_eval, race_eval

    source = os.path.join(RESULTS, EVALUATED_CELLS[0])  # committed: no checkpoint to compute one from
    cell = tmp_path / "table" / os.path.basename(source)
    shutil.copytree(source, cell)
    update = records.final_evaluations(str(cell))[0]
    assert gym_eval.evaluate_cell(str(cell)) == records.cached_evaluation(str(cell), "gym", update)
    assert race_eval.evaluate_cell(str(cell)) == records.cached_evaluations(str(cell), update)["race"]
    assert records.cached_evaluation(str(cell), "gym", update, episodes=records.GYM_EPISODES + 1) is None
    assert records.cached_evaluation(str(cell), "race", update + 1) is None
    # a stale cache is computed again, from policies this committed cell does not keep
    with pytest.raises(checkpoint.NoCheckpoint, match="nor a policy file"):
        gym_eval.evaluate_cell(str(cell), episodes=records.GYM_EPISODES + 1)
