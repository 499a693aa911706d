"""results/README.md's verdicts on synthetic records whose answers are known."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from ppo.config import CPU_1M
from sweeps import claims, findings, grids, stats
from sweeps.records import CellResult

import synthetic

SEEDS, UPDATES = 10, 4
pytestmark = pytest.mark.usefixtures("few_resamples", "few_permutations")


def _cell(root, task, variant, racers, finals, slope=1.0):
    """A finished cell whose seed s evaluates to finals[s] * (update / UPDATES) ** slope."""
    return synthetic.write_cell(root, task, variant, racers, finals, updates=UPDATES, slope=slope)


def _table(cells) -> list[CellResult]:
    """The cells as the page's table reads them (`cli._findings`: the `table` grid's)."""
    return list(cells.values())


@pytest.fixture()
def cells(tmp_path):
    z = np.random.default_rng(0).normal(size=SEEDS)
    z = (z - z.mean()) / z.std()  # the seeds' spread, exactly mean 0 and std 1
    draw = lambda mean, sd=20.0: mean + sd * z  # noqa: E731  (equal means: a difference of 0)
    specs = [
        ("MultiAnt", "3A-Sh-Decent-Comp", 3, draw(1500)),
        ("MultiAnt", "3A-Sh-Decent", 3, draw(1000)),
        ("MultiWalker2d", "3A-Sh-Decent-Comp", 3, draw(900)),
        ("MultiWalker2d", "3A-Sh-Decent", 3, draw(1000)),
        ("MultiHopper", "3A-Sh-Decent-Comp", 3, draw(1000)),
        ("MultiHopper", "3A-Sh-Decent", 3, draw(1000)),
        ("MultiHalfCheetah", "3A-Sh-Decent-Comp", 3, draw(1000, 400)),
        ("MultiHalfCheetah", "3A-Sh-Decent", 3, draw(1000, 400)),
    ]
    return dict(_cell(tmp_path, *spec) for spec in specs)


@pytest.mark.slow
def test_each_claim_gets_the_verdict_its_numbers_give(cells):
    found = {(t.claim.text[:20], t.env_steps.task): t for t in findings.tests(cells)}
    first, hopper = findings.CLAIMS[0].text[:20], findings.CLAIMS[1].text[:20]
    assert found[first, "MultiAnt"].verdict == "supported"  # +50 %, 10 seeds of sd 20
    assert found[first, "MultiWalker2d"].verdict == "not supported"  # significantly worse
    # equal means, sd 400: neither better nor below 1.073 x the control (the paper's +7.3 %)
    assert found[first, "MultiHalfCheetah"].verdict == "inconclusive"
    # equal means, sd 20: not better, and below 1.073 x the control, the smallest gain the paper reports
    assert found[hopper, "MultiHopper"].verdict == "supported"
    assert len(found) == 4  # the other claims' cells have not run
    ant = found[first, "MultiAnt"]
    assert ant.env_steps.p_holm >= ant.env_steps.p_value  # corrected over the file
    assert ant.robot_samples is None  # both 3 racers: equal robot samples is the same comparison


def test_the_papers_effect_comes_from_its_table():
    comp = findings.CLAIMS[0]
    assert findings.paper_effect(comp, "MultiWalker2d") == pytest.approx(7094 / 5902 - 1)
    ablation = next(c for c in findings.CLAIMS if c.control == "3A-Sp-Decent-Comp")
    assert findings.paper_effect(ablation, "MultiAnt") is None  # a figure only, no number


@pytest.mark.slow
def test_the_findings_page_shows_verdicts_settings_and_what_is_missing(cells, tmp_path):
    table = _table(cells)
    key = "MultiAnt", "3A-Sh-Decent-Comp"
    cells[key] = dataclasses.replace(
        cells[key], race_return_mean=1400.0, race_return_std=30.0, race_ratio=1400 / 1500
    )  # `sweeps.race_eval`'s
    path = findings.write_findings(str(tmp_path), cells, {"table": (8, 40), "ablation": (0, 20)}, table)
    text = open(path).read()
    assert "`table` 8 of 40, `ablation` 0 of 20" in text
    assert "2 supported, 1 not supported, 1 inconclusive, of 4 tests" in text
    short = text.split("## In short")[1].split("## What ran")[0]
    assert (
        f"- {findings.CLAIMS[0].text}: Ant **supported** (robust, +50.0 %), Walker2d **not supported** (robust, "
        "-10.0 %), HalfCheetah **inconclusive** (robust, +0.0 %)."
    ) in short  # the same racers: no robot-sample part
    # Hopper's margin is ruled out against the margin as a fixed number, not with the paper's spread (d)
    assert "Hopper **supported** (fragile, +0.0 %)" in short
    conclusion, mechanism, long, holds = short.strip().splitlines()[:4]
    assert conclusion == (
        "- **What this concludes, at 4,000 env steps per run** (the `cpu` preset; the paper compares after 30M-50M, "
        "converged): the tests do not settle whether competition improves a shared policy here. The 3 tests of Comp "
        "against Decent with 2 to 5 racers on Ant, Walker2d, HalfCheetah: 1 supported (1 robust), 1 not supported "
        "(1 robust), 1 inconclusive. Of the 1 not supported, 1 finds Comp worse by Welch's test."
    )
    assert mechanism == f"  - No mechanism cell has run yet (0 of {len(grids.GRIDS['mechanism'].cells)})."
    assert long == "  - Whether the gap closes with a 5x longer run is open until the `long` grid has run (0 of its 12 cells)."
    assert holds.startswith("- **What holds under every alternative** (3 of 4 verdicts are robust, 1 fragile")
    assert "supported (3A-Sh-Decent-Comp vs 3A-Sh-Decent on Ant)" in holds  # not Hopper's: fragile
    assert "| Hopper      | 3A-Sh-Decent-Comp vs 3A-Sh-Decent | supported (1; 9.6e-07)" in text  # the sensitivity table
    # 1.32 x 21 of 1000 (Ant, Walker2d, Hopper) to x 422 of 1000 (HalfCheetah); the paper's gains (+7.3 %,
    # +20.2 %, +7.3 %; Hopper's is a margin, not its own) are below what the seeds detect on HalfCheetah only
    assert (
        "a difference of 2.8 to 55.9 % of the control on the 3 tests where the paper's table gives a gain the "
        "claim states (2.8 to 55.9 % over all 4 tests); the paper's own gain is smaller than that on 1 of them"
    ) in short
    assert "euler newton 100/50" in text and "1,024,000 env steps" in text and "; 1 code version, 0 cells resumed" in text
    assert [(r["code_versions"], r["dirty"], r["reproduce"]) for r in _read_provenance(tmp_path)] == [("abc123", "False", "")] * 8
    assert "2A-Sh-Decent-Comp vs 2A-Sh-Decent on Ant, Walker2d, HalfCheetah" in text  # still to run
    assert "| Ant " in text and "paper (30M env steps, Walker2d 50M)" in text  # the table beside the paper's
    # the fixture's cells all run CPU_1M itself: no task's departure from it; the preset's from the paper's
    assert "Adam 0.0003 annealed; 10 seeds per cell" in text
    assert "departs from the paper's (`ppo.config.PAPER`" in text and "num_minibatches 1 to 32" in text
    assert "learning_rate 0.0005 to 0.0003" in text and "total_env_steps 30,000,000 to 1,024,000" in text
    _assert_one_cell_ran_in_its_race(text.split("## Alone and in the race")[1].split("##")[0])
    assert "{" not in text  # every note's fields filled in


def _assert_one_cell_ran_in_its_race(race: str) -> None:
    """The page's race section when only Ant 3A-Sh-Decent-Comp ran in its race (1400 ± 30, alone 1500 ± 20)."""
    rows = [line for line in race.splitlines() if line.startswith("| ") and "variant" not in line]
    assert len(rows) == 1 and "3A-Sh-Decent-Comp" in rows[0] and "1500 ± 20" in rows[0]
    assert "1400 ± 30" in rows[0] and rows[0].endswith(" 0.93 |")  # only the cell that ran in its race
    assert findings.EACH_POLICY_NOTE in race and "No cell of one policy per racer has finished yet." in race
    assert "No cell without competition has run in its race yet." in race  # no Decent cell ran in its race


