"""The `long` grid's page (`sweeps.longrun`) on synthetic cells whose answers are known."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from ppo import checkpoint
from sweeps import cli, conclusion, gym_eval, longrun, stats
from sweeps.records import GYM_EPISODES, gym_file

import synthetic

UPDATES, CUT = 20, 10  # the cut at update 10 of 20 (10,000 env steps of synthetic cells)
Z = np.linspace(-1.5, 1.5, 10)
pytestmark = pytest.mark.usefixtures("few_resamples")


@pytest.fixture()
def grids(tmp_path, monkeypatch):
    """Walker2d's Comp rises as (u / 20)^2 to twice Decent's flat return, so that it trails Decent
    at the cut and beats it at the end; Noi and Decent flat and equal; the table's Comp 10 % below
    its Decent."""
    monkeypatch.setattr(longrun, "CUT_STEPS", CUT * synthetic.STEPS_PER_UPDATE)
    long_root, table_root = tmp_path / "long", tmp_path / "table"
    specs = [
        ("3A-Sh-Decent", 1000 + 20 * Z, 0.0),
        ("3A-Sh-Decent-Comp", 2000 + 20 * Z, 2.0),
        ("3A-Sh-Decent-Noi", 1000 + 20 * Z, 0.0),
    ]
    finals = [synthetic.write_cell(long_root, "MultiWalker2d", v, 3, f, updates=UPDATES, slope=s)[1] for v, f, s in specs]
    for variant, mean in (("3A-Sh-Decent", 1000), ("3A-Sh-Decent-Comp", 900)):
        synthetic.write_cell(table_root, "MultiWalker2d", variant, 3, mean + 20 * Z, updates=CUT, slope=0.0)
        (table_root / f"MultiWalker2d__{variant}" / "final.json").write_text("{}")  # finished
    return long_root, table_root, finals


def test_the_primary_endpoint_of_a_run_cut_short_reads_its_evaluations_up_to_the_cut(grids):
    long_root, _, _ = grids
    comp = str(long_root / "MultiWalker2d__3A-Sh-Decent-Comp")
    # 10 evaluations up to the cut: the last tenth is the one at update 10, a quarter of the end's
    np.testing.assert_allclose(stats.primary_returns(comp, until=10_000), (2000 + 20 * Z) * 0.25)
    np.testing.assert_allclose(stats.primary_returns(comp), (2000 + 20 * Z) * (0.95**2 + 1) / 2)  # updates 19, 20
    with pytest.raises(ValueError, match="no evaluation at or before 999 env steps"):
        stats.primary_returns(comp, until=999)


def test_a_claim_is_tested_at_the_cut_and_at_the_end_beside_the_tables_effect(grids):
    long_root, table_root, finals = grids
    folders = {(f.task, f.variant): f.folder for f in finals}
    found = {(t.claim.treatment, t.claim.control, t.env_steps): t for t in longrun.long_tests(folders, str(table_root), 20_000)}
    # Comp vs Decent, Comp vs Noi, Noi vs Decent on Walker2d; Hopper's claim has no Hopper cells
    assert len(found) == 6
    cut, end = found["3A-Sh-Decent-Comp", "3A-Sh-Decent", 10_000], found["3A-Sh-Decent-Comp", "3A-Sh-Decent", 20_000]
    assert cut.comparison["relative"] == pytest.approx(-0.5) and cut.verdict == "not supported"
    assert end.comparison["relative"] == pytest.approx((0.95**2 + 1) - 1) and end.verdict == "supported"
    assert cut.table_relative == pytest.approx(-0.1) and end.table_relative is None
    assert found["3A-Sh-Decent-Comp", "3A-Sh-Decent-Noi", 10_000].table_relative is None  # the table's Noi never ran
    # Holm over each budget's three two-sided tests: the smallest p times three
    ps = {k: t.comparison["p_value"] for k, t in found.items() if k[2] == 20_000}
    assert min(t.p_holm for k, t in found.items() if k[2] == 20_000) == pytest.approx(3 * min(ps.values()))


def test_the_page_has_both_budgets_the_trends_and_a_plot_per_task(grids):
    long_root, table_root, finals = grids
    path = longrun.write_long(str(long_root), str(table_root), finals, 12)
    text = open(path).read()
    assert (
        "3 of the grid's 12 cells have run (Walker2d). The main claim (3A-Sh-Decent-Comp beats 3A-Sh-Decent on "
        "Ant, Walker2d, HalfCheetah, where the paper sees a gain) is tested here once a task's two cells have run: "
        "on Walker2d."
    ) in text
    comp_only = [f for f in finals if f.variant != "3A-Sh-Decent"]
    assert longrun.status_sentence(comp_only, 12).endswith("two cells have run: on none of them yet.")
    failed = [dataclasses.replace(finals[0], finite=False), *finals[1:]]  # Decent produced NaN
    assert longrun.status_sentence(failed, 12).startswith("3 of the grid's 12 cells have run (Walker2d), 1 of them with NaN")
    assert longrun.status_sentence(failed, 12).endswith("on none of them yet.")
    rows = [line for line in text.splitlines() if line.startswith("| ") and "Walker2d" in line]
    tests, trends = rows[:6], rows[6:9]  # then the Gymnasium section's
    assert [r.split("|")[4].strip() for r in tests] == ["10,000"] * 3 + ["20,000"] * 3
    assert "-10.0 %" in tests[0] and "**not supported**" in tests[0] and "**supported**" in tests[3]
    rising = {r.split("|")[2].strip(): r.split("|")[-2].strip() for r in trends}
    assert rising == {"3A-Sh-Decent": "no", "3A-Sh-Decent-Comp": "yes", "3A-Sh-Decent-Noi": "no"}
    assert (
        "![long_MultiWalker2d.png](long_MultiWalker2d.png)" in text and (long_root / "long_MultiWalker2d.png").stat().st_size > 0
    )


def _gym_eval(folder: Path, update: int, ours: float, gyms: list[float], integrator: str | None = None) -> None:
    """A Gymnasium evaluation of the cell's final policies, as `sweeps.gym_eval` caches it; our
    final evaluation's seeds spread about `ours`. Under Gymnasium's own integrator the file has no
    `integrator` key, as those written before the option."""
    own = list(ours + 10 * Z)
    mean = float(np.mean(gyms))
    result = dict(update=update, episodes=GYM_EPISODES, our_return=own, our_return_mean=ours, gym_return=gyms)
    result.update(gym_return_mean=mean, ratio=mean / ours, ratio_per_seed=[g / o for g, o in zip(gyms, own)])
    if integrator is not None:
        result["integrator"] = integrator
    (folder / gym_file(integrator)).write_text(json.dumps(result))


def test_the_page_says_what_share_of_their_return_the_policies_keep_in_gymnasium(grids):
    long_root, table_root, finals = grids
    _gym_eval(long_root / "MultiWalker2d__3A-Sh-Decent", UPDATES, 1000.0, [1000.0] * 7 + [500.0] * 3)
    _gym_eval(table_root / "MultiWalker2d__3A-Sh-Decent", CUT, 1000.0, [990.0] * 10)
    _gym_eval(long_root / "MultiWalker2d__3A-Sh-Decent-Comp", UPDATES - 1, 2000.0, [2000.0] * 10)  # stale: ignored
    _gym_eval(long_root / "MultiWalker2d__3A-Sh-Decent", UPDATES, 1000.0, [1010.0] * 10, integrator="euler")
    text = open(longrun.write_long(str(long_root), str(table_root), finals, 12)).read()
    section = text.split("## In Gymnasium's own env")[1].split("##")[0]
    rows = {r.split("|")[2].strip(): [c.strip() for c in r.split("|")[3:-1]] for r in section.splitlines() if "Walker2d" in r}
    assert rows["3A-Sh-Decent"] == ["1000 -> 850", "0.85 (7 of 10)", "0.99 (10 of 10)", "euler / rk4", "1.01 (10 of 10)"]
    assert rows["3A-Sh-Decent-Comp"] == ["-", "-", "-", "euler / rk4", "-"]  # no fresh evaluation, no table cell's
    assert "No pair of the grid's cells is evaluated in Gymnasium yet." in section
    legacy = dataclasses.replace(finals[2], physics=None)  # a record that predates its physics options
    row = longrun.transfer_markdown([legacy], str(table_root)).splitlines()[-1]
    assert [c.strip() for c in row.split("|")[-3:-1]] == ["? / rk4", "?"]


def test_the_page_compares_each_pair_in_gymnasium_beside_ours(grids):
    long_root, table_root, finals = grids
    _gym_eval(long_root / "MultiWalker2d__3A-Sh-Decent", UPDATES, 1000.0, [1000.0] * 5 + [500.0] * 5)
    _gym_eval(long_root / "MultiWalker2d__3A-Sh-Decent-Comp", UPDATES, 2000.0, list(800.0 + 20 * Z))
    text = open(longrun.write_long(str(long_root), str(table_root), finals, 12)).read()
    section = text.split("## In Gymnasium's own env")[1].split("##")[0]
    (row,) = [r for r in section.splitlines() if "3A-Sh-Decent-Comp vs 3A-Sh-Decent" in r]
    ours, theirs = (c.strip() for c in row.split("|")[3:5])
    assert ours.startswith("+1000 (+100.0 %)")  # the same final policies in our final evaluation
    assert theirs.startswith("+50 (+6.7 %)")  # 800 against 750


def test_the_results_page_says_what_the_long_cells_conclude_once_a_pair_has_run(grids):
    long_root, table_root, finals = grids
    root = long_root.parent
    assert conclusion._long(str(root)) == (
        "Whether the gap closes with a 5x longer run is open until the `long` grid has run (0 of its 12 cells)."
    )
    for f in finals:
        (Path(f.folder) / "final.json").write_text(json.dumps(f.as_record()))
    assert conclusion._long(str(root)) == (
        "At 20,000 env steps (`results/long/long.md`, 3 of its 12 cells run), 3A-Sh-Decent-Comp against "
        "3A-Sh-Decent on the primary endpoint: Walker2d +90.2 % (**supported**). The pairs on Ant, "
        "HalfCheetah have not run yet."
    )


def test_the_results_page_gives_hoppers_pair_and_says_the_claimed_gains_are_open(tmp_path, monkeypatch):
    """Hopper's claim is no gain: its pair is reported, and the question of the gap stays open."""
    monkeypatch.setattr(longrun, "CUT_STEPS", CUT * synthetic.STEPS_PER_UPDATE)
    long_root = tmp_path / "long"
    for variant in ("3A-Sh-Decent", "3A-Sh-Decent-Comp"):
        _, final = synthetic.write_cell(long_root, "MultiHopper", variant, 3, 1000 + 20 * Z, updates=UPDATES, slope=0.0)
        (Path(final.folder) / "final.json").write_text(json.dumps(final.as_record()))
    text = conclusion._long(str(tmp_path))
    assert text.startswith(
        "At 20,000 env steps (`results/long/long.md`, 2 of its 12 cells run), 3A-Sh-Decent-Comp against "
        "3A-Sh-Decent on the primary endpoint: Hopper +0.0 % (**"
    )
    assert ", the paper's claim of no gain there)." in text
    assert text.endswith(
        "Whether the gap closes where the paper claims a gain with a 5x longer run is open until the `long` "
        "grid has run."  # the count is said once, in the sentence before
    )


