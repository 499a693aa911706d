"""The grid statistics on synthetic records whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps

from sweeps import stats
from sweeps.records import CellResult

import synthetic

SEEDS, UPDATES = 6, 4
pytestmark = pytest.mark.usefixtures("few_resamples")


def _result(folder, **record) -> CellResult:
    """The CellResult of a final record of `record`'s fields, the others zero or empty."""
    zero = dict(seeds=SEEDS, eval_return_std=0.0, wall_s=0.0, compile_s=0.0, steps_per_second=0.0)
    zero.update(finite=True, nonfinite=0, eval_nonfinite=0, config={}, env={}, platform={})
    return CellResult.from_final({**zero, **record}, str(folder))


def _cell(root, task, variant, racers, finals, slope=1.0) -> CellResult:
    """A cell whose seed s evaluates to finals[s] * (update / UPDATES) ** slope after each update."""
    _, cell = synthetic.write_cell(root, task, variant, racers, finals, updates=UPDATES, slope=slope)
    return cell


@pytest.fixture()
def grid(tmp_path):
    rng = np.random.default_rng(0)
    draws = {
        name: rng.normal(mean, 50, SEEDS)
        for name, mean in [("SA", 1000), ("2A-Sh-Decent", 1000), ("2A-Sh-Decent-Comp", 1500), ("2A-Sh-Decent-Noi", 1010)]
    }
    racers = {"SA": 1}
    finals = [_cell(tmp_path, "MultiHopper", v, racers.get(v, 2), d) for v, d in draws.items()]
    return tmp_path, finals, draws


def test_curves_are_read_at_equal_robot_samples(grid):
    root, _, draws = grid
    # the 2-racer cell reaches the SA's 4000 robot samples at update 2: half its final return
    at_sa = stats.seed_returns(str(root / "MultiHopper__2A-Sh-Decent-Comp"), robot_samples=4000)
    np.testing.assert_allclose(at_sa, draws["2A-Sh-Decent-Comp"] / 2)
    between = stats.seed_returns(str(root / "MultiHopper__2A-Sh-Decent-Comp"), robot_samples=5000)
    np.testing.assert_allclose(between, draws["2A-Sh-Decent-Comp"] * 0.625)  # between 0.5 and 0.75
    with pytest.raises(ValueError, match="ends at 4,000 robot samples, before 9,000"):
        stats.seed_returns(str(root / "MultiHopper__SA"), robot_samples=9000)


@pytest.mark.slow
def test_comparisons_match_scipy_and_holm_orders_the_family(grid):
    _, finals, draws = grid
    found = {(c.treatment, c.control, c.basis): c for c in stats.comparisons(finals)}
    assert set(found) == {
        ("2A-Sh-Decent-Comp", "2A-Sh-Decent", "env steps"),
        ("2A-Sh-Decent-Comp", "2A-Sh-Decent-Noi", "env steps"),
        ("2A-Sh-Decent-Comp", "2A-Sh-Decent", "robot samples"),
        ("2A-Sh-Decent-Comp", "2A-Sh-Decent-Noi", "robot samples"),
        ("2A-Sh-Decent-Comp", "SA", "robot samples"),
    }
    comp, decent = draws["2A-Sh-Decent-Comp"], draws["2A-Sh-Decent"]
    c = found[("2A-Sh-Decent-Comp", "2A-Sh-Decent", "env steps")]
    assert c.difference == pytest.approx(comp.mean() - decent.mean())
    assert c.relative == pytest.approx((comp.mean() - decent.mean()) / decent.mean())
    assert c.p_value == pytest.approx(sps.ttest_ind(comp, decent, equal_var=False).pvalue)
    assert c.ci_low < c.difference < c.ci_high and c.ci_low > 0  # 500 apart at std 50: clear
    # at equal robot samples Comp has seen half its data: 750 against SA's 1000
    vs_sa = found[("2A-Sh-Decent-Comp", "SA", "robot samples")]
    assert vs_sa.at == 4000 and vs_sa.difference < 0
    env = sorted((c for c in found.values() if c.basis == "env steps"), key=lambda c: c.p_value)
    m = len(env)  # Holm: the smallest p times m, the next times m - 1, monotone, at most 1
    assert env[0].p_holm == pytest.approx(min(1.0, m * env[0].p_value))
    assert env[1].p_holm == pytest.approx(min(1.0, max(env[0].p_holm, (m - 1) * env[1].p_value)))


