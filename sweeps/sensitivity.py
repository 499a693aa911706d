"""How much results/README.md's verdicts hang on its choices: each claim test again under
alternatives that each change one choice of the page's test, every alternative Holm-corrected
over the file's families as the page's own test is (`docs/methods.md` says why each).

A verdict is robust where it is the same under every alternative that applies to its test, and
fragile where one differs. Also how alike paired cells' seeds are: seed s of every cell of a
shape trains from the same key (`sweeps.runner.SEED_ROOT`), so two cells' seed s share their
initial parameters and resets.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Callable

import numpy as np
from scipy import stats as sps
from tabulate import tabulate

from sweeps import claims, stats
from sweeps.records import evaluations, final_evaluations
from sweeps.report import PAPER_MAX_RACERS, paper_numbers, paper_setting
from sweeps.variants import parse

PAPER_SEEDS = 10  # the paper's Experiments: "the average of over 10 trials using random seeds"
RACERS_FILE = "racer_eval.json"  # `sweeps.racer_eval`: each racer's policy of an Sp cell alone
METHODS_LINK = "../docs/methods.md"  # relative to results/README.md


@dataclasses.dataclass(frozen=True)
class Evidence:
    """One test's numbers under one alternative, before Holm's correction."""

    difference: float
    """The treatment's mean minus the control's."""
    p_value: float
    """Of "the means differ", two-sided."""
    p_ruled_out: float | None
    """Of "the treatment is below the paper's effect over the control", one-sided; None where the
    claim has no effect to rule out."""


@dataclasses.dataclass(frozen=True)
class Verdict:
    """A test's verdict under one alternative, with the Holm p's it rests on."""

    verdict: str
    p_holm: float
    p_ruled_out: float | None


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """One of the page's tests under every alternative (ALTERNATIVES' order)."""

    test: claims.Test
    verdicts: tuple[Verdict | None, ...]
    """None where the alternative does not apply to the test."""

    @property
    def robust(self) -> bool:
        """The same verdict under every alternative that applies."""
        return len({v.verdict for v in self.verdicts if v is not None}) == 1


Scores = Callable[[str], np.ndarray]  # a cell's folder -> [S] its seeds' scores


def _scores(
    cells: claims.Cells, claim: claims.Claim, task: str, read: Scores = stats.seed_returns
) -> tuple[np.ndarray, np.ndarray]:
    """([S] treatment, [S] control): the two cells' seeds as `read` scores them."""
    return read(cells[task, claim.treatment].folder), read(cells[task, claim.control].folder)


def _gain(claim: claims.Claim, task: str) -> float | None:
    """The paper's effect the ruled-out test needs, where it is a gain (as the page tests it)."""
    effect = claims.paper_effect(claim, task)
    return effect if effect is not None and effect > 0 else None


def _welch(treat: np.ndarray, ctrl: np.ndarray, gain: float | None) -> Evidence:
    """The page's own tests (Welch, two-sided; `claims.ruled_out_p`) of these scores."""
    ruled = claims.ruled_out_p(treat, ctrl, gain) if gain is not None else None
    return Evidence(float(treat.mean() - ctrl.mean()), float(sps.ttest_ind(treat, ctrl, equal_var=False).pvalue), ruled)


def last_evaluation(cells: claims.Cells, claim: claims.Claim, task: str) -> Evidence:
    """(a) The page's: each seed's last evaluation."""
    return _welch(*_scores(cells, claim, task), _gain(claim, task))


def primary_endpoint(cells: claims.Cells, claim: claims.Claim, task: str) -> Evidence:
    """(b) Each seed's mean over its last tenth of evaluations (`stats.primary_returns`)."""
    return _welch(*_scores(cells, claim, task, stats.primary_returns), _gain(claim, task))


