"""The sweep: variant names, grids, and the smoke grid end to end with a resumed cell."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

import mjx_race
from mjx_race.render import gif_comment
from ppo.config import CPU_1M, PAPER
from sweeps import cli, grids, race_eval, report
from sweeps.records import read_metrics, write_metrics
from sweeps.variants import Variant, parse

PAPER_NAMES = {
    "SA": Variant(1, "none", "shared", "local"),
    "3A-Sh-Decent": Variant(3, "none", "shared", "local"),
    "3A-Sh-Cent": Variant(3, "none", "shared", "global"),
    "4A-Sp-Decent-Comp": Variant(4, "relative", "separate", "local"),
    "3A-Sh-Decent-Noi": Variant(3, "noise", "shared", "local"),
    "5A-Sh-Decent-Comp": Variant(5, "relative", "shared", "local"),
    "2A-Sh-Cent-Comp": Variant(2, "relative", "shared", "global"),
}


@pytest.mark.parametrize("name", sorted(PAPER_NAMES))
def test_paper_names_parse_to_their_axes_and_back(name):
    assert parse(name) == PAPER_NAMES[name]
    assert parse(name).name == name


@pytest.mark.parametrize(
    "name,part",
    [("3A-Xx-Decent", "'Xx'"), ("3A-Sh-Central", "'Central'"), ("3A-Sh-Decent-Race", "'Race'"), ("0A-Sh-Decent", "racer count")],
)
def test_bad_names_say_which_part_is_wrong(name, part):
    with pytest.raises(ValueError, match=part):
        parse(name)
    with pytest.raises(ValueError, match="Sh|Sp|Decent|Comp"):
        parse(name)


def test_grids_parse_and_table_grid_is_the_papers():
    for grid in grids.GRIDS.values():
        for v in grid.variants:
            parse(v)
    table = grids.GRIDS["table"]
    assert len(table.variants) == 10 and table.seeds == 10
    assert grids.GRIDS["table"].budgets["paper"].steps_for("MultiWalker2d") == 49_995_000  # 3333 updates
    assert report.paper_setting("3A-Sh-Decent-Comp") == "Sh-Decent-Comp"
    assert report.paper_numbers()[("Hopper", "Sh-Decent-Comp", 3)] == ("3688", "173")
    for grid in grids.GRIDS.values():  # whole chunks: no second program for a remainder
        for cell in cli.cells_of(grid.name, "cpu", 1, None):
            assert cell.cfg.num_updates % cell.chunk == 0, cell.name


def test_cli_errors_name_the_allowed_values():
    with pytest.raises(SystemExit, match="unknown grid 'huge'.*quick"):
        cli.cells_of("huge", "cpu", None, None)
    with pytest.raises(SystemExit, match="unknown budget 'gpu'"):
        cli.cells_of("quick", "gpu", None, None)
    with pytest.raises(SystemExit, match="--only 'Nope' matches no cell"):
        cli.cells_of("quick", "cpu", None, "Nope")


def test_set_overrides_parse_as_their_fields_types():
    pairs = ["gamma=0.99", "distribution=gaussian", "hidden_sizes=32,32", "anneal_lr=false", "num_epochs=4"]
    assert cli.parse_overrides(pairs) == dict(
        gamma=0.99, distribution="gaussian", hidden_sizes=(32, 32), anneal_lr=False, num_epochs=4
    )
    gaussian = cli.parse_overrides(["distribution=gaussian"])
    (cell,) = cli.cells_of("sa", "cpu", 1, "MultiHalfCheetah__SA", overrides=gaussian)
    assert cell.cfg == CPU_1M.replace(distribution="gaussian")  # the override beats the task's Beta
    with pytest.raises(SystemExit, match=r"--set 'gama=1': expected FIELD=VALUE with FIELD one of .*'gamma'"):
        cli.parse_overrides(["gama=1"])
    with pytest.raises(SystemExit, match="--set gamma='x': expected float"):
        cli.parse_overrides(["gamma=x"])
    with pytest.raises(SystemExit, match="--set anneal_lr='maybe': expected true or false"):
        cli.parse_overrides(["anneal_lr=maybe"])


@pytest.mark.parametrize("grid", ["sa", "table", "ablation"])
def test_cpu_budgets_train_the_frozen_preset_and_paper_budgets_the_papers(grid):
    for budget, preset in (("cpu", CPU_1M), ("paper", PAPER)):
        for cell in cli.cells_of(grid, budget, 1, None):
            own = dict(
                policy_sharing=cell.variant.policy_sharing,
                critic_input=cell.variant.critic_input,
                distribution="beta" if cell.task == "MultiHalfCheetah" else "gaussian",
            )
            if budget == "cpu" and cell.task == "MultiAnt":
                own.update(init_log_std=-0.5)  # the one task-specific field (CPU_1M_TASK_FIELDS)
            total = cell.cfg.total_env_steps if budget == "paper" else preset.total_env_steps
            assert cell.cfg == preset.replace(total_env_steps=total, **own), cell.name
    assert sorted(c.task for c in cli.cells_of("sa", "cpu", None, None)) == sorted(mjx_race.TASKS)


# ---------------------------------------------------------------- the smoke grid, end to end

SWEEP = pytest.mark.xdist_group("sweep")
VOLATILE = ("wall_s", "compile_s", "steps_per_second")  # timings: differ between any two runs


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """`python -m sweep smoke` once (its cells sharded over the suite's 2 host devices)."""
    import jax

    assert len(jax.devices()) == 2, "conftest asks for 2 host devices"
    out = tmp_path_factory.mktemp("results")
    paths = cli.main(["smoke", "--out", str(out), "--no-progress"])
    return out / "smoke", paths


def _jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f]


