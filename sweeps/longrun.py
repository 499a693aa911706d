"""The main claim at 5x the budget (`results/long/long.md`), beside the `table` grid's 1M-step cells.

The `long` grid trains 3A-Sh-Decent, its Comp and its Noi for 5,120,000 env steps, the cpu preset
otherwise, its learning rate annealed over the whole run. Every claim of `results/README.md`
whose two variants it trains (Comp against Decent and against Noi, Noi against Decent; on Hopper
no improvement) is tested twice on the primary endpoint (each seed's mean over the last tenth of
its evaluations): on the run cut at 1,024,000 env steps (its evaluations up to there) and at its
end. The verdicts are the results page's (`claims.verdict_of`: Welch's two-sided test, and the
one-sided test that rules out the paper's effect), Holm-corrected over each budget's tests; the
95 % CI is a percentile bootstrap of the difference (`stats.compare`), which with 10 seeds a cell
is somewhat narrower than Welch's test, so it can exclude 0 where Welch's p is above 0.05. Beside
the cut run's effect is the `table` grid's, from its cells of 1,024,000 steps on the same endpoint:
the two need not agree, since at that point the long run's learning rate is still 80 % of its
start where the table's has annealed to zero. Each cell is still rising at its end when its seeds'
last fifth of evaluations beats the fifth before (`stats.trend`, one-sided paired t-test). Each
cell's final policies also run in Gymnasium's own v5 env (`sweeps.gym_eval`), whose integrator is
not always the one they trained under (docs/physics.md). The share of their return they keep
there, beside the `table` cell's at 1,024,000 steps and beside the share they keep with only its
integrator set to the one they trained under (its solver options stay Gymnasium's), tells the
integrator's part of the loss from the rest (reset states, code). Each pair's difference there,
beside the same final policies' difference in our evaluation, shows whether the gap depends on
the physics; it is descriptive, the verdicts are the tests' above.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from tabulate import tabulate

from mjx_race.atomic import atomic_path, write_atomic
from mjx_race.tasks import TASKS
from sweeps import claims, report, stats
from sweeps.records import CellResult, cached_evaluation, evaluations, final_evaluations
from sweeps.report import plt  # pyplot on the Agg backend that `report` selects
from sweeps.text import task_names

LONG_FILE = "long.md"
CUT_STEPS = 1_024_000  # the `table` grid's budget: where the long run is cut for the first test
MAIN_PAIR = ("3A-Sh-Decent-Comp", "3A-Sh-Decent")  # the main claim's treatment and control here
KEEPS = 0.9  # a seed keeps its return in Gymnasium's env at this share of our evaluation's or more


@dataclasses.dataclass(frozen=True)
class LongTest:
    """One claim on one task at one budget of the long run."""

    claim: claims.Claim
    task: str
    env_steps: int
    """The budget: the run cut there (CUT_STEPS) or its end."""
    comparison: dict
    """`stats.compare` of the treatment's seeds against the control's."""
    p_holm: float
    """Welch's p, Holm-corrected over the budget's tests."""
    p_ruled_out: float | None
    """`claims.ruled_out_p` of the paper's effect, Holm-corrected over the budget's tests that have
    one; None where the claim has none to rule out."""
    table_relative: float | None
    """At CUT_STEPS: the `table` grid's relative effect on the same endpoint; None at the end, or
    where its cells have not run."""

    @property
    def verdict(self) -> str:
        return claims.verdict_of(self.claim, self.comparison["difference"], self.p_holm, self.p_ruled_out)


def _finished(folder: str) -> bool:
    return os.path.exists(os.path.join(folder, "final.json"))


def _table_relative(table_root: str, claim: claims.Claim, task: str) -> float | None:
    folders = [os.path.join(table_root, f"{task}__{v}") for v in (claim.treatment, claim.control)]
    if not all(map(_finished, folders)):
        return None
    treatment, control = (stats.primary_returns(f).mean() for f in folders)
    return float(treatment / control - 1)


def _pairs(folders: dict[tuple[str, str], str]) -> list[tuple[claims.Claim, str]]:
    """The (claim, task) pairs whose two cells the long grid has finished, in the page's order."""
    return [
        (claim, task)
        for claim in claims.CLAIMS
        for task in claim.tasks
        if (task, claim.treatment) in folders and (task, claim.control) in folders
    ]