def permutation(cells: claims.Cells, claim: claims.Claim, task: str) -> Evidence:
    """(c) Both tests by permuting the seeds' labels (`stats.permutation_p`) instead of Welch's t;
    the ruled-out test permutes the treatment against the control scaled by 1 + the effect."""
    treat, ctrl = _scores(cells, claim, task)
    gain = _gain(claim, task)
    ruled = (
        stats.permutation_p(treat, (1 + gain) * ctrl, "less") if gain is not None and ctrl.mean() > 0 else None
    )  # as `ruled_out_p`: no ratio of a mean <= 0
    return Evidence(float(treat.mean() - ctrl.mean()), stats.permutation_p(treat, ctrl), ruled)


@dataclasses.dataclass(frozen=True)
class Summary:
    """A cell's mean and std over its seeds (ddof 1) and their count."""

    mean: float
    std: float
    seeds: int

    @classmethod
    def of(cls, scores: np.ndarray) -> Summary:
        return cls(float(scores.mean()), float(scores.std(ddof=1)), len(scores))


def paper_cells(claim: claims.Claim, task: str) -> tuple[Summary, Summary] | None:
    """The paper's table's (treatment, control) whose ratio is the effect the claim needs ruled
    out on `task` (for a margin, those of the task giving it); None where a number or std is missing."""
    source = task
    if claim.margin_over:
        gains = {t: g for t in claim.margin_over if (g := claims.table_effect(claim, t)) is not None}
        source = min(gains, key=gains.__getitem__)
    paper = paper_numbers()
    summaries = []
    for v in (claim.treatment, claim.control):
        row = paper.get((source.removeprefix("Multi"), paper_setting(v), parse(v).num_racers))
        if not (row and row[0] and row[1]):
            return None
        summaries.append(Summary(float(row[0]), float(row[1]), PAPER_SEEDS))
    return summaries[0], summaries[1]


def spread_ruled_out_p(treat: Summary, ctrl: Summary, paper_treat: Summary, paper_ctrl: Summary) -> float | None:
    """One-sided p of "our log ratio of means is below the paper's", both ratios uncertain: the
    delta method's variance of a log mean, std^2 / (seeds x mean^2), summed over the four means,
    on the Welch-Satterthwaite degrees of freedom of those four terms. None for a mean <= 0."""
    means = [treat, ctrl, paper_treat, paper_ctrl]
    if min(m.mean for m in means) <= 0:
        return None
    terms = np.array([m.std**2 / (m.seeds * m.mean**2) for m in means])
    if terms.sum() == 0:
        return None
    df = terms.sum() ** 2 / np.sum(terms**2 / np.array([m.seeds - 1 for m in means]))
    gap = np.log(treat.mean / ctrl.mean) - np.log(paper_treat.mean / paper_ctrl.mean)
    return float(sps.t.cdf(gap / np.sqrt(terms.sum()), df))


def papers_spread(cells: claims.Cells, claim: claims.Claim, task: str) -> Evidence | None:
    """(d) The ruled-out test with the paper's own uncertainty (`spread_ruled_out_p`); applies
    where the page rules out an effect and the paper's table gives both stds."""
    base, paper = last_evaluation(cells, claim, task), paper_cells(claim, task)
    if base.p_ruled_out is None or paper is None:
        return None
    treat, ctrl = map(Summary.of, _scores(cells, claim, task))
    p = spread_ruled_out_p(treat, ctrl, *paper)
    return dataclasses.replace(base, p_ruled_out=p) if p is not None else None


def racers_mean(folder: str) -> np.ndarray | None:
    """[S] each seed's mean over its racers' policies alone (`sweeps.racer_eval`'s record, where
    it is of the cell's last evaluated update), else None."""
    path = os.path.join(folder, RACERS_FILE)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        record = json.load(f)
    if record.get("update") != final_evaluations(folder)[0]:
        return None
    return np.asarray(record["racer_return"], dtype=float).mean(axis=1)  # [S, N] -> [S]


def mean_over_racers(cells: claims.Cells, claim: claims.Claim, task: str) -> Evidence | None:
    """(e) An Sp cell scored by the mean over its racers' policies, not racer 0's; applies where a
    cell of the test is Sp and has that record."""
    separate = [v for v in (claim.treatment, claim.control) if parse(v).policy_sharing == "separate"]
    means: dict[str, np.ndarray] = {}  # folder of an Sp cell -> its racers' mean
    for v in separate:
        scores = racers_mean(cells[task, v].folder)
        if scores is None:
            return None
        means[cells[task, v].folder] = scores
    if not means:
        return None

    def read(folder: str) -> np.ndarray:
        return means[folder] if folder in means else stats.seed_returns(folder)

    return _welch(*_scores(cells, claim, task, read), _gain(claim, task))