def _stable(records):
    return [{k: v for k, v in r.items() if k not in VOLATILE} for r in records]


@pytest.mark.slow
@SWEEP
def test_smoke_grid_writes_every_output(smoke):
    from PIL import Image

    folder, paths = smoke
    cells = cli.cells_of("smoke", "cpu", None, None)
    with open(folder / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["task"], r["variant"]) for r in rows] == [(c.task, c.variant.name) for c in cells]
    table = (folder / "table.md").read_text().strip().splitlines()
    assert len(table) == 2 + len(cells) and "paper" in table[0]
    for cell, row in zip(cells, rows):
        d = folder / cell.name
        final = json.loads((d / "final.json").read_text())
        assert final["env_steps"] == cell.cfg.num_updates * cell.cfg.env_steps_per_update
        assert final["robot_samples"] == final["env_steps"] * cell.variant.num_racers
        assert final["env"]["competition"] == cell.variant.competition  # the cell's, not the trainer env's default
        assert float(row["eval_return_mean"]) == pytest.approx(final["eval_return_mean"])
        assert float(row["steps_per_second"]) > 0
        assert not (d / "metrics.jsonl").exists()  # a finished cell's metrics are compacted
        metrics, evals = read_metrics(d), _jsonl(d / "evals.jsonl")
        assert len(metrics) == cell.cfg.num_updates * cell.seeds  # every update, every seed
        assert len(evals) == cell.cfg.num_updates // cell.chunk * cell.seeds
        assert all(np.isfinite(r["policy_loss"]) for r in metrics)
        assert all(np.isfinite(r["eval_return"]) for r in evals)
    for path in paths["plots"]:
        with Image.open(path) as image:
            image.verify()
        with Image.open(path) as image:
            assert image.size[0] > 100 and np.asarray(image.convert("L")).std() > 1.0
    finals = [json.loads((folder / c.name / "final.json").read_text()) for c in cells]
    assert finals[1]["compile_s"] < 0.2 * finals[0]["compile_s"], "cells of one shape share programs"
    report_md = (folder / "report.md").read_text()
    assert all(os.path.basename(p) in report_md for p in paths["plots"])
    assert "This grid has no SA cell" in report_md and "Comp against SA" not in report_md  # nothing promised
    assert [os.path.basename(p) for p in paths["videos"]] == ["race_MultiHopper__2A-Sh-Decent-Comp.gif"]
    assert "race_MultiHopper__2A-Sh-Decent-Comp.gif" in report_md
    with Image.open(paths["videos"][0]) as gif:
        assert gif.n_frames > 1 and gif.size == report.VIDEO_SIZE
    assert gif_comment(paths["videos"][0]) == report.run_stamp(folder / "MultiHopper__2A-Sh-Decent-Comp")


@pytest.mark.slow
@SWEEP
def test_finished_cells_are_not_recomputed(smoke):
    folder, _ = smoke
    records = [*folder.rglob("*.json*"), *folder.rglob("*.parquet")]
    before = {p: p.stat().st_mtime_ns for p in records}
    cli.main(["smoke", "--out", str(folder.parent), "--no-progress"])
    assert {p: p.stat().st_mtime_ns for p in [*folder.rglob("*.json*"), *folder.rglob("*.parquet")]} == before


@pytest.mark.slow
@SWEEP
def test_a_clone_without_checkpoints_reports_its_committed_cells(smoke, tmp_path, capsys):
    """A clone has the records, evaluations and GIF, not the checkpoints (and a cell trained before
    policy files, none of those): `python -m sweep` reads the cells back and reports them; an
    evaluation never made is left out, with a warning."""
    folder, _ = smoke
    clone = tmp_path / "smoke"
    shutil.copytree(folder, clone, ignore=shutil.ignore_patterns("ckpt", "policies.msgpack"))
    comp = clone / "MultiHopper__2A-Sh-Decent-Comp"
    (comp / race_eval.RESULT_FILE).unlink()  # made before race evaluations existed
    gif = clone / "race_MultiHopper__2A-Sh-Decent-Comp.gif"
    os.utime(gif, (0, 0))  # a checkout's order of mtimes, which says nothing of the run a GIF shows
    gif_bytes = gif.read_bytes()
    paths = cli.main(["smoke", "--out", str(tmp_path), "--no-progress"])
    assert "no up-to-date race_eval.json and no checkpoint" in capsys.readouterr().err
    assert [os.path.basename(p) for p in paths["videos"]] == [gif.name] and gif.read_bytes() == gif_bytes
    rows = {r["variant"]: r for r in csv.DictReader(open(clone / "summary.csv"))}
    assert rows["2A-Sh-Decent-Comp"]["race_ratio"] == "" and float(rows["2A-Sh-Decent-Comp"]["gym_ratio"]) > 0


