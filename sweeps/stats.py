"""Does competition help? Statistics of a grid's cells, from their committed records.

For every finished cell with competition (`...-Comp`) and each of its controls that finished (the
same variant without competition, `...-Decent`/`...-Cent`, and with noise, `...-Noi`; for the
paper's method, `...-Sh-Decent-Comp`, also its ablations: `...-Sh-Cent-Comp`, `...-Sp-Decent-Comp`):
mean difference, relative difference, Welch's t-test p-value and a bootstrap 95 % CI of the
difference (scipy), Holm-corrected over the family of all such comparisons (statsmodels). Twice:
at equal env steps (the final evaluation, as the paper compares) and at equal robot samples
(each seed's curve read at the SA cell's robot samples, so that N racers do not win by seeing N
times the data), where the Comp cell is also compared with SA. Across tasks: the IQM of returns
normalised by the task's SA mean, with stratified bootstrap CIs (rliable, Agarwal et al. 2021).
And per cell, whether it was still learning when it ended (`trend`: its last fifth of evaluations
against the fifth before, a paired t-test over seeds).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
from typing import Any, Literal

import numpy as np
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests
from tabulate import tabulate

from sweeps.records import CellResult, evaluations, final_evaluations
from sweeps.records import PRIMARY_SHARE, primary_count, primary_returns  # noqa: F401  (the names docs and pages cite)
from sweeps.text import task_names
from sweeps.variants import Variant, parse

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # the CIs are reproducible from the records
ALPHA = 0.05
TREND_SHARE = 0.2  # a cell's trend: the last fifth of its evaluations against the fifth before
PERMUTATION_RESAMPLES = 200_000  # above C(20, 10) = 184,756: two cells of 10 seeds are permuted exactly
PERMUTATION_SEED = 0  # where a test has more partitions than that, its Monte-Carlo p is reproducible
CONTROLS = {"none": "no competition", "noise": "noise"}
# the ablation's changes to it: (Variant field, value)
ABLATIONS: tuple[tuple[str, Any], ...] = (("critic_input", "global"), ("policy_sharing", "separate"))


@dataclasses.dataclass(frozen=True)
class Comparison:
    task: str
    treatment: str
    control: str
    basis: str  # "env steps" (final evaluations) or "robot samples" (curves at the SA's samples)
    at: int  # env steps or robot samples where the two are compared
    treatment_mean: float
    control_mean: float
    difference: float
    relative: float  # difference / |control mean|
    ci_low: float
    ci_high: float
    p_value: float  # Welch's t-test, two-sided
    p_holm: float = float("nan")  # Holm-corrected over the comparisons of the same basis


def seed_returns(folder: str, robot_samples: int | None = None) -> np.ndarray:
    """[S] each seed's evaluation return: its last one, or its curve read (linearly between
    evaluations, from 0 samples at the first one's return) at `robot_samples`."""
    if robot_samples is None:
        return np.array([r["eval_return"] for r in final_evaluations(folder)[1]])
    records = evaluations(folder)
    seeds = sorted({r["seed"] for r in records})
    out = []
    for s in seeds:
        mine = sorted((r for r in records if r["seed"] == s), key=lambda r: r["update"])
        x, y = [r["robot_samples"] for r in mine], [r["eval_return"] for r in mine]
        if robot_samples > x[-1]:
            raise ValueError(f"{folder} ends at {x[-1]:,} robot samples, before {robot_samples:,}")
        out.append(np.interp(robot_samples, x, y))
    return np.array(out)