@pytest.mark.slow
def test_the_budget_section_says_which_cells_still_rose(cells, tmp_path):
    (tmp_path / "flat").mkdir()
    cells.update(
        [_cell(tmp_path / "flat", "MultiHopper", "3A-Sh-Decent", 3, 1000.0 + np.arange(SEEDS), slope=0.0)]
    )  # a cell that had levelled off: every seed flat
    text = findings.findings_markdown(cells, {"table": (8, 40)}, _table(cells), str(tmp_path))
    budget = text.split("## What the paper's budget would add")[1]
    assert "7 of 8 finished cells (each task and variant once over both grids) were still rising" in budget
    assert "Holm-corrected over the cells" in budget
    assert "by task: Ant 2 of 2, Walker2d 2 of 2, HalfCheetah 2 of 2, Hopper 1 of 2; not shown" in budget
    assert "not shown to rise: Hopper 3A-Sh-Decent (+0.0 %). So the verdicts on the cells still rising" in budget
    # Ant's supported, Walker2d's not supported (both cells rising), Hopper's supported (its Comp rising)
    assert (
        "Verdicts other than inconclusive with a cell still rising: Ant 3A-Sh-Decent-Comp vs 3A-Sh-Decent "
        "(supported); Walker2d 3A-Sh-Decent-Comp vs 3A-Sh-Decent (not supported); Hopper"
    ) in budget
    assert "most cells were not shown" not in budget  # Hopper's 1 of 2 is not most
    short = text.split("## In short")[1].split("## What ran")[0]
    assert (
        "- 7 of 8 finished cells were still rising when they ended (by task: Ant 2 of 2, Walker2d 2 of 2, "
        "HalfCheetah 2 of 2, Hopper 1 of 2): the verdicts on them are about early learning"
    ) in short
    flat = dict(cells)
    flat.update([_cell(tmp_path / "flat", "MultiHopper", "3A-Sh-Decent-Comp", 3, 1000.0 + np.arange(SEEDS), slope=0.0)])
    levelled = findings.findings_markdown(flat, {"table": (8, 40)}, _table(flat), str(tmp_path))
    assert "On Hopper most cells were not shown to be still rising" in levelled
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in budget.splitlines() if line.startswith("| ")}
    assert [c.strip() for c in rows["Hopper", "3A-Sh-Decent"].split("|")][-4:-1] == ["0 of 10", "-", "-"]
    ant = [c.strip() for c in rows["Ant", "3A-Sh-Decent-Comp"].split("|")]
    assert ant[3:8] == ["4-4", "1125", "1500", "+33.3 %", "10 of 10"]  # linear: 3/4 of the final, then all
    raw = {(t.removeprefix("Multi"), v): stats.trend(c.folder).p_value for (t, v), c in cells.items()}
    moved = sorted((p, key) for key, p in raw.items() if not np.isnan(p))
    running = 0.0
    for k, (p, key) in enumerate(moved):  # Holm by hand over the 7 cells that moved
        running = min(1.0, max(running, (len(moved) - k) * p))
        assert [c.strip() for c in rows[key].split("|")][-2] == f"{running:.3g}"  # 0.0499 is not 0.05