@SWEEP
def test_a_clone_leaves_out_a_gif_of_another_run(smoke, tmp_path):
    """A cell run again after its GIF was made, read back without checkpoints or policy file: the
    report must not show the old run's race as the new one's."""
    folder, _ = smoke
    clone = tmp_path / "smoke"
    shutil.copytree(folder, clone, ignore=shutil.ignore_patterns("ckpt", "policies.msgpack"))
    final = clone / "MultiHopper__2A-Sh-Decent-Comp" / "final.json"
    final.write_text(json.dumps(dict(json.loads(final.read_text()), wall_s=1.0)))  # another run's record
    superseded, other_task = clone / "race_MultiHopper__2A-Sh-Decent.gif", clone / "race_MultiAnt__3A-Sh-Decent-Comp.gif"
    for gif in (superseded, other_task):  # once the best cell of Hopper, and another grid's task
        gif.write_bytes(b"GIF89a")
    paths = cli.main(["smoke", "--out", str(tmp_path), "--no-progress"])
    assert paths["videos"] == []
    assert not superseded.exists() and other_task.exists()
    report_md = (clone / "report.md").read_text()
    assert "race_MultiHopper__2A-Sh-Decent-Comp.gif is of another run of the cell" in report_md
    assert "![race]" not in report_md


@pytest.mark.slow
@SWEEP
def test_a_cell_killed_mid_run_resumes_to_the_same_numbers(smoke, tmp_path):
    """Crash state after the first chunk: records of the second chunk written, its checkpoint not
    (the worst moment), no final record. The rerun must equal the uninterrupted run."""
    folder, _ = smoke
    cell = cli.cells_of("smoke", "cpu", None, None)[-1]
    crashed = tmp_path / "smoke" / cell.name
    shutil.copytree(folder / cell.name, crashed)
    (crashed / "final.json").unlink()
    ckpts = sorted((crashed / "ckpt").iterdir())
    assert len(ckpts) == 2, "the cell must keep a checkpoint from before its last chunk"
    shutil.rmtree(ckpts[-1])
    # a cell that stops while it trains has its metrics as JSONL; compacted once it is done
    (crashed / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in read_metrics(crashed)))
    (crashed / "metrics.parquet").unlink()
    cli.main(["smoke", "--out", str(tmp_path), "--only", cell.name, "--no-progress"])
    assert not (crashed / "metrics.jsonl").exists()
    assert _stable(read_metrics(crashed)) == _stable(read_metrics(folder / cell.name))
    assert _stable(_jsonl(crashed / "evals.jsonl")) == _stable(_jsonl(folder / cell.name / "evals.jsonl"))
    ours, whole = (json.loads((d / "final.json").read_text()) for d in (crashed, folder / cell.name))
    assert _stable([ours]) == _stable([whole])