def permutation_p(
    treatment: np.ndarray, control: np.ndarray, alternative: Literal["two-sided", "less", "greater"] = "two-sided"
) -> float:
    """p of the difference of means of two samples of seeds under relabelling the seeds
    (scipy's permutation test: exact where the partitions are at most PERMUTATION_RESAMPLES,
    else Monte Carlo from PERMUTATION_SEED); `alternative` as scipy's, of treatment - control."""
    result = sps.permutation_test(
        (treatment, control),
        lambda a, b, axis: a.mean(axis) - b.mean(axis),
        permutation_type="independent",
        vectorized=True,
        alternative=alternative,
        n_resamples=PERMUTATION_RESAMPLES,
        batch=20_000,
        rng=np.random.default_rng(PERMUTATION_SEED),
    )
    return float(result.pvalue)


@dataclasses.dataclass(frozen=True)
class Trend:
    """Whether a cell was still learning when it ended: each seed's mean evaluation return over
    the last TREND_SHARE of its evaluations against the same number of evaluations before them."""

    first_update: int  # the last window's first and last update
    last_update: int
    before: float  # the earlier window's return, the mean over seeds
    after: float  # the last window's
    relative: float  # (after - before) / |before|
    rising: int  # seeds whose return rose
    seeds: int
    p_value: float  # paired t-test over seeds, one-sided (after > before); nan where no seed moved

    @property
    def still_rising(self) -> bool:
        return bool(self.p_value < ALPHA)  # nan: False


def trend(folder: str) -> Trend:
    """The cell's Trend, from its evaluation records."""
    records = evaluations(folder)
    updates = sorted({r["update"] for r in records})
    k = max(1, int(len(updates) * TREND_SHARE))
    if len(updates) < 2 * k:
        raise ValueError(f"{folder}: {len(updates)} evaluation(s), too few to tell a trend")
    returns = {(r["seed"], r["update"]): r["eval_return"] for r in records}
    seeds = sorted({r["seed"] for r in records})
    window = lambda us: np.array([np.mean([returns[s, u] for u in us]) for s in seeds])  # noqa: E731
    before, after = window(updates[-2 * k : -k]), window(updates[-k:])
    p = sps.ttest_rel(after, before, alternative="greater").pvalue if np.any(after != before) else np.nan
    return Trend(
        updates[-k],
        updates[-1],
        float(before.mean()),
        float(after.mean()),
        float((after.mean() - before.mean()) / abs(before.mean())) if before.mean() else float("nan"),
        int(np.sum(after > before)),
        len(seeds),
        float(p),
    )


def compare(treatment: np.ndarray, control: np.ndarray) -> dict:
    """Mean difference, relative difference, bootstrap CI and Welch's p of two samples of seeds."""
    diff = float(treatment.mean() - control.mean())
    ci = sps.bootstrap(
        (treatment, control),
        lambda a, b, axis: a.mean(axis) - b.mean(axis),
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    ).confidence_interval
    p = float(sps.ttest_ind(treatment, control, equal_var=False).pvalue)
    return dict(
        treatment_mean=float(treatment.mean()),
        control_mean=float(control.mean()),
        difference=diff,
        relative=diff / abs(float(control.mean())) if control.mean() else float("nan"),
        ci_low=float(ci.low),
        ci_high=float(ci.high),
        p_value=p,
    )


def holm_p(p_values: dict) -> dict:
    """Holm-corrected p of each non-nan value in `p_values` ({key: p}, in its order), over those
    values only; a nan p (no test ran) is left out of the family and stays nan."""
    tested = [k for k, p in p_values.items() if not np.isnan(p)]
    corrected = multipletests([p_values[k] for k in tested], alpha=ALPHA, method="holm")[1] if tested else []
    return {k: float("nan") for k in p_values} | {k: float(p) for k, p in zip(tested, corrected)}


def holm(comparisons: list[Comparison]) -> list[Comparison]:
    """The same comparisons with `p_holm`, corrected within each basis (`holm_p`: a nan p, no test,
    is left out of its basis's family and stays nan)."""
    out = list(comparisons)
    for basis in {c.basis for c in comparisons}:
        family = holm_p({i: c.p_value for i, c in enumerate(comparisons) if c.basis == basis})
        for i, p in family.items():
            out[i] = dataclasses.replace(comparisons[i], p_holm=p)
    return out