def _write_rerun(folder: str, name: str, identical: bool, differs: dict, **more) -> None:
    """A `sweeps.reproduce` record of the cell's first 20 updates, rerun by version f00d...+dirty."""
    with open(f"{folder}/{name}", "w") as f:
        json.dump(
            dict(
                code_version="f00d" * 10 + "+dirty",
                trained_by="abc123",
                finished_by="abc123",
                updates=20,
                seeds=SEEDS,
                identical=identical,
                differs=differs,
                **more,
            ),
            f,
        )


@pytest.mark.slow
def test_the_settings_say_which_cells_a_rerun_reproduced(cells, tmp_path):
    from sweeps import reproduce

    _write_rerun(cells["MultiAnt", "3A-Sh-Decent"].folder, reproduce.RESULT_FILE, True, {})
    learning = {"value_loss": {"update": 3, "relative": 2e-7}}
    _write_rerun(cells["MultiHopper", "3A-Sh-Decent"].folder, reproduce.RESULT_FILE, False, learning)
    elsewhere = dict(elsewhere=dict(first_update=1, first_update_relative=1e-5, verdict="consistent"))
    _write_rerun(cells["MultiHopper", "3A-Sh-Decent"].folder, reproduce.ELSEWHERE_FILE, False, learning, **elsewhere)
    with open(f"{cells['MultiAnt', '3A-Sh-Decent'].folder}/settings.json", "w") as f:
        json.dump(dict(code_version="beef" * 10), f)  # started by another version, resumed by two more
    evals = f"{cells['MultiAnt', '3A-Sh-Decent'].folder}/evals.jsonl"
    lines = [json.loads(line) for line in open(evals)]
    with open(evals, "w") as f:
        f.writelines(json.dumps(dict(r, code_version=("beef" if r["update"] <= 2 else "d00d") * 10)) + "\n" for r in lines)
    platform = dict(code_version="cafe" * 10 + "+dirty", devices=2, cpu="AMD EPYC")
    cells["MultiWalker2d", "3A-Sh-Decent"] = dataclasses.replace(cells["MultiWalker2d", "3A-Sh-Decent"], platform=platform)
    text = findings.findings_markdown(cells, {"table": (8, 40)}, _table(cells), str(tmp_path))
    assert (
        "Provenance of every cell (code versions, resumes, reruns): [`results/provenance.csv`](provenance.csv); "
        "4 code versions, 1 cell resumed under another version than started them, 1 started or finished with "
        "uncommitted changes (`+dirty`); 1 of 2 cells retrained for their first 20 updates (`python -m sweep "
        "reproduce`: the code that started each) matched their records bit for bit (differ: Hopper 3A-Sh-Decent: "
        "in their learning only); 1 cell rerun on other CPU code, compared in distribution: 1 consistent. "
        + findings.ROUNDING_NOTE
        + "\n"
    ) in text
    assert "Code versions" not in text and "beef" not in text and "Retrained by" not in text  # in the CSV only
    rows = {(r["task"], r["variant"]): r for r in _provenance_csv(cells, tmp_path)}
    ant = rows["MultiAnt", "3A-Sh-Decent"]
    assert ant["code_version"] == "beef" * 10 and ant["code_versions"] == f"{'beef' * 10} to {'d00d' * 10} to abc123"
    assert ant["dirty"] == "False" and ant["reproduced_by"] == "f00d" * 10 + "+dirty" and ant["reproduce"] == "matched"
    assert ant["reproduce_updates"] == "20" and ant["reproduce_elsewhere"] == ant["cpu"] == ""
    walker = rows["MultiWalker2d", "3A-Sh-Decent"]
    assert walker["code_versions"] == "cafe" * 10 + "+dirty" and walker["dirty"] == "True" and walker["cpu"] == "AMD EPYC"
    assert walker["reproduced_by"] == walker["reproduce"] == walker["reproduce_updates"] == ""  # not retrained
    hopper = rows["MultiHopper", "3A-Sh-Decent"]
    assert hopper["reproduce"] == (
        "differ from update 3, in its learning only, its rollout equal: relative differences from 2e-07 (value_loss) "
        "to 2e-07 (value_loss)"
    )
    assert hopper["reproduced_elsewhere_by"] == "f00d" * 10 + "+dirty" and hopper["reproduce_elsewhere"] == "consistent"
    others = [r for key, r in rows.items() if key not in {("MultiAnt", "3A-Sh-Decent"), ("MultiWalker2d", "3A-Sh-Decent")}]
    assert len(others) == 6 and all(r["code_version"] == r["code_versions"] == "abc123" for r in others)
    assert not any(r["dirty"] == "True" or r["reproduce"] for r in others if r is not hopper)
    assert findings._reran([]) == "no cell has been retrained to check it (`python -m sweep reproduce CELL`)."


