"""The paper's claims as tests on a grid's finished cells: the claims, their effects in the
paper's table, the verdict rules and the Welch tests behind them (`sweeps.findings` writes the
page; `sweeps.sensitivity` and `sweeps.across` test the same claims under other choices).
The rules themselves are in `sweeps.findings`' docstring and docs/methods.md."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import stats as sps

from sweeps import stats
from sweeps.grids import PAPER_TABLE_TASKS
from sweeps.records import CellResult
from sweeps.report import paper_numbers, paper_setting
from sweeps.variants import parse

ALPHA = stats.ALPHA
TABLE_TASKS = PAPER_TABLE_TASKS
IMPROVED_TASKS = ("MultiAnt", "MultiWalker2d", "MultiHalfCheetah")  # where the paper sees a gain


@dataclasses.dataclass(frozen=True)
class Claim:
    """One statement of the paper, as comparisons of two cells per task."""

    text: str
    """The paper's statement (its section in brackets)."""
    treatment: str
    control: str
    tasks: tuple[str, ...]
    improves: bool = True
    """False for a claim of no improvement (Hopper's)."""
    margin_over: tuple[str, ...] = ()
    """For a claim of no improvement: the tasks whose smallest gain of the same treatment over
    the same control in the paper's table is the margin a test must rule out to support it.
    Empty: the effect to rule out is the paper's own on the task, from its table, where it has one."""


CLAIMS = (
    Claim(
        "Competition improves a shared 3-racer policy (Results; its text says about +13 % Ant, +16 % "
        "Walker2d, +11 % HalfCheetah, its table gives the effects tested)",
        "3A-Sh-Decent-Comp",
        "3A-Sh-Decent",
        IMPROVED_TASKS,
    ),
    Claim(
        "... but not on Hopper, whose potential is already explored (Results)",
        "3A-Sh-Decent-Comp",
        "3A-Sh-Decent",
        ("MultiHopper",),
        improves=False,
        margin_over=IMPROVED_TASKS,
    ),
    Claim(
        "Agents learn from the rivals' information, beyond what noise of its size gives (Learning from competition)",
        "3A-Sh-Decent-Comp",
        "3A-Sh-Decent-Noi",
        IMPROVED_TASKS,
    ),
    Claim(
        "Noise in that place already helps exploration (Learning from competition)",
        "3A-Sh-Decent-Noi",
        "3A-Sh-Decent",
        IMPROVED_TASKS,
    ),
    Claim(
        "Competition helps with 2 racers (Discussion: regardless of racer number, except Hopper)",
        "2A-Sh-Decent-Comp",
        "2A-Sh-Decent",
        IMPROVED_TASKS,
    ),
    Claim("... with 4 racers", "4A-Sh-Decent-Comp", "4A-Sh-Decent", IMPROVED_TASKS),
    Claim("... with 5 racers", "5A-Sh-Decent-Comp", "5A-Sh-Decent", IMPROVED_TASKS),
    Claim(
        "3 racers sharing a policy, without competition, beat one robot: more data (Results)",
        "3A-Sh-Decent",
        "SA",
        IMPROVED_TASKS,
    ),
    Claim(
        "A shared policy beats one policy per racer, on every task (Ablation)",
        "3A-Sh-Decent-Comp",
        "3A-Sp-Decent-Comp",
        TABLE_TASKS,
    ),
    Claim("A centralised critic input harms (Ablation)", "3A-Sh-Decent-Comp", "3A-Sh-Cent-Comp", TABLE_TASKS),
)


def table_effect(claim: Claim, task: str) -> float | None:
    """The relative effect of the claim's treatment over its control in the paper's table on
    `task`; None where the table has no number for either."""
    paper = paper_numbers()
    key = lambda v: (task.removeprefix("Multi"), paper_setting(v), parse(v).num_racers)  # noqa: E731
    treat, ctrl = paper.get(key(claim.treatment)), paper.get(key(claim.control))
    if not (treat and ctrl and treat[0] and ctrl[0]):
        return None
    return float(treat[0]) / float(ctrl[0]) - 1


def paper_effect(claim: Claim, task: str) -> float | None:
    """The relative effect the claim needs ruled out on `task` (see `Claim.margin_over`)."""
    if claim.margin_over:
        gains = [table_effect(claim, t) for t in claim.margin_over]
        return min(g for g in gains if g is not None)
    return table_effect(claim, task)


def claimed_effect(claim: Claim, task: str) -> float | None:
    """The paper's own gain for the claim on `task`: its table's effect where that is a gain the
    claim states; None for a margin (`Claim.margin_over`), an effect against the claim, or none."""
    effect = table_effect(claim, task)
    return effect if claim.improves and not claim.margin_over and effect is not None and effect > 0 else None