@pytest.mark.slow
@SWEEP
def test_a_cell_whose_newest_checkpoint_is_cut_short_resumes_to_the_same_numbers(smoke, tmp_path, capfd):
    """A disk that filled, or a copy cut short: every file of the newest checkpoint (its config
    JSON, orbax's metadata and manifests, the arrays) truncated to half its size."""
    folder, _ = smoke
    cell = cli.cells_of("smoke", "cpu", None, None)[-1]
    cut = tmp_path / "smoke" / cell.name
    shutil.copytree(folder / cell.name, cut)
    (cut / "final.json").unlink()
    newest = sorted((cut / "ckpt").iterdir())[-1]
    for name in (p for p in newest.rglob("*") if p.is_file()):
        os.truncate(name, name.stat().st_size // 2)
    metrics = read_metrics(cut)  # a finished cell's, compacted: the resume must train its last chunk's again
    last = max(r["update"] for r in metrics)
    write_metrics(cut, [dict(r, value_loss=-1.0) if r["update"] > last - cell.chunk else r for r in metrics])
    capfd.readouterr()
    cli.main(["smoke", "--out", str(tmp_path), "--only", cell.name, "--no-progress"])
    assert not (cut / "metrics.jsonl").exists()
    assert _stable(read_metrics(cut)) == _stable(read_metrics(folder / cell.name))
    assert _stable(_jsonl(cut / "evals.jsonl")) == _stable(_jsonl(folder / cell.name / "evals.jsonl"))
    lines = [line for line in capfd.readouterr().err.splitlines() if "checkpoint" in line]
    assert len(lines) == 1 and lines[0].startswith(f"could not read checkpoint {newest} ("), lines


@SWEEP
def test_a_finished_cell_is_not_read_back_for_another_backend(smoke):
    from sweeps.runner import run_cell

    folder, _ = smoke
    cell = cli.cells_of("smoke", "cpu", None, None, backend="mjx")[0]
    final = json.loads((folder / cell.name / "final.json").read_text())
    assert final["env"]["backend"] == "c" and final["platform"]["physics_backend"] == "c"
    assert final["platform"]["physics_call"] == "ffi"
    with pytest.raises(ValueError, match="finished on backend 'c', not 'mjx'"):
        run_cell(cell, str(folder / cell.name), progress=False)
    with pytest.raises(SystemExit, match="unknown backend 'gpu'"):
        cli.cells_of("smoke", "cpu", None, None, backend="gpu")


@SWEEP
def test_a_cell_is_not_read_back_or_resumed_under_other_settings(smoke, tmp_path):
    from sweeps import runner
    from sweeps.runner import run_cell

    folder, _ = smoke
    cell = cli.cells_of("smoke", "cpu", None, None, overrides={"gamma": 0.9})[0]
    other = r"ran with other PPO settings: gamma=0.995 \(asked 0.9\)"
    with pytest.raises(ValueError, match=other):
        run_cell(cell, str(folder / cell.name), progress=False)
    older = tmp_path / "older" / cell.name  # written before a config field existed: its default then
    shutil.copytree(folder / cell.name, older)
    final = json.loads((older / "final.json").read_text())
    del final["config"]["normalize_rewards"]
    (older / "final.json").write_text(json.dumps(final))
    same = cli.cells_of("smoke", "cpu", None, None)[0]
    assert run_cell(same, str(older), progress=False)["config"] == final["config"]
    started = tmp_path / cell.name  # interrupted: settings.json and checkpoints, no final.json
    shutil.copytree(folder / cell.name, started)
    (started / "final.json").unlink()
    with pytest.raises(ValueError, match=other):
        run_cell(cell, str(started), progress=False)
    again = tmp_path / "again" / same.name  # begun before, no checkpoint left: trained anew, by this code
    shutil.copytree(folder / same.name, again)
    (again / "final.json").unlink()
    shutil.rmtree(again / "ckpt")
    settings = json.loads((again / "settings.json").read_text())
    (again / "settings.json").write_text(json.dumps({**settings, "code_version": "0" * 40}))
    run_cell(same, str(again), progress=False)
    assert json.loads((again / "settings.json").read_text())["code_version"] == runner.code_version()


@SWEEP
def test_a_cell_is_not_read_back_under_other_physics(smoke):
    from sweeps.runner import run_cell

    folder, _ = smoke
    physics = cli.parse_overrides(["integrator=rk4", "iterations=50"], "--physics")
    assert physics == {"integrator": "rk4", "iterations": 50}
    cell = cli.cells_of("smoke", "cpu", None, None, physics=physics)[0]
    assert cell.physics_record()["integrator"] == "rk4"
    settings = json.loads((folder / cell.name / "settings.json").read_text())
    assert settings["physics"] == cli.cells_of("smoke", "cpu", None, None)[0].physics_record()
    with pytest.raises(ValueError, match=r"ran with other physics: integrator='euler' \(asked 'rk4'\)"):
        run_cell(cell, str(folder / cell.name), progress=False)
    with pytest.raises(SystemExit, match=r"--physics 'integrater=euler': expected FIELD=VALUE"):
        cli.parse_overrides(["integrater=euler"], "--physics")
    with pytest.raises(SystemExit, match="--physics: unknown integrator 'rk5'"):
        cli.cells_of("smoke", "cpu", None, None, physics={"integrator": "rk5"})


def test_sa_runs_gymnasiums_exact_physics_in_c_and_others_the_c_default():
    gym = mjx_race.tasks.TASKS["MultiHopper"].gymnasium_physics
    c_default = mjx_race.tasks.TASKS["MultiHopper"].c_physics
    assert c_default.integrator == "euler" and gym.integrator == "rk4"
    (sa,) = cli.cells_of("sa", "cpu", None, "MultiHopper__SA", backend="c")
    (table,) = cli.cells_of("table", "cpu", None, "MultiHopper__SA", backend="c")
    (pinned,) = cli.cells_of("table", "cpu", None, "MultiHopper__SA", backend="c", gymnasium=True)
    assert sa.physics_record() == pinned.physics_record() == dataclasses.asdict(gym)
    assert table.physics_record() == dataclasses.asdict(c_default)
    (tweaked,) = cli.cells_of("sa", "cpu", None, "MultiHopper__SA", backend="c", physics={"iterations": 7})
    assert tweaked.physics_record() == dict(dataclasses.asdict(gym), iterations=7)  # --physics on top
    (on_mjx,) = cli.cells_of("sa", "cpu", None, "MultiHumanoid__SA", backend="mjx")  # MJX has no PGS
    assert on_mjx.physics_record() == dataclasses.asdict(mjx_race.tasks.TASKS["MultiHumanoid"].physics)
    with pytest.raises(SystemExit, match="--gymnasium-physics .* needs --backend c, not 'mjx'"):
        cli.cells_of("table", "cpu", None, None, backend="mjx", gymnasium=True)


@SWEEP
def test_reuse_copies_finished_cells_of_the_same_settings_only(smoke, tmp_path):
    from sweeps.runner import reuse_cell

    folder, _ = smoke
    cell = cli.cells_of("smoke", "cpu", None, None)[0]
    target = tmp_path / "table" / cell.name
    assert reuse_cell(cell, str(folder / cell.name), str(target))
    assert (target / "final.json").read_text() == (folder / cell.name / "final.json").read_text()
    assert (target / "evals.jsonl").read_text() == (folder / cell.name / "evals.jsonl").read_text()
    assert not reuse_cell(cell, str(folder / cell.name), str(target))  # there already: left alone
    assert not reuse_cell(cell, str(tmp_path / "nowhere"), str(tmp_path / "b" / cell.name))
    other = cli.cells_of("smoke", "cpu", None, None, overrides={"gamma": 0.9})[0]
    with pytest.raises(ValueError, match=r"other PPO settings: gamma=0.995 \(asked 0.9\)"):
        reuse_cell(other, str(folder / cell.name), str(tmp_path / "c" / cell.name))
    (more_seeds,) = cli.cells_of("smoke", "cpu", 3, cell.name)
    with pytest.raises(ValueError, match="ran 2 seeds, .* asks 3"):
        reuse_cell(more_seeds, str(folder / cell.name), str(tmp_path / "d" / cell.name))
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()
    with pytest.raises(SystemExit, match="--reuse 'nope': no such folder"):
        cli.main(["smoke", "--out", str(tmp_path), "--reuse", "nope", "--no-progress"])


@SWEEP
def test_each_seeds_policy_is_evaluated_in_gymnasium(smoke):
    from sweeps import gym_eval

    folder, _ = smoke
    cells = cli.cells_of("smoke", "cpu", None, None)
    rows = list(csv.DictReader((folder / "summary.csv").read_text().splitlines()))
    for cell, row in zip(cells, rows):
        result = json.loads((folder / cell.name / gym_eval.RESULT_FILE).read_text())
        assert len(result["gym_return"]) == len(result["our_return"]) == cell.seeds
        assert result["episodes"] == gym_eval.GYM_EPISODES and result["task"] == "Hopper-v5"
        # the c backend runs Gymnasium's physics and code: the same policy keeps its return there
        # (other reset states, so not to the digit; a wrong observation layout or action would not)
        assert 0.8 < result["ratio"] < 1.25, result
        assert float(row["gym_ratio"]) == pytest.approx(result["ratio"])
        assert f"({result['ratio']:.2f})" in (folder / "table.md").read_text()
        assert gym_eval.main([str(folder / cell.name)]) == [result]  # read back, not rerun


@SWEEP
def test_plan_lists_cells_in_run_order_with_what_is_done(smoke, tmp_path):
    folder, _ = smoke
    text = cli.main(["smoke", "--out", str(folder.parent), "--plan"])["plan"]
    assert text.startswith("grid smoke: 2 of 2 cells done, about 0.0 h left")
    assert "| MultiHopper__2A-Sh-Decent " in text and "| done " in text
    with pytest.raises(SystemExit, match="--report-only: no finished cell of grid 'table'"):
        cli.main(["table", "--out", str(tmp_path), "--report-only"])
    fresh = cli.main(["table", "--out", str(tmp_path), "--plan"])["plan"]
    assert "0 of 40 cells done, about ? left" in fresh
    names = [line.split("|")[1].strip() for line in fresh.splitlines()[4:]]
    assert names[:4] == [f"{t}__SA" for t in grids.PAPER_TABLE_TASKS]  # SA everywhere first
    assert names[4:8] == [f"{t}__2A-Sh-Decent" for t in grids.PAPER_TABLE_TASKS]
    assert "20,480,000" in fresh  # 10 seeds x 1,024,000 env steps x 2 racers
    report_md = (folder / "report.md").read_text()
    assert "Cells done: 2 of the grid's 2." in report_md
    assert "## Statistics" in report_md and "2A-Sh-Decent-Comp | 2A-Sh-Decent | env steps" in report_md


@pytest.mark.slow
@SWEEP
def test_race_eval_runs_each_policy_in_its_own_race(smoke):
    """`sweeps.race_eval`, which the smoke grid's report ran: deterministic, its record what the
    summary shows, and the race's own competition mode fed to the policy (the rivals' gaps)."""
    import jax.numpy as jnp

    from ppo import checkpoint
    from sweeps import race_eval

    folder, _ = smoke
    comp = folder / "MultiHopper__2A-Sh-Decent-Comp"
    result = json.loads((comp / race_eval.RESULT_FILE).read_text())
    assert result["num_racers"] == 2 and len(result["race_return"]) == len(result["alone_return"]) == 2
    with open(folder / "summary.csv") as f:
        row = next(r for r in csv.DictReader(f) if r["variant"] == "2A-Sh-Decent-Comp")
    assert float(row["race_ratio"]) == pytest.approx(result["ratio"])
    trainer, state, _ = checkpoint.load(str(comp))
    race, nonfinite = race_eval.race_returns(trainer, state)
    assert race.tolist() == result["race_return"] and not nonfinite.any()  # the same key, the same bits
    none = mjx_race.env.COMPETITION_MODES.index("none")
    blind = state.replace(env_state=state.env_state.replace(competition=jnp.full_like(state.env_state.competition, none)))
    assert not np.allclose(race_eval.race_returns(trainer, blind)[0], race)  # the gaps reach the policy
    assert race_eval.main([str(comp)]) == [result]  # read back, not rerun


@pytest.mark.slow
@SWEEP
def test_reproduce_on_another_cpu_says_so_and_judges_in_distribution(smoke, tmp_path, monkeypatch, capsys):
    """A cell rerun where XLA compiles other CPU code (here: its record made to name another CPU):
    the first line names both machines; the verdict is `consistent` within float32 tolerance and
    in distribution, `inconsistent` where the evaluations moved, and never a bare NOT."""
    from sweeps import machine, reproduce

    folder, _ = smoke
    cell = tmp_path / "MultiHopper__2A-Sh-Decent-Comp"
    shutil.copytree(folder / cell.name, cell)
    final = json.loads((cell / "final.json").read_text())
    assert final["platform"]["cpu"] == machine.cpu_model() and final["platform"]["isa"] == machine.isa()
    final["platform"].update(cpu="Another CPU", isa=["sse4_2", "avx", "avx2", "avx512f"])
    (cell / "final.json").write_text(json.dumps(final))
    [result] = reproduce.main([str(cell)])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"{cell}: trained on Another CPU (avx, avx2, avx512f), rerun on {machine.cpu_model()}")
    assert lines[1].endswith("(Welch p 1, >= 0.05)") and ": consistent: " in lines[1]
    assert result["elsewhere"]["verdict"] == "consistent" and not result["same_cpu_code"]
    assert (cell / reproduce.ELSEWHERE_FILE).exists() and not (cell / reproduce.RESULT_FILE).exists()
    every = result["updates"]
    evals = _jsonl(cell / "evals.jsonl")
    for r in evals:
        if r["update"] == every:
            r["eval_return"] += 1000.0  # far outside the rerun's spread
    (cell / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in evals))
    [moved] = reproduce.main([str(cell)])
    assert moved["elsewhere"]["verdict"] == "inconsistent" and moved["elsewhere"]["welch_p"] < 0.05