def test_holm_p_corrects_over_the_tests_that_ran_and_leaves_nan_out():
    family = stats.holm_p({"a": 0.01, "b": float("nan"), "c": 0.04, "d": 0.02})
    # Holm by hand over the three finite p: sorted 0.01, 0.02, 0.04 times 3, 2, 1, kept monotone
    assert family["a"] == pytest.approx(0.03) and family["d"] == pytest.approx(0.04)
    assert family["c"] == pytest.approx(0.04) and np.isnan(family["b"])
    assert list(family) == ["a", "b", "c", "d"] and stats.holm_p({}) == {}


@pytest.mark.slow
def test_holm_leaves_a_comparison_without_a_test_out_of_its_basiss_family():
    means = dict.fromkeys(("treatment_mean", "control_mean", "difference", "relative", "ci_low", "ci_high"), 0.0)
    make = lambda p, basis="env steps": stats.Comparison("MultiAnt", "a", "b", basis, 1, **means, p_value=p)  # noqa: E731
    corrected = stats.holm([make(0.01), make(float("nan")), make(0.02), make(0.01, "robot samples")])
    # env steps: a family of 2 (0.01 x 2, then 0.02 x 1, kept monotone); robot samples: of 1
    assert [corrected[i].p_holm for i in (0, 2, 3)] == pytest.approx([0.02, 0.02, 0.01])
    assert np.isnan(corrected[1].p_holm)
    # the page names its families: a comparison without a test is in none
    assert "the 2 rows at equal env steps and the 1 row at equal robot samples" in stats._families(corrected)


@pytest.mark.slow
def test_normalized_iqm_is_one_for_sa_and_above_for_a_better_variant(grid):
    _, finals, _ = grid
    iqm = stats.normalized_iqm(finals)
    m, lo, hi = iqm["SA"]
    assert lo <= m <= hi and m == pytest.approx(1.0, abs=0.05)
    assert iqm["2A-Sh-Decent-Comp"][1] > iqm["SA"][2]  # CIs apart
    text = stats.stats_markdown(finals)
    assert "p (Holm)" in text and "IQM" in text and "2A-Sh-Decent-Comp" in text
    np.random.seed(1)  # the global state must not matter: the report is regenerated from the records
    expected = np.random.random()
    np.random.seed(1)
    assert stats.normalized_iqm(finals) == iqm and stats.stats_markdown(finals) == text
    assert np.random.random() == expected  # and is left as it was


def test_tuning_table_reads_each_candidates_cells(tmp_path):
    import dataclasses

    from ppo.config import CPU_1M
    from sweeps import tuning

    for candidate, finals, config in (("cpu", [3000, 3100], CPU_1M), ("gamma", [2000, 2100], CPU_1M.replace(gamma=0.99))):
        grid = tmp_path / candidate / "table"
        grid.mkdir(parents=True)
        final = _cell(grid, "MultiHopper", "SA", 1, finals).as_record()
        final.update(
            seeds=2,
            eval_return_std=50.0,
            wall_s=1.0,
            finite=True,
            eval_return_mean=float(np.mean(finals)),
            config=json.loads(json.dumps(dataclasses.asdict(config))),
        )
        (grid / "MultiHopper__SA" / "final.json").write_text(json.dumps(final))
    table = tuning.main([str(tmp_path)])
    rows = [line for line in table.splitlines() if "Hopper" in line]
    assert len(rows) == 2 and "the preset" in rows[0] and "3050 ± 50" in rows[0] and "3000, 3100" in rows[0]
    assert "gamma=0.99" in rows[1] and "2050" in rows[1]
    assert (tmp_path / "tuning.md").read_text().count("Hopper") == 2


def _curves(folder, returns):
    """A cell whose seed s evaluates to returns[s][u - 1] after update u."""
    folder.mkdir()
    lines = [
        json.dumps(dict(update=u + 1, seed=s, eval_return=float(r)))
        for s, curve in enumerate(returns)
        for u, r in enumerate(curve)
    ]
    (folder / "evals.jsonl").write_text("\n".join(lines) + "\n")
    return str(folder)


