"""Across tasks, for results/README.md: each task's mean SA-normalised score per variant, and per
claim the treatment against the control pooled over the claim's tasks (difference of mean scores
and of IQMs, probability of improvement), each with a stratified-bootstrap CI (rliable: seeds
resampled within each task, so no task's share of the pool moves). `docs/methods.md` has why.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tabulate import tabulate

from sweeps import claims, stats
from sweeps.text import task_names
from sweeps.variants import parse

CONTRAST_RESAMPLES = 2_000  # a contrast's bootstrap (a Mann-Whitney U per task each, for the probability of
# improvement): rliable's own examples use 2,000


@dataclasses.dataclass(frozen=True)
class Interval:
    point: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{self.point:.3f} [{self.low:.3f}, {self.high:.3f}]"


def task_means(scores: np.ndarray) -> list[Interval]:
    """Each task's mean of `scores` ([seeds, tasks]), with its bootstrap CI over its own seeds."""
    from rliable import library as rly

    with stats.global_numpy_seed(stats.BOOTSTRAP_SEED):  # each estimate alone reproducible, as stats' IQM
        point, ci = rly.get_interval_estimates(
            {"x": scores}, lambda x: x.mean(axis=0), reps=stats.BOOTSTRAP_RESAMPLES, confidence_interval_size=stats.CONFIDENCE
        )
    return [Interval(float(p), float(lo), float(hi)) for p, lo, hi in zip(point["x"], *ci["x"])]


def _paired(treat: np.ndarray, ctrl: np.ndarray, func, reps: int) -> Interval:
    """func(treat, ctrl) ([seeds, tasks] each) with the CI of rliable's independent stratified
    bootstrap (each sample's seeds resampled within each task)."""
    from rliable import library as rly

    with stats.global_numpy_seed(stats.BOOTSTRAP_SEED):
        point, ci = rly.get_interval_estimates(
            {"x": [treat, ctrl]}, lambda x, y: np.array([func(x, y)]), reps=reps, confidence_interval_size=stats.CONFIDENCE
        )
    return Interval(float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0]))


@dataclasses.dataclass(frozen=True)
class Contrast:
    """A claim's treatment against its control over the tasks that have both and SA."""

    claim: claims.Claim
    tasks: tuple[str, ...]
    mean_difference: Interval
    """Mean over tasks of each task's mean score, the treatment's minus the control's."""
    iqm_difference: Interval
    improvement: Interval | None
    """rliable's probability of improvement, P(a treatment seed beats a control seed) averaged over
    tasks; only of competition against none (`is_competition`)."""


def normalised(cells: claims.Cells, variant: str, tasks: tuple[str, ...]) -> np.ndarray | None:
    """[seeds, tasks] each seed's final return / its task's SA mean, columns in `tasks`' order;
    None where the tasks' seed counts differ (rliable's bootstraps need a matrix)."""
    runs = [stats.seed_returns(cells[t, variant].folder) / cells[t, "SA"].eval_return_mean for t in tasks]
    return np.stack(runs, axis=1) if len({len(r) for r in runs}) == 1 else None


def _over_tasks(cells: claims.Cells, claim: claims.Claim) -> tuple[tuple[str, ...], np.ndarray | None, np.ndarray | None]:
    """(tasks, [seeds, tasks] treatment, [seeds, tasks] control) of normalised scores over the
    claim's tasks that have both cells and SA, columns alike (no such task: (), None, None)."""
    tasks = tuple(t for t in claim.tasks if all((t, v) in cells for v in (claim.treatment, claim.control, "SA")))
    if not tasks:
        return tasks, None, None
    return tasks, normalised(cells, claim.treatment, tasks), normalised(cells, claim.control, tasks)


def is_competition(claim: claims.Claim) -> bool:
    """Whether the claim is Comp against Decent at one N (the probability of improvement's pairs)."""
    treat, ctrl = parse(claim.treatment), parse(claim.control)
    return (treat.competition, ctrl.competition) == ("relative", "none") and dataclasses.replace(
        treat, competition="none"
    ) == ctrl


def contrasts(cells: claims.Cells) -> list[Contrast]:
    """`Contrast` of each claim (claims.CLAIMS) with a task to pool."""
    from rliable import metrics

    out = []
    for claim in claims.CLAIMS:
        tasks, treat, ctrl = _over_tasks(cells, claim)
        if not tasks or treat is None or ctrl is None or treat.shape[0] != ctrl.shape[0]:
            continue  # rliable's bootstraps need a [seeds, tasks] matrix of each
        mean = lambda x, y: x.mean(axis=0).mean() - y.mean(axis=0).mean()  # noqa: E731
        iqm = lambda x, y: metrics.aggregate_iqm(x) - metrics.aggregate_iqm(y)  # noqa: E731
        improvement = (
            _paired(treat, ctrl, metrics.probability_of_improvement, CONTRAST_RESAMPLES) if is_competition(claim) else None
        )
        out.append(
            Contrast(
                claim,
                tasks,
                _paired(treat, ctrl, mean, CONTRAST_RESAMPLES),
                _paired(treat, ctrl, iqm, CONTRAST_RESAMPLES),
                improvement,
            )
        )
    return out


def task_means_table(cells: claims.Cells) -> str:
    """A row per variant: its mean normalised score on each task with a CI ("-": no cell or no SA)."""
    keys = sorted(cells, key=claims.task_key)
    tasks = [t for t in dict.fromkeys(t for t, _ in keys) if (t, "SA") in cells]
    rows = []
    for variant in dict.fromkeys(v for _, v in keys):
        mine = tuple(t for t in tasks if (t, variant) in cells)
        scores = normalised(cells, variant, mine) if mine else None
        if scores is None:
            continue
        got = dict(zip(mine, task_means(scores)))
        rows.append([variant, *(str(got[t]) if t in got else "-" for t in tasks)])
    return tabulate(rows, ["variant", *(t.removeprefix("Multi") for t in tasks)], tablefmt="github", disable_numparse=True)


def contrasts_table(found: list[Contrast]) -> str:
    rows = [
        [
            f"{c.claim.treatment} vs {c.claim.control}",
            task_names(c.tasks),
            str(c.mean_difference),
            str(c.iqm_difference),
            str(c.improvement) if c.improvement else "-",
        ]
        for c in found
    ]
    return tabulate(
        rows,
        ["treatment vs control", "tasks", "difference of mean scores", "difference of IQMs", "probability of improvement"],
        tablefmt="github",
        disable_numparse=True,
    )