@pytest.mark.slow
@SWEEP
def test_reproduce_reruns_a_cells_beginning_and_finds_what_differs(smoke, tmp_path):
    """`sweeps.reproduce`: this code retrains a smoke cell's first evaluation interval from its
    recorded settings and matches its records bit for bit; a record changed by one ulp is found."""
    from sweeps import reproduce

    folder, _ = smoke
    cell = tmp_path / "MultiHopper__2A-Sh-Decent-Comp"
    shutil.copytree(folder / cell.name, cell)
    every = min(r["update"] for r in _jsonl(cell / "evals.jsonl"))
    [result] = reproduce.main(["--missing", str(cell)])  # not checked yet: rerun
    assert result["identical"] and result["updates"] == every and result["differs"] == {}
    assert result["trained_by"] == result["code_version"] == result["finished_by"]  # the records name it
    assert json.loads((cell / reproduce.RESULT_FILE).read_text()) == result
    assert reproduce.main(["--missing", str(cell)]) == []  # checked already: a campaign's rerun skips it
    metrics = read_metrics(cell)
    target = next(r for r in metrics if r["update"] == every and r["seed"] == 1)
    target["value_loss"] = float(np.nextafter(target["value_loss"], np.inf))
    write_metrics(cell, metrics)  # its column now float64: one value is no float32
    evals = [r for r in _jsonl(cell / "evals.jsonl") if r["update"] != every or r["seed"] != 0]
    (cell / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in evals))  # seed 0's went missing
    [changed] = reproduce.main([str(cell)])
    assert not changed["identical"]
    ulp = changed["differs"]["value_loss"]
    assert ulp["update"] == every and 0 < ulp["relative"] < 1e-15  # one float64 ulp
    assert changed["differs"]["eval_return"] == {"update": every, "relative": None}  # missing
    assert set(changed["differs"]) == {"value_loss"} | {
        k for k in _jsonl(folder / cell.name / "evals.jsonl")[0] if k.startswith("eval_")
    }
    last = max(r["update"] for r in _jsonl(folder / cell.name / "evals.jsonl"))
    assert reproduce.main([str(folder / cell.name), "--updates", str(last)])[0]["identical"]  # every chunk
    with pytest.raises(SystemExit, match=f"--updates {last + 1}: the cell has {last} updates"):
        reproduce.main([str(cell), "--updates", str(last + 1)])
    assert reproduce.main([str(tmp_path)]) == []  # not a cell: skipped