def _controls(v: Variant) -> list[Variant]:
    """A Comp variant's controls: itself without competition and with noise; and where it is the
    paper's method (a shared policy, a local critic input), each of the ablation's changes to it."""
    controls = [dataclasses.replace(v, competition=mode) for mode in CONTROLS]
    if v.is_method:
        controls += [dataclasses.replace(v, **{field: value}) for field, value in ABLATIONS]
    return controls


def _pairs(finals: list[CellResult]) -> list[tuple[CellResult, CellResult]]:
    """(Comp cell, control cell) of every finished Comp cell and each finished control."""
    by_name = {(f.task, f.variant): f for f in finals}
    pairs = []
    for f in finals:
        v = parse(f.variant)
        if v.competition != "relative":
            continue
        for control in _controls(v):
            if (found := by_name.get((f.task, control.name))) is not None:
                pairs.append((f, found))
    return pairs


def comparisons(finals: list[CellResult]) -> list[Comparison]:
    """Every comparison of one grid's finished cells `finals`, Holm-corrected."""
    sa = {f.task: f for f in finals if f.variant == "SA"}
    found = []
    for treat, ctrl in _pairs(finals):
        found.append(
            Comparison(
                treat.task,
                treat.variant,
                ctrl.variant,
                "env steps",
                treat.env_steps,
                **compare(seed_returns(treat.folder), seed_returns(ctrl.folder)),
            )
        )
        if treat.task not in sa:
            continue
        at = sa[treat.task].robot_samples
        for other in (ctrl, sa[treat.task]):  # Comp vs SA comes twice (per control): kept once
            found.append(
                Comparison(
                    treat.task,
                    treat.variant,
                    other.variant,
                    "robot samples",
                    at,
                    **compare(seed_returns(treat.folder, at), seed_returns(other.folder, at)),
                )
            )
    unique = list({(c.task, c.treatment, c.control, c.basis): c for c in found}.values())
    return holm(unique)


def normalized_iqm(finals: list[CellResult]) -> dict[str, tuple[float, float, float]]:
    """`iqm_over_tasks` of one grid's finished cells `finals`."""
    return iqm_over_tasks({(f.task, f.variant): f for f in finals})


def iqm_tasks(keys, variant: str) -> str:
    """ "Ant, Walker2d": the tasks `iqm_over_tasks` pools for `variant`, those of `keys` ((task,
    variant) pairs, in the order given) that have both the variant and SA."""
    keys = list(keys)
    sa = {t for t, v in keys if v == "SA"}
    return task_names(t for t, v in keys if v == variant and t in sa)


def iqm_over_tasks(cells: dict[tuple[str, str], CellResult]) -> dict[str, tuple[float, float, float]]:
    """{variant: (IQM, CI low, CI high)} of final returns / the task's SA mean, over every task
    that has both the variant and SA, seeds stratified by task (rliable); variants whose tasks
    have unequal seed counts are left out. `cells`: {(task, variant): its cell} (`claims.Cells`)."""
    from rliable import library as rly
    from rliable import metrics

    iqm = {}
    for variant, score in normalised_scores(cells).items():  # each alone: its CI must not depend on the other cells
        with global_numpy_seed(BOOTSTRAP_SEED):  # rliable resamples with np.random's global state
            point, ci = rly.get_interval_estimates(
                {variant: score},
                lambda x: np.array([metrics.aggregate_iqm(x)]),
                reps=BOOTSTRAP_RESAMPLES,
                confidence_interval_size=CONFIDENCE,
            )
        iqm[variant] = (float(point[variant][0]), float(ci[variant][0, 0]), float(ci[variant][1, 0]))
    return iqm