def _provenance_csv(cells, root) -> list[dict]:
    """The rows `write_findings` writes to root/PROVENANCE_FILE, a row per cell in the page's order."""
    findings.write_findings(str(root), cells, {"table": (8, 40)}, _table(cells))
    rows = _read_provenance(root)
    assert [(r["task"], r["variant"]) for r in rows] == sorted(cells, key=lambda key: findings._task_order((key, None)))
    assert list(rows[0]) == list(findings.PROVENANCE_FIELDS) and {r["grid"] for r in rows} == {root.name}
    return rows


def _read_provenance(root) -> list[dict]:
    """root/PROVENANCE_FILE's rows, beside the page."""
    with open(root / findings.PROVENANCE_FILE, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_in_short_gives_the_difference_at_equal_robot_samples_where_the_racers_differ(cells, tmp_path):
    (tmp_path / "sa").mkdir()
    cells.update([_cell(tmp_path / "sa", "MultiAnt", "SA", 1, 1000.0 + 20 * np.linspace(-1.5, 1.5, SEEDS))])
    text = findings.findings_markdown(cells, {"table": (9, 40)}, _table(cells), str(tmp_path))
    line = next(line for line in text.split("## In short")[1].splitlines() if line.startswith("- 3 racers"))
    # equal means, the paper's +11.2 % ruled out; at SA's robot samples the 3-racer curve is a third of the way
    assert line.endswith("Ant **not supported** (robust, -0.0 %; at equal robot samples -66.7 %).")
    robot = [t.robot_samples for t in findings.tests(cells) if t.robot_samples is not None]
    assert len(robot) == 1 and robot[0].p_holm == pytest.approx(robot[0].p_value)  # a family of one: 3 racers vs 1


@pytest.mark.slow
def test_the_page_shows_the_iqm_over_tasks_and_each_grids_curves(cells, tmp_path):
    from scipy.stats import trim_mean

    from sweeps.report import X_AXES, curve_path

    sa = 1000.0 + 20.0 * np.linspace(-1.5, 1.5, SEEDS)
    cells.update([_cell(tmp_path, task, "SA", 1, sa) for task in ("MultiAnt", "MultiWalker2d")])
    for x_key in X_AXES:  # only Ant's report drew its curves
        open(curve_path(str(tmp_path), "MultiAnt", x_key), "wb").close()
    root = tmp_path.parent
    text = findings.findings_markdown(cells, {"table": (10, 40)}, _table(cells), str(root))
    across, more = text.split("## Across tasks")[1].split("##")[0].split("The IQM trims")
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in across.splitlines()
        if line.startswith("| ") and "variant" not in line
    }
    # Ant's ten near 1.5, Walker2d's near 0.9: the middle 50 % of the 20 is the top five of one, the bottom of the other
    assert rows["3A-Sh-Decent-Comp"][3] == "Ant 5 of 10, Walker2d 5 of 10"
    tables = [t for t in more.split("\n\n") if t.startswith("|")]
    means = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in tables[0].splitlines()[2:]}
    assert means["3A-Sh-Decent-Comp"].startswith("1.500 [") and means["SA"].startswith("1.000 [")  # Ant's column
    contrast = [c.strip() for c in tables[1].splitlines()[2].split("|")[1:-1]]
    # Comp 1.5 and 0.9 of SA against Decent's 1.0: +0.2 on average; every seed better on Ant, none on Walker2d
    assert contrast[:2] == ["3A-Sh-Decent-Comp vs 3A-Sh-Decent", "Ant, Walker2d"]
    assert contrast[2].startswith("0.200 [") and contrast[4].startswith("0.500 [")
    comp = np.concatenate(
        [stats.seed_returns(cells[t, "3A-Sh-Decent-Comp"].folder) / np.mean(sa) for t in ("MultiAnt", "MultiWalker2d")]
    )
    assert rows["3A-Sh-Decent-Comp"][0] == f"{trim_mean(comp, 0.25):.3f}"  # about (1.5 + 0.9) / 2
    assert rows["3A-Sh-Decent-Comp"][2] == "Ant, Walker2d" and rows["SA"][2] == "Ant, Walker2d"
    low, high = map(float, rows["3A-Sh-Decent-Comp"][1].strip("[]").split(","))
    assert low < float(rows["3A-Sh-Decent-Comp"][0]) < high
    assert set(rows) == {"SA", "3A-Sh-Decent-Comp", "3A-Sh-Decent"}  # HalfCheetah and Hopper have no SA
    curves = text.split("## Learning curves")[1].split("\n## ")[0]
    grid = tmp_path.name
    assert f"| Ant (`{grid}`) " in curves and "Walker2d (" not in curves  # no PNGs drawn for it
    assert f"({grid}/curves_MultiAnt_env_steps.png)" in curves and f"({grid}/curves_MultiAnt_robot_samples.png)" in curves