@SWEEP
def test_plan_with_reuse_counts_the_copied_cells_done_and_their_speed(smoke, tmp_path, capsys):
    """`--plan --reuse DIR`: DIR's finished cells need no training, and their measured speed
    estimates the cells left (so `ablation --reuse results/table` has an ETA before its own
    first cell finishes)."""
    folder, _ = smoke
    names = sorted(c.name for c in cli.cells_of("smoke", "cpu", None, None))
    source = tmp_path / "source"
    shutil.copytree(folder, source)
    text = cli.main(["smoke", "--out", str(tmp_path / "out"), "--reuse", str(source), "--plan"])["plan"]
    assert text.startswith("grid smoke: 2 of 2 cells done, about 0.0 h left") and "(reused)" in text
    shutil.rmtree(source / names[0])  # the same task's other cell still measures the speed
    text = cli.main(["smoke", "--out", str(tmp_path / "out"), "--reuse", str(source), "--plan"])["plan"]
    row = next(line for line in text.splitlines() if line.startswith(f"| {names[0]} "))
    assert "| to do " in row and "?" not in row and text.startswith("grid smoke: 1 of 2 cells done")
    with pytest.raises(SystemExit):  # one or the other: neither silently wins
        cli._parser().parse_args(["smoke", "--plan", "--report-only"])
    assert "not allowed with argument --plan" in capsys.readouterr().err


