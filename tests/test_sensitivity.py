"""The verdicts under each alternative (`sweeps.sensitivity`) and the statistics across tasks
(`sweeps.across`), on synthetic records whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps

from sweeps import across, findings, sensitivity

import synthetic

SEEDS, UPDATES = 10, 4
pytestmark = pytest.mark.usefixtures("few_resamples", "few_permutations")
_DRAWN = np.random.default_rng(0).normal(size=SEEDS)
Z = (_DRAWN - _DRAWN.mean()) / _DRAWN.std()  # the seeds' spread, exactly mean 0 and std 1


def _cell(root, task, variant, finals, racers=3):
    """A finished cell whose seed s evaluates to finals[s] at every update."""
    return synthetic.write_cell(root, task, variant, racers, finals, updates=UPDATES, slope=0.0)


def _racers(cells, key, returns):
    """`sweeps.racer_eval`'s record of the cell at its last update: returns [seeds, racers]."""
    root = cells[key].folder
    with open(f"{root}/{sensitivity.RACERS_FILE}", "w") as f:
        json.dump(dict(update=UPDATES, racer_return=np.asarray(returns).tolist()), f)


@pytest.fixture()
def sp_cells(tmp_path):
    """Shared against separate policies on Hopper and Ant: equal means by racer 0 on both."""
    specs = [
        ("MultiHopper", "3A-Sh-Decent-Comp", 1000 + 20 * Z),
        ("MultiHopper", "3A-Sp-Decent-Comp", 1000 + 20 * Z),
        ("MultiAnt", "3A-Sh-Decent-Comp", 1000 + 20 * Z),
        ("MultiAnt", "3A-Sp-Decent-Comp", 1000 + 20 * Z),
    ]
    return dict(_cell(tmp_path, *spec) for spec in specs)


@pytest.mark.slow
def test_a_verdict_one_alternative_flips_is_fragile_and_the_others_robust(sp_cells):
    # Hopper's racers 1 and 2 fell: the mean over racers is far below racer 0's; Ant's racers agree
    _racers(sp_cells, ("MultiHopper", "3A-Sp-Decent-Comp"), np.stack([1000 + 20 * Z, 200 + 20 * Z, 300 + 20 * Z], 1))
    _racers(sp_cells, ("MultiAnt", "3A-Sp-Decent-Comp"), np.stack([1000 + 20 * Z] * 3, 1))
    found = findings.tests(sp_cells)
    got = {s.test.env_steps.task: s for s in sensitivity.sensitivity(sp_cells, found)}
    hopper, ant = got["MultiHopper"], got["MultiAnt"]
    assert [v and v.verdict for v in hopper.verdicts] == ["inconclusive"] * 3 + [None, "supported"]
    assert not hopper.robust and sensitivity.robustness(hopper) == "fragile"
    assert [v and v.verdict for v in ant.verdicts] == ["inconclusive"] * 3 + [None, "inconclusive"]
    assert ant.robust
    assert all(s.verdicts[0].verdict == s.test.verdict for s in got.values())  # (a) is the page's own
    short = findings._in_short(found, [], list(got.values()))
    assert "Hopper **inconclusive** (fragile, +0.0 %)" in short and "Ant **inconclusive** (robust, +0.0 %)" in short
    assert "1 of 2 verdicts are robust, 1 fragile" in short and "no verdict other than inconclusive" in short


@pytest.mark.slow
def test_an_alternative_that_does_not_apply_keeps_the_tests_own_numbers_in_its_holm_family(sp_cells):
    # one Sp cell without its racers' record: (e) applies to Ant's test alone, Holm over both tests
    _racers(sp_cells, ("MultiAnt", "3A-Sp-Decent-Comp"), np.stack([1000 + 20 * Z, 10 + 20 * Z, 10 + 20 * Z], 1))
    found = findings.tests(sp_cells)
    got = {s.test.env_steps.task: s for s in sensitivity.sensitivity(sp_cells, found)}
    assert got["MultiHopper"].verdicts[4] is None
    raw = sps.ttest_ind(1000 + 20 * Z, (1000 + 20 * Z + 2 * (10 + 20 * Z)) / 3, equal_var=False).pvalue
    assert got["MultiAnt"].verdicts[4].p_holm == pytest.approx(min(1.0, 2 * raw))  # the family of 2: Hopper's p is 1