@dataclasses.dataclass(frozen=True)
class Alternative:
    name: str
    evidence: Callable[[claims.Cells, claims.Claim, str], Evidence | None]


ALTERNATIVES = (
    Alternative("(a) last evaluation (the page's)", last_evaluation),
    Alternative(f"(b) primary endpoint (last {100 * stats.PRIMARY_SHARE:.0f} % of evaluations)", primary_endpoint),
    Alternative("(c) permutation tests", permutation),
    Alternative("(d) ruled out with the paper's spread", papers_spread),
    Alternative("(e) Sp: mean over racers", mean_over_racers),
)


def _holm_verdicts(found: list[claims.Test], evidence: list[Evidence]) -> list[Verdict]:
    """Each test's verdict from `evidence` (aligned with `found`), Holm-corrected over the file
    per family as `claims.tests` corrects: the two-sided tests, and the ruled-out tests."""
    two_sided = stats.holm_p({i: e.p_value for i, e in enumerate(evidence)})
    ruled = stats.holm_p({i: e.p_ruled_out for i, e in enumerate(evidence) if e.p_ruled_out is not None})
    return [
        Verdict(claims.verdict_of(t.claim, e.difference, two_sided[i], ruled.get(i)), two_sided[i], ruled.get(i))
        for i, (t, e) in enumerate(zip(found, evidence))
    ]


def sensitivity(cells: claims.Cells, found: list[claims.Test]) -> list[Sensitivity]:
    """Each of `found` (`claims.tests(cells)`) under every alternative. Where one does not apply
    to a test, that test's own numbers (a) stand in its family, so each family is the page's."""
    base = [last_evaluation(cells, t.claim, t.env_steps.task) for t in found]
    columns = []
    for alternative in ALTERNATIVES:
        got = [alternative.evidence(cells, t.claim, t.env_steps.task) for t in found]
        verdicts = _holm_verdicts(found, [g if g is not None else b for g, b in zip(got, base)])
        columns.append([v if g is not None else None for v, g in zip(verdicts, got)])
    return [Sensitivity(t, tuple(column[i] for column in columns)) for i, t in enumerate(found)]


def robustness(s: Sensitivity) -> str:
    return "robust" if s.robust else "fragile"


def _cell(v: Verdict | None) -> str:
    """ "**not supported** (0.012; 0.048)": the verdict, the Holm p of the two-sided test and,
    where there is one, of the ruled-out test."""
    if v is None:
        return "-"
    ruled = f"; {v.p_ruled_out:.2g}" if v.p_ruled_out is not None else ""
    return f"{v.verdict} ({v.p_holm:.2g}{ruled})"


def sensitivity_table(found: list[Sensitivity]) -> str:
    rows = [
        [
            s.test.env_steps.task.removeprefix("Multi"),
            f"{s.test.claim.treatment} vs {s.test.claim.control}",
            *map(_cell, s.verdicts),
            f"**{robustness(s)}**",
        ]
        for s in found
    ]
    return tabulate(
        rows,
        ["task", "treatment vs control", *(a.name for a in ALTERNATIVES), "verdict"],
        tablefmt="github",
        disable_numparse=True,
    )


def primary_sentence(cells: claims.Cells) -> str:
    """What the primary endpoint averages in these cells: "the last 3 of its 25 evaluations"."""
    counts = sorted({len({r["update"] for r in evaluations(c.folder)}) for c in cells.values()})
    named = ", ".join(f"the last {stats.primary_count(n)} of {n}" for n in counts)
    configs = [c.config for c in cells.values()]
    each = sorted({n for c in configs if (n := c.get("eval_episodes")) is not None})
    last = sorted({n for c in configs if (n := c.get("final_eval_episodes") or c.get("eval_episodes")) is not None})
    return (
        f"The primary endpoint ([methods]({METHODS_LINK})): each seed's mean evaluation return over the last "
        f"{100 * stats.PRIMARY_SHARE:.0f} % of its evaluations ({named} here; `sweeps.stats.primary_returns`). "
        f"Episodes per evaluation in these cells: {', '.join(map(str, each))} (`PPOConfig.eval_episodes`), "
        f"{', '.join(map(str, last))} in the last one (`final_eval_episodes`; a cell recording more uses them)."
    )