def verdict(claim: Claim, c: stats.Comparison, p_ruled_out: float | None) -> str:
    """`supported`, `not supported` or `inconclusive` (the module's docstring says when);
    `p_ruled_out`: `ruled_out_p` Holm-corrected, None where the claim has no effect to rule out."""
    return verdict_of(claim, c.difference, c.p_holm, p_ruled_out)


def verdict_of(claim: Claim, difference: float, p_holm: float, p_ruled_out: float | None) -> str:
    """`verdict` from its numbers alone: the treatment's mean minus the control's, the Holm p of
    their two-sided test, the Holm p of the ruled-out test (None: none)."""
    better, worse = p_holm < ALPHA and difference > 0, p_holm < ALPHA and difference < 0
    ruled_out = p_ruled_out is not None and p_ruled_out < ALPHA
    if not claim.improves:
        return "not supported" if better else "supported" if ruled_out else "inconclusive"
    return "supported" if better else "not supported" if worse or ruled_out else "inconclusive"


def ruled_out_p(treatment: np.ndarray, control: np.ndarray, effect: float) -> float | None:
    """One-sided Welch p of "the treatment's mean is below (1 + effect) x the control's": Welch's
    t-test of the treatment's seeds against the control's scaled by 1 + effect, so the control's
    spread counts as the effect's scale. None for a control mean <= 0, where a relative effect
    has no such reading."""
    if control.mean() <= 0:
        return None
    return float(sps.ttest_ind(treatment, (1 + effect) * control, equal_var=False, alternative="less").pvalue)


@dataclasses.dataclass(frozen=True)
class Test:
    """A claim on one task: final evaluations (equal env steps) and, where the cells' racer counts
    differ, curves at equal robot samples."""

    claim: Claim
    env_steps: stats.Comparison
    robot_samples: stats.Comparison | None
    """None where both cells have the same racers: then it is the env-steps comparison."""
    p_ruled_out: float | None = None
    """`ruled_out_p` of the paper's effect at equal env steps, Holm-corrected over the file's
    tests that have one; None where the claim has no effect to rule out."""

    @property
    def verdict(self) -> str:
        return verdict(self.claim, self.env_steps, self.p_ruled_out)


Cells = dict[tuple[str, str], CellResult]
"""The finished, finite cells a results page reads: {(task, variant name): the cell}."""


def _compare(task: str, treat: CellResult, ctrl: CellResult, basis: str) -> stats.Comparison:
    if basis == "env steps":
        at, returns = treat.env_steps, [stats.seed_returns(c.folder) for c in (treat, ctrl)]
    else:  # the fewer robot samples of the two: where both curves are known
        at = min(treat.robot_samples, ctrl.robot_samples)
        returns = [stats.seed_returns(c.folder, at) for c in (treat, ctrl)]
    return stats.Comparison(task, treat.variant, ctrl.variant, basis, at, **stats.compare(*returns))


def _holm_ruled_out(cells: Cells, pairs: list) -> dict[int, float]:
    """{index in `pairs`: Holm-corrected `ruled_out_p`} over the pairs whose paper's effect is a gain."""
    ruled = {}
    for i, (claim, task) in enumerate(pairs):
        effect = paper_effect(claim, task)
        if effect is not None and effect > 0:
            treatment, control = (stats.seed_returns(cells[task, v].folder) for v in (claim.treatment, claim.control))
            if (p := ruled_out_p(treatment, control, effect)) is not None:
                ruled[i] = p
    return stats.holm_p(ruled)


def tests(cells: Cells) -> list[Test]:
    """Every claim on every task whose two cells finished, Holm-corrected over the file per kind
    of test (the module's docstring)."""
    pairs = [
        (claim, task)
        for claim in CLAIMS
        for task in claim.tasks
        if (task, claim.treatment) in cells and (task, claim.control) in cells
    ]

    def compare(claim, task, basis):
        return _compare(task, cells[task, claim.treatment], cells[task, claim.control], basis)

    env = stats.holm([compare(claim, task, "env steps") for claim, task in pairs])
    differ = {
        i: (claim, task)
        for i, (claim, task) in enumerate(pairs)
        if parse(claim.treatment).num_racers != parse(claim.control).num_racers
    }
    robot = dict(zip(differ, stats.holm([compare(claim, task, "robot samples") for claim, task in differ.values()])))
    ruled = _holm_ruled_out(cells, pairs)
    return [Test(claim, e, robot.get(i), ruled.get(i)) for i, ((claim, _), e) in enumerate(zip(pairs, env))]


def task_key(key: tuple[str, str]) -> int:
    """Sort key of a (task, variant): by task in the paper's order (the sort is stable: each
    task's cells stay in run order)."""
    return PAPER_TABLE_TASKS.index(key[0]) if key[0] in PAPER_TABLE_TASKS else len(PAPER_TABLE_TASKS)