@SWEEP
def test_a_table_report_rewrites_the_claims_page_from_every_finished_cell(smoke, tmp_path, monkeypatch):
    folder, _ = smoke
    shutil.copytree(folder, tmp_path / "smoke")
    monkeypatch.setattr(cli, "FINDINGS_GRIDS", ("smoke", "table"))  # smoke's cells stand in for table's
    cli.main(["smoke", "--out", str(tmp_path), "--report-only", "--no-video", "--no-progress"])
    text = (tmp_path / "README.md").read_text()
    assert "Cells done: `smoke` 2 of 2, `table` 0 of 40." in text
    assert "backend `c`" in text and "Hopper euler newton 100/50" in text  # the c default, recorded
    # a cell of other settings in a grid the page reads is an error, never a silent mix
    other = cli.cells_of("smoke", "cpu", None, None, overrides={"gamma": 0.9})[0]
    with pytest.raises(ValueError, match="other PPO settings: gamma"):
        cli.finished_final(other, str(tmp_path / "smoke" / other.name))
    with pytest.raises(SystemExit, match=r"python -m sweep smoke: .* other PPO settings: gamma=0.995 \(asked 0.9\)"):
        cli.main(
            ["smoke", "--out", str(tmp_path), "--set", "gamma=0.9", "--report-only", "--no-video", "--no-progress"]
        )  # one line naming what differs, not a traceback