def _robust_claims(found: list[Sensitivity], verdict: str) -> list[str]:
    """ "treatment vs control on Ant, Walker2d" for each claim with a robust `verdict`, file order."""
    out = []
    for claim in claims.CLAIMS:
        tasks = [
            s.test.env_steps.task.removeprefix("Multi")
            for s in found
            if s.test.claim is claim and s.robust and s.test.verdict == verdict
        ]
        if tasks:
            out.append(f"{claim.treatment} vs {claim.control} on {', '.join(tasks)}")
    return out


def headline(found: list[Sensitivity]) -> str:
    """ "In short"'s first line: only the verdicts that hold under every alternative."""
    robust = sum(s.robust for s in found)
    parts = [f"{v} ({'; '.join(names)})" for v in ("not supported", "supported") if (names := _robust_claims(found, v))]
    return (
        f"- **What holds under every alternative** ({robust} of {len(found)} verdicts are robust, "
        f'{len(found) - robust} fragile; below, "How much the verdicts hang on the choices"): '
        + ("; ".join(parts) if parts else "no verdict other than inconclusive")
        + "."
    )


@dataclasses.dataclass(frozen=True)
class Pairing:
    """How alike two cells' seed s are: Pearson's r over seeds of their last evaluations."""

    task: str
    racers: int
    r: float
    p_value: float  # scipy's, two-sided, unadjusted


def pairings(cells: claims.Cells) -> list[Pairing]:
    """Comp against Decent, per table task and N >= 2 where both cells finished with as many seeds."""
    out = []
    for task in claims.TABLE_TASKS:
        for n in range(2, PAPER_MAX_RACERS + 1):
            keys = [(task, f"{n}A-Sh-Decent-Comp"), (task, f"{n}A-Sh-Decent")]
            if all(k in cells for k in keys):
                comp, decent = (stats.seed_returns(cells[k].folder) for k in keys)
                if len(comp) == len(decent) >= 3:
                    result = sps.pearsonr(comp, decent)
                    out.append(Pairing(task, n, float(result.statistic), float(result.pvalue)))
    return out


def pairing_sentence(found: list[Pairing]) -> str:
    if not found:
        return "No task has both a Comp and a Decent cell yet."
    r = np.array([p.r for p in found])
    low = sum(p.p_value < stats.ALPHA for p in found)
    return (
        f"Seeds share keys across cells: seed s of every cell trains from the same key "
        f"(`sweeps.runner.SEED_ROOT`), so cells whose networks have the same shapes (the Comp, Decent and "
        f"Noi cells of a task and N) start seed s from the same initial parameters and resets. "
        f"The page's tests treat two cells' seeds as independent "
        f"samples. How alike they are: Pearson's r over seeds of Comp's last evaluations against Decent's, "
        f"per task and N, runs from {r.min():+.2f} to {r.max():+.2f} (median {np.median(r):+.2f}) over "
        f"{len(found)} pairs, {low} of them with p < {stats.ALPHA} (scipy's, unadjusted). A positive r would "
        f"make the unpaired tests conservative (a paired test would have more power), a negative r the reverse."
    )


def pairing_table(found: list[Pairing]) -> str:
    racers = sorted({p.racers for p in found})
    rows = [
        [
            task.removeprefix("Multi"),
            *(next((f"{p.r:+.2f}" for p in found if p.task == task and p.racers == n), "-") for n in racers),
        ]
        for task in dict.fromkeys(p.task for p in found)
    ]
    return tabulate(rows, ["task", *(f"r, {n}A" for n in racers)], tablefmt="github", disable_numparse=True)