@pytest.mark.slow
def test_the_page_plots_each_tasks_return_against_the_racer_count_beside_the_papers(cells, tmp_path):
    from PIL import Image

    from sweeps import report

    spread = 20.0 * np.linspace(-1.5, 1.5, SEEDS)
    cells.update(
        [
            _cell(tmp_path, "MultiAnt", "SA", 1, 800.0 + spread),
            _cell(tmp_path, "MultiAnt", "3A-Sh-Decent-Noi", 3, 1200.0 + spread),
        ]
    )
    by_task = findings.racers_by_task(cells)
    assert list(by_task) == ["MultiAnt", "MultiWalker2d", "MultiHalfCheetah", "MultiHopper"]  # the table's order
    ant = by_task["MultiAnt"]
    assert report.racer_points(ant, "Sh-Decent") == [
        (1, pytest.approx(800.0), pytest.approx(np.std(spread))),
        (3, pytest.approx(1000.0), pytest.approx(20.0)),
    ]
    assert [n for n, _, _ in report.racer_points(ant, "Sh-Decent-Comp")] == [1, 3]  # Noi is neither line
    # the paper's table (sweeps/paper_table.csv): SA, then Sh-Decent-Comp at N = 2 to 5
    assert report.paper_racer_points("MultiAnt", "Sh-Decent-Comp") == [
        (1, 4993, 326),
        (2, 5926, 456),
        (3, 5960, 207),
        (4, 6056, 382),
        (5, 6140, 302),
    ]
    root = tmp_path / "results"
    root.mkdir()
    findings.write_findings(str(root), cells, {"table": (10, 40)}, _table(cells))
    with Image.open(root / report.RACERS_FILE) as image:
        width, height = report.PANEL_SIZE  # inches, at the 100 dpi it is saved at: four panels
        assert image.size == (round(4 * width * 100), round(height * 100)) and np.asarray(image.convert("L")).std() > 1.0
    text = (root / findings.FINDINGS_FILE).read_text()
    assert "![racers.png](racers.png)" in text
    # Ant's Comp +500, Walker2d's -100, HalfCheetah's a tie (left out); Hopper is not the claim's
    assert findings.competition_signs(cells) == pytest.approx([500.0, -100.0, 0.0], abs=1e-6)
    assert "below Decent's on 1 of 2 (task, N) pairs" in text and "p = 1." in text