def test_a_cells_trend_is_its_last_fifth_against_the_fifth_before(tmp_path):
    rng = np.random.default_rng(0)
    curves = np.cumsum(rng.normal(10, 5, (4, 10)), axis=1)  # 4 seeds, 10 evaluations, rising
    t = stats.trend(_curves(tmp_path / "rising", curves))
    before, after = curves[:, 6:8].mean(axis=1), curves[:, 8:].mean(axis=1)  # a fifth: 2 of 10
    assert (t.first_update, t.last_update, t.seeds) == (9, 10, 4)
    assert t.before == pytest.approx(before.mean()) and t.after == pytest.approx(after.mean())
    assert t.relative == pytest.approx(after.mean() / before.mean() - 1)
    assert t.rising == int(np.sum(after > before))
    assert t.p_value == pytest.approx(sps.ttest_rel(after, before, alternative="greater").pvalue)
    assert t.still_rising
    flat = stats.trend(_curves(tmp_path / "flat", np.full((4, 10), 500.0)))
    assert np.isnan(flat.p_value) and not flat.still_rising and flat.rising == 0 and flat.relative == 0
    falling = stats.trend(_curves(tmp_path / "falling", curves[:, ::-1]))
    assert falling.relative < 0 and falling.p_value > 0.5 and not falling.still_rising
    with pytest.raises(ValueError, match="1 evaluation\\(s\\), too few to tell a trend"):
        stats.trend(_curves(tmp_path / "short", curves[:, :1]))


def test_the_papers_method_is_compared_with_its_ablations_and_each_comp_cell_with_its_controls():
    names = ["3A-Sh-Decent-Comp", "3A-Sh-Decent", "3A-Sh-Cent-Comp", "3A-Sh-Cent", "3A-Sp-Decent-Comp", "SA"]
    finals = [
        _result(f"MultiAnt__{v}", task="MultiAnt", variant=v, num_racers=1, eval_return_mean=0.0, env_steps=0, robot_samples=0)
        for v in names
    ]
    pairs = {(t.variant, c.variant) for t, c in stats._pairs(finals)}
    assert pairs == {
        ("3A-Sh-Decent-Comp", "3A-Sh-Decent"),
        ("3A-Sh-Decent-Comp", "3A-Sh-Cent-Comp"),
        ("3A-Sh-Decent-Comp", "3A-Sp-Decent-Comp"),
        ("3A-Sh-Cent-Comp", "3A-Sh-Cent"),
    }


def test_the_primary_endpoint_is_each_seeds_mean_over_its_last_tenth_of_evaluations(tmp_path):
    assert [stats.primary_count(n) for n in (25, 30, 20, 10, 4, 1)] == [3, 3, 2, 1, 1, 1]  # rounded up, never 0
    folder = tmp_path / "cell"
    folder.mkdir()
    lines = [json.dumps(dict(update=20 * u, seed=s, eval_return=100.0 * s + u)) for u in range(1, 26) for s in (1, 0)]
    (folder / "evals.jsonl").write_text("\n".join(lines) + "\n")
    # the last 3 of 25 evaluations (updates 460, 480, 500), in seed order though recorded seed 1 first
    np.testing.assert_allclose(stats.primary_returns(str(folder)), [24.0, 124.0])
    np.testing.assert_allclose(stats.seed_returns(str(folder)), [25.0, 125.0])  # the last one alone


@pytest.mark.slow
def test_a_permutation_p_counts_the_partitions_of_the_seeds_as_extreme_as_theirs():
    # {3, 4} against {1, 2}: of the 6 ways to split the four, differences of means +2, +1, 0, 0, -1, -2
    high, low = np.array([3.0, 4.0]), np.array([1.0, 2.0])
    assert stats.permutation_p(high, low) == pytest.approx(2 / 6)
    assert stats.permutation_p(high, low, "greater") == pytest.approx(1 / 6)
    assert stats.permutation_p(low, high, "less") == pytest.approx(1 / 6)
    assert stats.permutation_p(low, high, "greater") == pytest.approx(1.0)
    # ten seeds each (184,756 partitions: exact), a clear gap: as rare as the two extreme partitions
    a, b = np.arange(10.0), np.arange(10.0) + 100
    assert stats.permutation_p(a, b) == pytest.approx(2 / 184_756)


def test_the_iqm_keeps_the_middle_half_of_the_pooled_scores_whatever_task_they_come_from():
    # task 0 evenly spread, task 1 three close scores and a far one: the pooled middle is mostly task 1's
    scores = np.array([[0.0, 1.5], [1.0, 1.6], [2.0, 1.7], [3.0, 100.0]])  # [seeds, tasks]
    np.testing.assert_array_equal(stats.iqm_kept(scores), [1, 3])
    assert np.mean([2.0, 1.5, 1.6, 1.7]) == pytest.approx(sps.trim_mean(scores, 0.25, axis=None))  # those it keeps
    np.testing.assert_array_equal(stats.iqm_kept(np.arange(40.0).reshape(10, 4)), [5, 5, 5, 5])