def normalised_scores(cells: dict[tuple[str, str], CellResult]) -> dict[str, np.ndarray]:
    """{variant: [seeds, tasks] final returns / the task's SA mean}, tasks those of `cells` (in
    its order) that have both the variant and SA; variants whose tasks have unequal seed counts
    are left out. `cells`: {(task, variant): its cell} (`claims.Cells`)."""
    sa = {task: c.eval_return_mean for (task, variant), c in cells.items() if variant == "SA"}
    scores = {}
    for variant in dict.fromkeys(v for _, v in cells):
        runs = [seed_returns(c.folder) / sa[task] for (task, v), c in cells.items() if v == variant and task in sa]
        if runs and len({len(r) for r in runs}) == 1:
            scores[variant] = np.stack(runs, axis=1)  # [seeds, tasks]
    return scores


def iqm_kept(scores: np.ndarray) -> np.ndarray:
    """[tasks] how many of each task's seeds the IQM of `scores` ([seeds, tasks], pooled) keeps:
    its middle 50 %, as scipy's trim_mean cuts a quarter of the pooled count from each end."""
    flat, task = scores.ravel(), np.tile(np.arange(scores.shape[1]), scores.shape[0])
    cut = int(0.25 * flat.size)
    kept = np.argsort(flat, kind="stable")[cut : flat.size - cut]
    return np.bincount(task[kept], minlength=scores.shape[1])


@contextlib.contextmanager
def global_numpy_seed(seed: int):
    """np.random's global state seeded within the block, and as it was after it."""
    before = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(before)


def _families(found: list[Comparison]) -> str:
    """The Holm families of this grid's page, named with their sizes."""
    sizes = collections.Counter(c.basis for c in found if not np.isnan(c.p_value))
    named = " and ".join(f"the {n} row{'s' * (n != 1)} at equal {basis}" for basis, n in sizes.items())
    return (
        f"Holm's correction is over each basis's rows of this grid: {named}. `results/README.md` "
        "corrects the paper's claims over its own families, across both grids, so a comparison's "
        "Holm p there can differ from this page's."
    )


COMPARISON_HEADERS = [
    "task",
    "treatment",
    "control",
    "compared at equal",
    "at",
    "treatment",
    "control",
    "difference",
    "relative",
    f"{CONFIDENCE:.0%} CI",
    "p (Welch)",
    "p (Holm)",
]


def _comparison_row(c: Comparison) -> list[str]:
    """One row of `COMPARISON_HEADERS` (a star where Holm's p is below ALPHA)."""
    return [
        c.task.removeprefix("Multi"),
        c.treatment,
        c.control,
        c.basis,
        f"{c.at:,}",
        f"{c.treatment_mean:.0f}",
        f"{c.control_mean:.0f}",
        f"{c.difference:+.0f}",
        f"{100 * c.relative:+.1f} %",
        f"[{c.ci_low:+.0f}, {c.ci_high:+.0f}]",
        f"{c.p_value:.3g}",
        f"{c.p_holm:.3g}" + (" *" if c.p_holm < ALPHA else ""),
    ]


def stats_markdown(finals: list[CellResult]) -> str:
    """The statistics of one grid's finished cells `finals` as markdown (empty when it has nothing to compare)."""
    found, iqm = comparisons(finals), normalized_iqm(finals)
    parts = []
    if found:
        parts.append(_families(found))
        parts.append(tabulate([_comparison_row(c) for c in found], COMPARISON_HEADERS, tablefmt="github"))
    if iqm:
        keys = [(f.task, f.variant) for f in finals]
        rows = [[v, f"{m:.3f}", f"[{lo:.3f}, {hi:.3f}]", iqm_tasks(keys, v)] for v, (m, lo, hi) in iqm.items()]
        parts.append(
            "IQM over tasks and seeds of the final return / the task's SA mean (rows comparable where "
            "their tasks are the same):\n\n"
            + tabulate(rows, ["variant", "IQM", f"{CONFIDENCE:.0%} CI (stratified bootstrap)", "tasks"], tablefmt="github")
        )
    return "\n\n".join(parts)