@pytest.mark.slow
def test_the_papers_effect_ruled_out_makes_a_claim_not_supported_though_not_significantly_worse(cells, tmp_path):
    z = np.linspace(-1.5, 1.5, SEEDS)
    (tmp_path / "hc").mkdir()
    for variant in ("3A-Sh-Decent-Comp", "3A-Sh-Decent"):  # HalfCheetah: equal means, now sd 20
        cells.update([_cell(tmp_path / "hc", "MultiHalfCheetah", variant, 3, 1000.0 + 20 * z)])
    test = next(t for t in findings.tests(cells) if t.env_steps.task == "MultiHalfCheetah")
    assert test.env_steps.p_holm > 0.05 and test.p_ruled_out < 0.05
    assert test.verdict == "not supported"
    assert claims.ruled_out_p(np.ones(3), -np.ones(3), 0.1) is None  # no relative effect below 0


@pytest.mark.slow
def test_the_papers_effect_is_ruled_out_by_a_one_sided_welch_test_corrected_over_the_file(cells):
    from scipy.stats import t as student

    rng = np.random.default_rng(1)
    treat, ctrl, effect = rng.normal(1000, 30, SEEDS), rng.normal(1000, 50, SEEDS), 0.073
    vt, vc = treat.var(ddof=1) / SEEDS, (1 + effect) ** 2 * ctrl.var(ddof=1) / SEEDS
    t = (treat.mean() - (1 + effect) * ctrl.mean()) / np.sqrt(vt + vc)
    df = (vt + vc) ** 2 / (vt**2 / (SEEDS - 1) + vc**2 / (SEEDS - 1))  # Welch-Satterthwaite
    assert claims.ruled_out_p(treat, ctrl, effect) == pytest.approx(student.cdf(t, df))
    found = findings.tests(cells)
    ruled = [t for t in found if t.p_ruled_out is not None]
    assert len(ruled) == 4  # every claim here has the paper's number for its task
    raw = {
        t.env_steps.task: claims.ruled_out_p(
            *(stats.seed_returns(cells[t.env_steps.task, v].folder) for v in (t.claim.treatment, t.claim.control)),
            findings.paper_effect(t.claim, t.env_steps.task),
        )
        for t in ruled
    }
    order, m, running = sorted(raw, key=raw.get), len(raw), 0.0
    for k, task in enumerate(order):  # Holm by hand: the k-th smallest times m - k, kept monotone
        running = min(1.0, max(running, (m - k) * raw[task]))
        assert next(t for t in ruled if t.env_steps.task == task).p_ruled_out == pytest.approx(running)


def test_welch_power_is_the_noncentral_t_of_welchs_test():
    from scipy.stats import nct, ttest_ind, t as student
    from statsmodels.stats.power import TTestIndPower

    reference = TTestIndPower()  # statsmodels' Student power: Welch's own at equal stds and seeds
    for size, n in ((0.35, 130), (1.3, 10), (3.0, 4), (6.0, 2)):
        assert findings.welch_power(size * 7.0, (7.0, 7.0), (n, n)) == pytest.approx(reference.power(size, n, 0.05), abs=1e-9)
    stds, seeds, difference = (133.0, 22.0), (10, 10), 100.0  # Hopper's spreads: Welch's df near 9.5
    v = [s**2 / n for s, n in zip(stds, seeds)]
    df, nc = sum(v) ** 2 / sum(x**2 / (n - 1) for x, n in zip(v, seeds)), difference / np.sqrt(sum(v))
    critical = student.isf(0.025, df)
    assert findings.welch_power(difference, stds, seeds) == pytest.approx(nct.sf(critical, df, nc) + nct.cdf(-critical, df, nc))
    rng = np.random.default_rng(0)  # Welch's own test, simulated: 20,000 pairs of 10 seeds
    a, b = rng.normal(difference, stds[0], (20_000, 10)), rng.normal(0.0, stds[1], (20_000, 10))
    simulated = np.mean(ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05)
    assert findings.welch_power(difference, stds, seeds) == pytest.approx(simulated, abs=0.015)
    assert np.isnan(findings.welch_power(difference, stds, (1, 10)))  # one seed: no test
    assert findings.welch_power(30.0 * np.sqrt(sum(v)), stds, seeds) == 1.0  # large noncentrality: no NaN
    d = findings.detectable_difference(stds, seeds)
    assert findings.welch_power(d, stds, seeds) == pytest.approx(0.8)
    assert d > findings.detectable_difference((np.sqrt((133.0**2 + 22.0**2) / 2),) * 2, seeds)  # fewer df
    assert findings._seeds_needed(10.0, (1.0, 1.0)) == 2 and findings._seeds_needed(1e-4, (1.0, 1.0)) == np.inf
    least = int(np.ceil(reference.solve_power(effect_size=0.05, alpha=0.05, power=0.8)))  # a large answer
    assert findings._seeds_needed(0.05, (1.0, 1.0)) == least