def test_the_long_report_evaluates_in_gymnasium_under_the_trained_integrator_where_it_differs(tmp_path, monkeypatch, capsys):
    calls = []

    def evaluate_cell(folder, integrator=None):
        calls.append((Path(folder).name, integrator))
        if "Noi" in folder:
            raise checkpoint.NoCheckpoint(f"{folder}: no checkpoint")

    monkeypatch.setattr(gym_eval, "evaluate_cell", evaluate_cell)
    walker = [
        synthetic.write_cell(tmp_path, "MultiWalker2d", v, 3, Z, updates=2)[1] for v in ("3A-Sh-Decent", "3A-Sh-Decent-Noi")
    ]
    ant = synthetic.write_cell(tmp_path, "MultiAnt", "3A-Sh-Decent", 3, Z, updates=2)[1]
    rk4_ant = dataclasses.replace(ant, physics={**ant.physics, "integrator": "rk4"})  # Gymnasium's own: nothing to run
    broken = dataclasses.replace(walker[0], finite=False)
    cli._under_trained_integrator([*walker, rk4_ant, broken])
    assert calls == [("MultiWalker2d__3A-Sh-Decent", "euler"), ("MultiWalker2d__3A-Sh-Decent-Noi", "euler")]
    assert "no up-to-date gym_eval_euler.json and no checkpoint" in capsys.readouterr().err  # left out, not raised