def _budget_tests(folders: dict[tuple[str, str], str], table_root: str, budget: int) -> list[LongTest]:
    """The testable claims on the long cells cut at `budget` env steps, Holm-corrected over them."""
    pairs = _pairs(folders)
    scores = [_scores(folders, claim, task, budget) for claim, task in pairs]
    compared = [stats.compare(treatment, control) for treatment, control in scores]
    welch = stats.holm_p({i: c["p_value"] for i, c in enumerate(compared)})
    gains = {i: claims.paper_effect(claim, task) for i, (claim, task) in enumerate(pairs)}
    ruled = {i: claims.ruled_out_p(*scores[i], g) for i, g in gains.items() if g is not None and g > 0}
    ruled_holm = stats.holm_p({i: p for i, p in ruled.items() if p is not None})
    return [
        LongTest(
            claim,
            task,
            budget,
            compared[i],
            welch[i],
            ruled_holm.get(i),
            _table_relative(table_root, claim, task) if budget == CUT_STEPS else None,
        )
        for i, (claim, task) in enumerate(pairs)
    ]


def _scores(folders: dict[tuple[str, str], str], claim: claims.Claim, task: str, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """([S] treatment, [S] control): the primary endpoint of the two cells cut at `budget`."""
    treatment, control = (stats.primary_returns(folders[task, v], until=budget) for v in (claim.treatment, claim.control))
    return treatment, control


def long_tests(folders: dict[tuple[str, str], str], table_root: str, end_steps: int) -> list[LongTest]:
    """Every testable claim at CUT_STEPS and at `end_steps`, from the finished long cells
    `folders` ({(task, variant): folder}), Holm-corrected per budget."""
    return [t for budget in (CUT_STEPS, end_steps) for t in _budget_tests(folders, table_root, budget)]


def _percent(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:+.1f} %"


def tests_markdown(found: list[LongTest]) -> str:
    rows = [
        [
            t.claim.text.split(" (")[0],
            t.task.removeprefix("Multi"),
            f"{t.claim.treatment} vs {t.claim.control}",
            f"{t.env_steps:,}",
            f"{t.comparison['treatment_mean']:.0f} vs {t.comparison['control_mean']:.0f}",
            f"{t.comparison['difference']:+.0f} ({_percent(t.comparison['relative'])})",
            f"[{t.comparison['ci_low']:+.0f}, {t.comparison['ci_high']:+.0f}]",
            f"{t.p_holm:.3g}",
            "-" if t.p_ruled_out is None else f"{t.p_ruled_out:.3g}",
            f"**{t.verdict}**",
            _percent(t.table_relative) if t.env_steps == CUT_STEPS else "",
        ]
        for t in found
    ]
    headers = [
        "claim",
        "task",
        "treatment vs control",
        "env steps",
        "means",
        "difference (relative)",
        "95 % CI",
        "p (Holm)",
        "ruled-out p (Holm)",
        "verdict",
        "table's effect (1M cells)",
    ]
    return tabulate(rows, headers, tablefmt="github") if rows else "No pair of the grid's cells has finished yet."


def trends_markdown(folders: dict[tuple[str, str], str]) -> str:
    rows = []
    for (task, variant), folder in folders.items():
        t = stats.trend(folder)
        rows.append(
            [
                task.removeprefix("Multi"),
                variant,
                f"{t.first_update}-{t.last_update}",
                f"{t.before:.0f} -> {t.after:.0f} ({_percent(t.relative)})",
                f"{t.rising} of {t.seeds}",
                f"{t.p_value:.3g}",
                "yes" if t.still_rising else "no",
            ]
        )
    headers = [
        "task",
        "cell",
        "last window (updates)",
        "return, the window before -> the last",
        "seeds rising",
        "p",
        "still rising",
    ]
    return tabulate(rows, headers, tablefmt="github") if rows else "No cell of the grid has finished yet."


def _gym_evaluation(folder: str, integrator: str | None = None) -> dict | None:
    """The finished cell's fresh Gymnasium evaluation of its final policies (under `integrator`,
    None: Gymnasium's own), or None."""
    return cached_evaluation(folder, "gym", final_evaluations(folder)[0], integrator=integrator)


def trained_integrator(cell: CellResult) -> str | None:
    """The integrator the cell trained under where it is not Gymnasium's own, else None."""
    trained = (cell.physics or {}).get("integrator")
    return trained if trained != TASKS[cell.task].gymnasium_physics.integrator else None


def _kept(gym: dict | None) -> str:
    """A Gymnasium evaluation's share of our return, and how many seeds keep KEEPS of theirs."""
    if gym is None:
        return "-"
    seeds = gym["ratio_per_seed"]
    return f"{gym['ratio']:.2f} ({sum(r >= KEEPS for r in seeds)} of {len(seeds)})"


def transfer_markdown(finals: list[CellResult], table_root: str) -> str:
    """Per long cell: its final policies' return in Gymnasium's env against ours, the share kept
    (and how many seeds keep KEEPS of theirs) beside the table cell's, and the integrators."""
    rows = []
    for f in finals:
        table_cell = os.path.join(table_root, f"{f.task}__{f.variant}")
        gym = _gym_evaluation(f.folder)
        table = _gym_evaluation(table_cell) if _finished(table_cell) else None
        trained, other = (f.physics or {}).get("integrator"), trained_integrator(f)
        if trained is None:  # a record that predates its physics options
            under_trained = "?"
        else:
            under_trained = _kept(_gym_evaluation(f.folder, other)) if other else "(the same)"
        rows.append(
            [
                f.task.removeprefix("Multi"),
                f.variant,
                "-" if gym is None else f"{gym['our_return_mean']:.0f} -> {gym['gym_return_mean']:.0f}",
                _kept(gym),
                _kept(table),
                f"{trained or '?'} / {TASKS[f.task].gymnasium_physics.integrator}",
                under_trained,
            ]
        )
    headers = [
        "task",
        "cell",
        "return, ours -> Gymnasium's",
        f"Gymnasium's / ours (seeds at {KEEPS:.0%} or more)",
        "the table's 1M cell's",
        "integrator, trained / Gymnasium's",
        "Gymnasium's / ours, its integrator set to the trained one",
    ]
    return tabulate(rows, headers, tablefmt="github") if rows else "No cell of the grid has finished yet."


def _difference(c: dict) -> str:
    """A `stats.compare` result as difference (relative) [95 % CI]."""
    return f"{c['difference']:+.0f} ({_percent(c['relative'])}) [{c['ci_low']:+.0f}, {c['ci_high']:+.0f}]"


def gym_pairs_markdown(folders: dict[tuple[str, str], str]) -> str:
    """Each testable pair's difference between the final policies, in our final evaluation and in
    Gymnasium's env (`gym_eval`'s per-seed means of both), with bootstrap CIs; pairs not both
    evaluated there are left out. Descriptive: the verdicts are the tests' above, on our endpoint."""
    rows = []
    for claim, task in _pairs(folders):
        treatment, control = (_gym_evaluation(folders[task, v]) for v in (claim.treatment, claim.control))
        if treatment is None or control is None:
            continue
        ours, theirs = (
            stats.compare(np.asarray(treatment[key]), np.asarray(control[key])) for key in ("our_return", "gym_return")
        )
        rows.append([task.removeprefix("Multi"), f"{claim.treatment} vs {claim.control}", _difference(ours), _difference(theirs)])
    headers = [
        "task",
        "treatment vs control",
        "final policies' difference, ours (a fresh evaluation, not the primary endpoint; 95 % CI)",
        "in Gymnasium's env",
    ]
    return tabulate(rows, headers, tablefmt="github") if rows else "No pair of the grid's cells is evaluated in Gymnasium yet."


TABLE_COLOUR = "0.55"  # the table grid's 1M-step curves: grey, in their variant's line style


def plot_task(long_root: str, table_root: str, task: str, variants: list[str]) -> str:
    """`long_root/long_TASK.png`: the task's long cells (mean over seeds, shaded +- std) and the
    table grid's 1M-step cells of the same variants (their means, grey) against env steps."""
    fig, ax = plt.subplots(figsize=(7, 4))
    others: dict[str, str] = {}
    for variant in variants:
        style = report.line_style(variant, others)
        x, y = report.curve_of(evaluations(os.path.join(long_root, f"{task}__{variant}")), "env_steps")
        ax.plot(x, y.mean(1), label=variant, **style)
        ax.fill_between(x, y.mean(1) - y.std(1), y.mean(1) + y.std(1), alpha=report.BAND_ALPHA, color=style["color"])
        table = os.path.join(table_root, f"{task}__{variant}")
        if _finished(table):
            x, y = report.curve_of(evaluations(table), "env_steps")
            ax.plot(x, y.mean(1), label=f"{variant} (table)", color=TABLE_COLOUR, linestyle=style["linestyle"])
    ax.axvline(CUT_STEPS, color=TABLE_COLOUR, linewidth=0.8)
    ax.set(xlabel=report.X_AXES["env_steps"], ylabel="evaluation return (alone)", title=task)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize="small")
    fig.tight_layout()
    path = os.path.join(long_root, f"long_{task}.png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return path


def status_sentence(finals: list[CellResult], cells: int) -> str:
    """How many of the grid's `cells` have run (`finals`), on which tasks, and on which of the tasks
    the paper sees a gain on the main claim (Comp against Decent) is tested."""
    tasks = list(dict.fromkeys(f.task for f in finals))
    finite = {(f.task, f.variant) for f in finals if f.finite}
    tested = [t for t in claims.IMPROVED_TASKS if all((t, v) in finite for v in MAIN_PAIR)]
    failed = len(finals) - len(finite)
    ran = (
        f"{len(finals)} of the grid's {cells} cells have run"
        + (f" ({task_names(tasks)})" if tasks else "")
        + (f", {failed} of them with NaN, which test nothing" if failed else "")
    )
    where = task_names(tested) if tested else "none of them yet"
    return (
        f"{ran}. The main claim ({MAIN_PAIR[0]} beats {MAIN_PAIR[1]} on {task_names(claims.IMPROVED_TASKS)}, "
        f"where the paper sees a gain) is tested here once a task's two cells have run: on {where}."
    )


def write_long(long_root: str, table_root: str, finals: list[CellResult], cells: int) -> str:
    """Writes long_root/LONG_FILE (and a plot per task) from the grid's finished cells `finals`,
    of its `cells`; returns its path."""
    folders = {(f.task, f.variant): f.folder for f in finals if f.finite}  # a run that produced NaN tests nothing
    end = max((f.env_steps for f in finals), default=CUT_STEPS)
    plots = [
        plot_task(long_root, table_root, task, [v for t, v in folders if t == task])
        for task in dict.fromkeys(t for t, _ in folders)
    ]
    text = "\n\n".join(
        [
            "# The main claim at 5x the budget",
            status_sentence(finals, cells),
            " ".join(__doc__.split("\n\n", 1)[1].split()),
            f"## Claim tests at {CUT_STEPS:,} env steps and at the end",
            tests_markdown(long_tests(folders, table_root, end)),
            "## Still rising at the end?",
            trends_markdown(folders),
            "## In Gymnasium's own env",
            transfer_markdown([f for f in finals if f.finite], table_root),
            gym_pairs_markdown(folders),
            "## Learning curves",
            "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in plots),
        ]
    )
    path = os.path.join(long_root, LONG_FILE)
    write_atomic(path, text + "\n")
    return path