def test_code_version_is_dirty_for_code_changes_not_for_results(tmp_path):
    """A running sweep rewrites results/: that is not a change of the code a cell runs."""
    import subprocess

    from sweeps import runner

    repo = tmp_path / "repo"
    (repo / "sweeps").mkdir(parents=True)
    (repo / "results").mkdir()
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    (repo / "sweeps" / "runner.py").write_text("code\n")
    (repo / "results" / "evals.jsonl").write_text("{}\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "c")
    version = lambda: runner.code_version.__wrapped__(str(repo / "sweeps"))  # noqa: E731
    assert not version().endswith("+dirty")
    (repo / "results" / "evals.jsonl").write_text("{}\n{}\n")
    assert not version().endswith("+dirty")
    (repo / "sweeps" / "runner.py").write_text("changed\n")
    assert version().endswith("+dirty")


def test_plan_fits_each_tasks_cost_as_a_fixed_part_and_one_per_racer(tmp_path):
    from sweeps import plan

    def cell(folder, task, racers, seconds_per_step, pause_at=None, evals=5, **final):  # per env step and seed
        """A finished cell of 10 seeds evaluated every 1000 env steps; the process paused an hour
        in the interval ending at update `pause_at`, and compiled 60 s before its first."""
        folder.mkdir(parents=True)
        wall = np.cumsum([60.0] + [10 * 1000 * seconds_per_step + 3600.0 * (u == pause_at) for u in range(2, evals + 1)])
        lines = [
            json.dumps(dict(update=u, seed=s, env_steps=1000 * u, wall_s=w))
            for u, w in zip(range(1, evals + 1), wall)
            for s in range(10)
        ]
        (folder / "evals.jsonl").write_text("\n".join(lines) + "\n")
        final = dict(task=task, num_racers=racers, seeds=10, **final)
        (folder / "final.json").write_text(json.dumps(final))
        return final, str(folder)

    finished = [cell(tmp_path / "a" / f"{n}", "MultiAnt", n, 2e-4 + 3e-4 * n, pause_at=n + 1) for n in (1, 2, 3)]
    finished += [cell(tmp_path / "h" / f"{i}", "MultiHopper", 1, c) for i, c in enumerate((4e-5, 6e-5))]
    finished += [cell(tmp_path / "w" / f"{n}", "MultiWalker2d", n, c) for n, c in ((1, 2e-4), (3, 1e-4))]
    short = [
        cell(tmp_path / "short", "MultiSwimmer", 1, 1e-4, evals=3, steps_per_second=2e4),
        cell(tmp_path / "shorter", "MultiHumanoid", 1, 1e-4, evals=2),
    ]  # no training speed either
    costs = plan.step_costs(finished + short)  # Walker2d: slowed at N = 1
    assert costs["MultiAnt"] == pytest.approx((2e-4, 3e-4))  # neither the pause nor the compile
    assert costs["MultiHopper"] == pytest.approx((0.0, 5e-5))  # one N: all of it per racer
    a, b = costs["MultiWalker2d"]  # a falling cost has no negative part per racer
    assert b == 0.0 and a == pytest.approx(1.5e-4)
    assert costs["MultiSwimmer"] == (0.0, 5e-5)  # too few intervals: its training speed instead
    assert "MultiHumanoid" not in costs
    cells = cli.cells_of("table", "cpu", 10, "MultiAnt__*")
    out = tmp_path / "out"
    rows, _, hours = plan.plan_rows(cells, str(out), None)
    assert hours is None and {row[3] for row in rows} == {"?"}  # no finished Ant cell to measure
    for n, name in ((1, "MultiAnt__SA"), (3, "MultiAnt__3A-Sh-Decent")):
        cell(out / name, "MultiAnt", n, 2e-4 + 3e-4 * n)
    rows, done, hours = plan.plan_rows(cells, str(out), None)
    eta = {row[0]: row[3] for row in rows}
    steps = 10 * CPU_1M.total_env_steps
    assert done == 2 and eta["MultiAnt__SA"] == "0.00 h"
    assert eta["MultiAnt__5A-Sh-Decent"] == f"{steps * (2e-4 + 5 * 3e-4) / 3600:.2f} h"
    done = ("MultiAnt__SA", "MultiAnt__3A-Sh-Decent")
    left = sum(steps * (2e-4 + c.variant.num_racers * 3e-4) for c in cells if c.name not in done)
    assert hours == pytest.approx(left / 3600)


def test_curves_keep_a_variants_colour_on_every_plot_and_style_its_competition():
    bases = {dataclasses.replace(parse(v), competition="none").name for g in grids.GRIDS.values() for v in g.variants}
    assert bases <= set(report.BASE_COLOURS)  # every grid's variants: the same colour on every plot
    assert len(set(report.BASE_COLOURS.values())) == len(report.BASE_COLOURS)
    decent, comp, noi = (report.line_style(v, {}) for v in ("3A-Sh-Decent", "3A-Sh-Decent-Comp", "3A-Sh-Decent-Noi"))
    assert decent["color"] == comp["color"] == noi["color"] != report.line_style("SA", {})["color"]
    assert len({decent["linestyle"], comp["linestyle"], noi["linestyle"]}) == 3
    others = {}
    assert report.line_style("7A-Sp-Cent-Comp", others)["color"] == report.OTHER_COLOURS[0]
    assert report.line_style("7A-Sp-Cent", others)["color"] == report.OTHER_COLOURS[0]
    assert report.line_style("6A-Sh-Decent", others)["color"] == report.OTHER_COLOURS[1]


def test_a_cells_final_record_takes_each_evaluation_that_applies_to_it(monkeypatch):
    """`cli.with_policy_evals`: Gymnasium's, the race's (N > 1) and each racer's policy alone
    (separate policies); one that does not apply (None) leaves its fields out."""
    from sweeps import gym_eval, racer_eval

    gym = {"gym_return_mean": 10.0, "gym_return_std": 1.0, "ratio": 0.5}
    each = {"racer_return_mean": [3.0, 5.0], "mean_over_racers": 4.0, "mean_over_racers_std": 0.5}
    monkeypatch.setattr(gym_eval, "evaluate_cell", lambda folder: gym)
    monkeypatch.setattr(race_eval, "evaluate_cell", lambda folder: None)
    monkeypatch.setattr(racer_eval, "evaluate_cell", lambda folder: each)
    committed = os.path.join(os.path.dirname(__file__), "..", "results", "quick", "MultiHopper__2A-Sh-Decent-Comp")
    with open(os.path.join(committed, "final.json")) as f:
        final = json.load(f)
    assert cli.with_policy_evals(final, "cell").as_record() == final | {
        "gym_return_mean": 10.0,
        "gym_return_std": 1.0,
        "gym_ratio": 0.5,
        "racers_alone_return": [3.0, 5.0],
        "racers_alone_mean": 4.0,
        "racers_alone_std": 0.5,
    }
    monkeypatch.setattr(racer_eval, "evaluate_cell", lambda folder: None)
    assert "racers_alone_mean" not in cli.with_policy_evals(final, "cell").as_record()


def test_each_cells_policies_are_evaluated_right_after_it_trains(tmp_path, monkeypatch):
    """While its checkpoint is surely there: a later session's fresh machine has none to read."""
    log = []
    monkeypatch.setattr(cli, "run_cell", lambda cell, folder, *a: log.append(("train", cell.name)) or {})
    monkeypatch.setattr(
        cli, "with_policy_evals", lambda final, folder: log.append(("evaluate", os.path.basename(folder))) or final
    )
    monkeypatch.setattr(cli, "_report", lambda args, out, finals: {"finals": finals})
    cli.main(["smoke", "--out", str(tmp_path), "--no-progress"])
    names = [c.name for c in cli.cells_of("smoke", "cpu", None, None)]
    assert log == [(step, name) for name in names for step in ("train", "evaluate")]