@pytest.mark.slow
def test_the_page_says_what_difference_the_seeds_can_detect(cells, tmp_path):
    from statsmodels.stats.power import TTestIndPower

    reference = TTestIndPower()
    text = findings.findings_markdown(cells, {"table": (8, 40)}, _table(cells), str(tmp_path))
    power = text.split("### What the seeds can tell apart")[1].split("##")[0]
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in power.splitlines()
        if line.startswith("| ") and "treatment" not in line
    }
    spread = 20 * np.sqrt(SEEDS / (SEEDS - 1))  # both cells: std 20 exactly, ddof 1
    d = reference.solve_power(nobs1=SEEDS, alpha=0.05, power=0.8)  # about 1.32 sds
    ant, hopper, walker = rows["Ant"], rows["Hopper"], rows["Walker2d"]
    assert ant[:3] == ["3A-Sh-Decent-Comp vs 3A-Sh-Decent", "10, 10", f"{spread:.0f}, {spread:.0f}"]
    assert ant[3] == f"{d * spread:.0f} ({100 * d * spread / 1000:.1f} %)"
    effect = findings.paper_effect(findings.CLAIMS[0], "MultiAnt")
    size = effect * 1000 / spread  # the paper's +7.3 % on Ant: 3.5 sds
    assert ant[4] == f"{100 * effect:+.1f} %" and ant[5] == "3 or more"  # below FEW_SEEDS: a floor
    assert reference.power(size, 2, 0.05) < 0.8 <= reference.power(size, 3, 0.05)  # the least n
    # Hopper's claim of no gain: tested by a margin, the smallest gain the paper's table gives elsewhere
    assert hopper[4:] == [f"margin +7.3 %; the paper's table here: {100 * (3688 / 3701 - 1):+.1f} %", "3 or more"]
    assert walker[4] == "+20.2 %"
    assert set(rows) == {"Ant", "Walker2d", "HalfCheetah", "Hopper"}


@pytest.mark.slow
def test_an_effect_of_the_papers_table_against_its_claim_is_not_ruled_out_or_powered(cells, tmp_path):
    two = findings.CLAIMS[4]  # competition helps with 2 racers: the paper's table has -3.8 % on Walker2d
    (tmp_path / "two").mkdir()
    z = np.linspace(-1.5, 1.5, SEEDS)
    for variant, mean in (("2A-Sh-Decent-Comp", 950.0), ("2A-Sh-Decent", 1000.0)):
        cells.update([_cell(tmp_path / "two", "MultiWalker2d", variant, 2, mean + 20 * z)])
    test = next(t for t in findings.tests(cells) if t.claim is two)
    assert test.p_ruled_out is None and test.verdict == "not supported"  # worse, significantly: not ruled out
    assert findings.power_of(test, cells).needed is None and findings.power_of(test, cells).claimed is None
    assert findings.table_effect(two, "MultiWalker2d") == pytest.approx(5876 / 6107 - 1)
    assert findings.claimed_effect(two, "MultiWalker2d") is None and findings.claimed_effect(two, "MultiAnt") > 0
    assert findings._effect_cell(two, "MultiWalker2d") == "-3.8 %, against the claim"
    assert findings.claimed_effect(findings.CLAIMS[1], "MultiHopper") is None  # a margin, not the paper's own


def test_each_racers_policy_alone_is_shown_for_one_policy_per_racer(tmp_path):
    key, cell = _cell(tmp_path, "MultiHopper", "3A-Sp-Decent-Comp", 3, 900.0 + np.arange(SEEDS))
    assert findings._racers_alone_table({key: cell}).startswith("No cell of one policy per racer")
    cell = dataclasses.replace(
        cell, racers_alone_return=[904.5, 1200.0, 800.0], racers_alone_mean=968.2, racers_alone_std=12.3
    )  # `sweeps.racer_eval`'s, through `cli.with_policy_evals`
    table = findings._racers_alone_table({key: cell})
    row = [c.strip() for c in table.splitlines()[-1].split("|")[1:-1]]
    assert row == ["Hopper", "3A-Sp-Decent-Comp", "904 ± 3", "904, 1200, 800", "968 ± 12", "-"]  # not in its race yet
    cell = dataclasses.replace(cell, race_return_mean=1065.0, race_return_std=9.0, race_ratio=1065.0 / 904.5)
    row = [c.strip() for c in findings._racers_alone_table({key: cell}).splitlines()[-1].split("|")[1:-1]]
    assert row[-1] == "1.10"  # the race's N policies against the same N alone, not against racer 0's 904
    cell = dataclasses.replace(cell, racers_alone_mean=-5.0)
    assert findings._racers_alone_table({key: cell}).splitlines()[-1].endswith(" - |")  # no share of <= 0
    sp = findings.Test(findings.CLAIMS[8], None, None)
    assert findings._robot_cell(sp) == "as at env steps (same racers, 1/3 of them per policy of 3A-Sp-Decent-Comp)"