def test_the_primary_endpoint_alternative_reads_the_last_tenth_of_evaluations(tmp_path):
    cells = dict(_cell(tmp_path, "MultiAnt", v, 1000 + 20 * Z) for v in ("3A-Sh-Decent-Comp", "3A-Sh-Decent"))
    folder = cells["MultiAnt", "3A-Sh-Decent-Comp"].folder
    lines = open(f"{folder}/evals.jsonl").read().splitlines()
    # the last evaluation of Comp 1.5x: the page's test sees it, the primary endpoint too (1 of 4 evaluations)
    last = [
        json.dumps(r | dict(eval_return=1.5 * r["eval_return"])) if r["update"] == UPDATES else json.dumps(r)
        for r in map(json.loads, lines)
    ]
    open(f"{folder}/evals.jsonl", "w").write("\n".join(last) + "\n")
    claim = findings.CLAIMS[0]
    a, b = sensitivity.last_evaluation(cells, claim, "MultiAnt"), sensitivity.primary_endpoint(cells, claim, "MultiAnt")
    assert a.difference == pytest.approx(500) and b.difference == pytest.approx(500)


def test_the_papers_spread_widens_the_ruled_out_test():
    ours = [sensitivity.Summary(900.0, 50.0, 10), sensitivity.Summary(1000.0, 50.0, 10)]
    paper = lambda std: [sensitivity.Summary(1100.0, std, 10), sensitivity.Summary(1000.0, std, 10)]  # noqa: E731
    p = [sensitivity.spread_ruled_out_p(*ours, *paper(std)) for std in (1e-9, 100.0, 1000.0)]
    assert p[0] < p[1] < p[2] < 0.5  # ours below the paper's +10 %: less sure as its spread grows
    same = sensitivity.spread_ruled_out_p(*ours, sensitivity.Summary(900.0, 80, 10), sensitivity.Summary(1000.0, 80, 10))
    assert same == pytest.approx(0.5)  # our ratio is the paper's
    assert sensitivity.spread_ruled_out_p(sensitivity.Summary(-1.0, 1, 10), *ours[1:], *paper(1)) is None
    # the paper's table: Walker2d 5A +16.2 %, from its stds; Hopper's margin from the task that gives it
    treat, ctrl = sensitivity.paper_cells(findings.CLAIMS[6], "MultiWalker2d")
    assert (treat.mean, treat.std, ctrl.mean, ctrl.std, treat.seeds) == (6634, 2039, 5711, 441, 10)
    margin = sensitivity.paper_cells(findings.CLAIMS[1], "MultiHopper")
    assert margin[0].mean / margin[1].mean - 1 == pytest.approx(findings.paper_effect(findings.CLAIMS[1], "MultiHopper"))


def test_paired_cells_correlation_is_pearsons_r_over_seeds(tmp_path):
    specs = [
        ("MultiAnt", "3A-Sh-Decent-Comp", 900 + 30 * Z),
        ("MultiAnt", "3A-Sh-Decent", 1000 + 20 * Z),
        ("MultiHopper", "2A-Sh-Decent-Comp", 900 + 30 * Z),
        ("MultiHopper", "2A-Sh-Decent", 1000 - 20 * Z),
    ]
    cells = dict(_cell(tmp_path, *spec) for spec in specs)
    got = {(p.task, p.racers): p.r for p in sensitivity.pairings(cells)}
    assert got == pytest.approx({("MultiAnt", 3): 1.0, ("MultiHopper", 2): -1.0})
    assert "runs from -1.00 to +1.00" in sensitivity.pairing_sentence(sensitivity.pairings(cells))


@pytest.mark.slow
def test_across_tasks_per_task_means_and_the_contrasts_of_a_claim(tmp_path):
    specs = [
        (t, v, scale * base)
        for t, scale in (("MultiAnt", 1.0), ("MultiWalker2d", 2.0))
        for v, base in (
            ("SA", 1000 + 20 * Z),
            ("3A-Sh-Decent", 1100 + 20 * Z),
            ("3A-Sh-Decent-Comp", 1200 + 20 * Z),
            ("3A-Sh-Decent-Noi", 1200 + 20 * Z[::-1]),
        )
    ]
    cells = dict(_cell(tmp_path, *spec) for spec in specs)
    means = across.task_means(across.normalised(cells, "3A-Sh-Decent", ("MultiAnt", "MultiWalker2d")))
    assert [m.point for m in means] == pytest.approx([1.1, 1.1])
    assert all(m.low < m.point < m.high for m in means)
    got = {(c.claim.treatment, c.claim.control): c for c in across.contrasts(cells)}
    comp = got["3A-Sh-Decent-Comp", "3A-Sh-Decent"]
    assert comp.tasks == ("MultiAnt", "MultiWalker2d")
    assert comp.mean_difference.point == pytest.approx(0.1)
    assert comp.improvement.point == pytest.approx(np.mean([np.mean(a > b) for a in Z for b in Z - 5]))
    assert got["3A-Sh-Decent-Noi", "3A-Sh-Decent"].improvement is None  # noise is no competition
    again = across.contrasts(cells)  # the CIs come from a fixed seed
    assert [str(c.iqm_difference) for c in again] == [str(c.iqm_difference) for c in got.values()]