def test_what_ran_flags_an_integrator_off_gymnasiums(cells):
    physics = findings._settings(cells).split("physics (integrator, solver, iterations / line search): ")[1].split(". ")[0]
    # the fixture's cells all trained under euler: flagged where Gymnasium's env has rk4
    assert physics.startswith("Ant euler newton 100/50 (Gymnasium v5: rk4, docs/physics.md), Walker2d euler")
    assert physics.endswith("HalfCheetah euler newton 100/50")


def test_what_ran_names_the_fields_off_the_preset_per_task_and_against_the_papers(cells):
    from ppo.config import PAPER

    configs = {
        ("MultiAnt", "3A-Sh-Decent"): dict(CPU_1M.to_record(), init_log_std=-0.5),
        ("MultiAnt", "3A-Sh-Decent-Comp"): dict(CPU_1M.to_record(), init_log_std=-0.5),
        ("MultiHopper", "3A-Sh-Decent"): dict(CPU_1M.to_record(), normalize_obs=False),  # one cell only
    }
    # a field every cell ran off both presets: named once, for every cell
    finals = [
        dataclasses.replace(c, config=dict(configs.get(key, c.config), gamma=0.99, policy_sharing="shared"))
        for key, c in cells.items()
    ]
    assert findings._task_departures(finals) == ", and where cells differ from it: every cell gamma 0.99; Ant init_log_std -0.5"
    paper = findings._paper_departures(finals)
    assert f"gamma {PAPER.gamma:g} to 0.99" in paper and "total_env_steps 30,000,000 to 1,024,000" in paper
    assert "init_log_std" not in paper and "normalize_obs" not in paper  # not shared by every cell
    papers = [dataclasses.replace(f, config=PAPER.to_record()) for f in finals]
    assert findings._paper_departures(papers).startswith("Every field")
    assert findings._value(True) == "True" and findings._value(3e-4) == "0.0003" and findings._value(2e6) == "2,000,000"


def test_the_rising_line_claims_early_learning_only_where_a_cell_rose(cells):
    rows = findings._trend_rows(cells)
    assert "about early learning" in findings._rising_line(rows)
    flat = [(key, t, float("nan")) for key, t, _ in rows]  # as if no seed had moved
    assert findings._rising_line(flat).startswith("- 0 of 8 finished cells were still rising")
    assert "early learning" not in findings._rising_line(flat)
    assert findings.TREND_NOTE not in findings._trend_sentences([], flat, "20 %")
    assert findings._join(["Ant"]) == "Ant" and findings._join(["Ant", "Hopper", "Walker2d"]) == "Ant, Hopper and Walker2d"


def test_the_race_note_gives_the_spread_of_the_decent_cells_ratios(cells):
    for key, ratio in (
        (("MultiAnt", "3A-Sh-Decent"), 0.95),
        (("MultiHopper", "3A-Sh-Decent"), 1.07),
        (("MultiAnt", "3A-Sh-Decent-Comp"), 0.5),
    ):  # a Comp cell: not in the spread
        cells[key] = dataclasses.replace(cells[key], race_return_mean=1.0, race_return_std=0.0, race_ratio=ratio)
    assert findings._ratio_spread(cells) == (
        "Over the 2 cells without competition (input zero alone and in the race) "
        "race / alone runs from 0.95 to 1.07: ratios within that say nothing of the input."
    )
    cells["MultiHopper", "3A-Sh-Decent"] = dataclasses.replace(cells["MultiHopper", "3A-Sh-Decent"], race_ratio=None)
    assert findings._ratio_spread(cells).startswith("The one cell without competition") and "0.95." in findings._ratio_spread(
        cells
    )


def test_the_power_line_gives_the_detectable_range_over_the_papers_gains_and_over_all():
    def power(relative: float, claimed: float | None):
        return findings.Power((10, 10), (1.0, 1.0), 1.0, relative, claimed, None)

    line = findings._power_line([power(0.05, 0.1), power(0.2, 0.3), power(0.9, None)])
    assert "a difference of 5.0 to 20.0 % of the control on the 2 tests where the paper's table gives a gain" in line
    assert "(5.0 to 90.0 % over all 3 tests); the paper's own gain is smaller than that on 0 of them" in line
    assert "of the control (below" in findings._power_line([power(0.9, None)])
    one = findings._power_line([power(0.05, 0.1)])
    assert "on the 1 test where" in one and "over all 1 test)" in one
    assert findings._power_line([]) is None
