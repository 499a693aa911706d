"""`results/README.md`: each claim of the paper with our verdict and the numbers behind it.

Written from the committed records of the `table` and `ablation` grids (`python -m sweep table`
and `python -m sweep ablation` rewrite it after their own report), so every number in it is
regenerated from `results/`. A claim is tested per task as "treatment beats control" on the final
evaluations of 10 seeds each (equal env steps, as the paper compares): Welch's t-test and a
bootstrap 95 % CI of the difference (`sweeps.stats.compare`; the CI is not adjusted for the
file's many tests, and a percentile bootstrap of 10 seeds a cell is somewhat narrower than
Welch's test, so it may exclude 0 where the Holm p, or even the unadjusted one, is above 0.05).
Where the two cells' racer counts differ (N racers against SA) the test is run again at equal
robot samples: the N-racer curve is read where it had as many robot samples as the other cell at
its end (each seed's, linearly between the two evaluations around that point), partway through
its own run, with fewer updates and its learning rate not yet annealed, so that test weighs data
together with update count and schedule. Where the counts are equal the two bases
are one comparison, and it is not repeated. A cell of one policy per racer (`Sp`) has as many
robot samples as its shared twin, but each of its N policies learns from 1/N of them: the
ablation's claim for a shared policy tests sharing and its data together, as the paper's does.

Each kind of test (better or worse at equal env steps; the paper's effect ruled out; at equal
robot samples) is its own Holm family over the file, held at 5 %. A verdict may come from either
of the first two (`not supported` on any claim; `supported` on Hopper's claim of no gain, from the
second, and on the others from the first), so its error rate over the file is at most 10 %.

Verdicts, per test:
- `supported`: the treatment is better, Holm p < 0.05;
- `not supported`: the treatment is worse (Holm p < 0.05), or its mean is below the control's
  times 1 + the effect the paper's table reports for that task (one-sided Welch test against the
  control's seeds so scaled, Holm p < 0.05: the paper's effect is ruled out at this budget);
- `inconclusive`: neither;
and for a claim of no improvement (Hopper's), `supported` where a margin gain is ruled out so
(the smallest gain the paper's table gives for the same comparison, with 3 racers, on Ant,
Walker2d and HalfCheetah; its own Hopper number is shown beside it), `not supported` where the
treatment is significantly better. An effect of the paper's table against the claim, and a claim
the paper shows only in figures, have no effect to rule out.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os

import numpy as np
from scipy import optimize
from scipy import stats as sps
from tabulate import tabulate

from mjx_race.atomic import write_atomic
from mjx_race.tasks import TASKS
from ppo.config import CPU_1M, PAPER
from sweeps import across, conclusion, reproduce, sensitivity, stats
from sweeps.claims import (
    ALPHA,
    CLAIMS,
    IMPROVED_TASKS,
    TABLE_TASKS,
    Cells,
    Claim,
    Test,
    claimed_effect,
    paper_effect,
    table_effect,
    task_key,
    tests,
)
from sweeps.records import CellResult, cached, evaluations
from sweeps.report import PAPER_MAX_RACERS, RACERS_FILE, X_AXES, curve_path, plot_racers, table_markdown
from sweeps.text import plural, task_names
from sweeps.variants import parse

FINDINGS_FILE = "README.md"


def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def _effect_cell(claim: Claim, task: str, p_ruled_out: float | None = None) -> str:
    """The paper's effect as the tables show it: a margin beside the paper's own number, an
    effect against the claim marked so; with the Holm p that ours is below it, where tested."""
    effect, table = paper_effect(claim, task), table_effect(claim, task)
    if effect is None:
        return "-"
    below = f" (p {p_ruled_out:.3g})" if p_ruled_out is not None else ""
    if claim.margin_over:
        own = f"; the paper's table here: {_pct(table)}" if table is not None else ""
        return f"margin {_pct(effect)}{below}{own}"
    if claim.improves and effect <= 0:
        return f"{_pct(effect)}, " + ("against the claim" if effect < 0 else "no gain")
    return _pct(effect) + below


def _robot_cell(t: Test) -> str:
    r = t.robot_samples
    if r is not None:
        return f"{_pct(r.relative)} at {r.at:,}, p {r.p_holm:.3g}"
    separate = [parse(v) for v in (t.claim.treatment, t.claim.control) if parse(v).policy_sharing == "separate"]
    if separate:  # the same racers' samples, split over N policies
        n = separate[0].num_racers
        return f"as at env steps (same racers, 1/{n} of them per policy of {separate[0].name})"
    return "as at env steps (same racers)"


def _claims_table(found: list[Test]) -> str:
    rows = []
    for t in found:
        e = t.env_steps
        rows.append(
            [
                t.claim.text,
                e.task.removeprefix("Multi"),
                f"{e.treatment} vs {e.control}",
                f"{e.treatment_mean:.0f} vs {e.control_mean:.0f}",
                f"{e.difference:+.0f} ({_pct(e.relative)})",
                f"[{e.ci_low:+.0f}, {e.ci_high:+.0f}]",
                f"{e.p_holm:.3g}",
                _effect_cell(t.claim, e.task, t.p_ruled_out),
                f"**{t.verdict}**",
                _robot_cell(t),
            ]
        )
    return tabulate(
        rows,
        [
            "claim (paper's section)",
            "task",
            "treatment vs control",
            "ours: means",
            "difference (relative)",
            "95 % CI (unadjusted)",
            "p (Holm)",
            "paper's effect (Holm p that ours is below it)",
            "verdict",
            "at equal robot samples (Holm p)",
        ],
        tablefmt="github",
    )


POWER = 0.8  # the power of the detectable-effect table
MIN_SEEDS = 2  # a two-sample t-test's fewest per sample
MAX_SEEDS = 10_000_000
MAX_SIZE = 100.0  # standard errors: beyond any detectable difference of two seeds or more
FEW_SEEDS = 5  # below it the power's approximation (sample stds for true ones) overstates it
POWER_NOTE = (
    f"How large a difference these seeds can tell apart: the smallest one the verdicts' test, "
    f"Welch's two-sided t-test at p < {ALPHA} (before Holm's correction, which asks for more), finds "
    f"with {100 * POWER:.0f} % power at the two cells' own spreads (noncentral t on the "
    f"Welch-Satterthwaite degrees of freedom, `sweeps.findings.welch_power`), and the seeds per cell "
    f"(both alike) it would need for the paper's effect: only where that is a gain the claim states; "
    f"for the margin Hopper's claim is tested by, the seeds to detect a gain of that size (the "
    f"one-sided test that rules the margin out at no true difference needs no more). The power is "
    f"approximate: it takes the cells' sample stds for the true ones (at each seed count, the "
    f"degrees of freedom those stds give), which overstates it below about {FEW_SEEDS} seeds per cell: "
    f"a count of seeds needed below that is marked as a floor. An "
    f"inconclusive verdict whose paper's effect is far below what the seeds can detect says only that: "
    f"more seeds, not more evidence against "
    f"the claim, would settle it. Stds here are over seeds with ddof 1, as the tests use."
)


@dataclasses.dataclass(frozen=True)
class Power:
    """What a test's seeds can detect (`power_of`)."""

    seeds: tuple[int, int]
    """(treatment, control)."""
    stds: tuple[float, float]
    """The two cells' standard deviations of their final returns over seeds (ddof 1)."""
    detectable: float
    """The difference they detect with POWER (`detectable_difference`)."""
    relative: float | None
    """detectable / |control mean|; None for a control mean of 0."""
    claimed: float | None
    """The paper's own gain for the claim (`claimed_effect`)."""
    needed: int | float | None
    """Seeds per cell for the effect tested (`paper_effect`) where it is a gain, else None; inf
    where even MAX_SEEDS fall short."""


def power_of(t: Test, cells: Cells) -> Power:
    e = t.env_steps
    treat, ctrl = (stats.seed_returns(cells[e.task, v].folder) for v in (e.treatment, e.control))
    seeds, stds = (len(treat), len(ctrl)), (float(treat.std(ddof=1)), float(ctrl.std(ddof=1)))
    detectable = detectable_difference(stds, seeds)
    effect = paper_effect(t.claim, e.task)
    needed = _seeds_needed(effect * abs(e.control_mean), stds) if effect is not None and effect > 0 else None
    relative = detectable / abs(e.control_mean) if e.control_mean and not np.isnan(detectable) else None
    return Power(seeds, stds, detectable, relative, claimed_effect(t.claim, e.task), needed)


def _power_row(t: Test, p: Power) -> list[str]:
    e = t.env_steps
    relative = f" ({100 * p.relative:.1f} %)" if p.relative is not None else ""
    return [
        e.task.removeprefix("Multi"),
        f"{e.treatment} vs {e.control}",
        f"{p.seeds[0]}, {p.seeds[1]}",
        f"{p.stds[0]:.0f}, {p.stds[1]:.0f}",
        "-" if np.isnan(p.detectable) else f"{p.detectable:.0f}{relative}",
        _effect_cell(t.claim, e.task),
        _needed_text(p.needed),
    ]


def _needed_text(needed: int | float | None) -> str:
    if needed is None:
        return "-"
    if needed == np.inf:
        return f"> {MAX_SEEDS:,}"
    return f"{needed} or more" if needed < FEW_SEEDS else f"{needed:,}"


def welch_power(difference: float, stds: tuple[float, float], seeds: tuple[int, int]) -> float:
    """Power of Welch's two-sided t-test at level ALPHA for a true difference of means
    `difference`, the two samples' standard deviations `stds` and sizes `seeds` (noncentral t on
    the Welch-Satterthwaite degrees of freedom, both tails)."""
    (s1, s2), (n, m) = stds, seeds
    if min(n, m) < MIN_SEEDS:
        return float("nan")
    v1, v2 = s1**2 / n, s2**2 / m
    if v1 + v2 == 0:
        return 1.0 if difference else ALPHA
    df = (v1 + v2) ** 2 / (v1**2 / (n - 1) + v2**2 / (m - 1))
    nc, critical = difference / np.sqrt(v1 + v2), sps.t.isf(ALPHA / 2, df)
    return float(sps.nct.sf(critical, df, nc) + sps.nct.sf(critical, df, -nc))


def detectable_difference(stds: tuple[float, float], seeds: tuple[int, int]) -> float:
    """The smallest difference of means that Welch's test (`welch_power`) detects with POWER."""
    se = float(np.sqrt(stds[0] ** 2 / seeds[0] + stds[1] ** 2 / seeds[1]))
    if min(seeds) < MIN_SEEDS:
        return float("nan")
    if se == 0:
        return 0.0
    return float(optimize.brentq(lambda d: welch_power(d, stds, seeds) - POWER, 0.0, MAX_SIZE * se))


def _seeds_needed(difference: float, stds: tuple[float, float]) -> int | float:
    """Seeds per cell (both cells alike) for POWER at `difference` with these `stds`: the least
    n >= MIN_SEEDS, by bisection on n (the power grows with it), or inf past MAX_SEEDS."""
    power = lambda n: welch_power(difference, stds, (n, n))  # noqa: E731
    low, high = MIN_SEEDS, MAX_SEEDS
    if power(high) < POWER:
        return np.inf
    while low < high:  # the least n in [low, high] with enough power
        mid = (low + high) // 2
        low, high = (low, mid) if power(mid) >= POWER else (mid + 1, high)
    return low


def _power_table(found: list[Test], powers: list[Power]) -> str:
    rows = [_power_row(t, p) for t, p in zip(found, powers)]
    return tabulate(
        rows,
        [
            "task",
            "treatment vs control",
            "seeds",
            "std (treatment, control)",
            f"detectable difference ({100 * POWER:.0f} % power)",
            "paper's effect",
            "seeds per cell for the paper's effect",
        ],
        tablefmt="github",
        disable_numparse=True,
    )


def _missing(cells: Cells) -> list[str]:
    """The claims' tasks still waiting for a cell."""
    out = []
    for claim in CLAIMS:
        waiting = [
            t.removeprefix("Multi") for t in claim.tasks if (t, claim.treatment) not in cells or (t, claim.control) not in cells
        ]
        if waiting:
            out.append(f"- {claim.text}: {claim.treatment} vs {claim.control} on {', '.join(waiting)}")
    return out


VARIANT_FIELDS = ("policy_sharing", "critic_input")  # PPOConfig fields a cell's variant sets (its name says them)


def _settings(cells: Cells) -> str:
    """What every cell ran with: the PPO preset's shape, where a task's cells depart from it and
    where it departs from the paper's, the physics per task, the devices."""
    finals = list(cells.values())
    cfg = finals[0].config
    physics = {
        f.task.removeprefix("Multi"): "{integrator} {solver} {iterations}/{ls_iterations}".format(**f.physics)
        + _gymnasium_integrator(f.task, f.physics["integrator"])
        for f in finals
        if f.physics is not None
    }
    devices = sorted({f.platform.get("devices", "?") for f in finals}, key=str)
    return (
        f"Every cell: the `cpu` preset (`ppo.config.CPU_1M`): {cfg['total_env_steps']:,} env steps, "
        f"{cfg['num_worlds']} worlds x {cfg['rollout_length']} steps per update, {cfg['num_minibatches']} "
        f"minibatches x {cfg['num_epochs']} epochs, Adam {cfg['learning_rate']:g} annealed"
        f"{_task_departures(finals)}; {finals[0].seeds} seeds per cell; backend "
        f"`{finals[0].env['backend']}`, JAX devices {', '.join(map(str, devices))}; physics (integrator, "
        "solver, iterations / line search): "
        + ", ".join(f"{t} {p}" for t, p in physics.items())
        + ". The runs read back refuse other settings (`sweeps/runner.check_settings`), so none of "
        "them mixes settings. " + _paper_departures(finals)
    )


def _gymnasium_integrator(task: str, integrator: str) -> str:
    """ " (Gymnasium v5: rk4, docs/physics.md)" where `task`'s cells trained under another integrator
    than Gymnasium's env has, else ""."""
    theirs = TASKS[task].gymnasium_physics.integrator
    return "" if integrator == theirs else f" (Gymnasium v5: {theirs}, docs/physics.md)"


def _task_departures(finals: list[CellResult]) -> str:
    """ ", and where cells differ from it: every cell gamma 0.9; Ant init_log_std -0.5", or "": the
    PPOConfig fields off the cpu preset that all cells share, then those a task's cells share and
    others lack (fields of the variant left out: the cell's name says them)."""
    preset = CPU_1M.to_record()

    def off(group):
        return {k: v for k, v in _shared_config(group).items() if k in preset and k not in VARIANT_FIELDS and preset[k] != v}

    every, by_task = off(finals), {}
    for task in dict.fromkeys(f.task for f in finals):
        mine = off([f for f in finals if f.task == task])
        by_task[task.removeprefix("Multi")] = {k: v for k, v in mine.items() if k not in every}
    named = ([f"every cell {_fields(every)}"] if every else []) + [f"{t} {_fields(d)}" for t, d in by_task.items() if d]
    return f", and where cells differ from it: {'; '.join(named)}" if named else ""


def _shared_config(finals: list[CellResult]) -> dict:
    """The config fields and values every one of `finals` has alike."""
    first = finals[0].config
    return {k: v for k, v in first.items() if all(f.config.get(k, object()) == v for f in finals)}


def _fields(values: dict) -> str:
    """ "init_log_std -0.5, num_worlds 16": config fields as the pages print them."""
    return ", ".join(f"{k} {_value(v)}" for k, v in sorted(values.items()))


def _value(v) -> str:
    """A config value as the pages print it: numbers with thousands separators or %g, others as they are."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return str(v)
    return f"{int(v):,}" if float(v).is_integer() and abs(v) >= 1 else f"{v:g}"


def _paper_departures(finals: list[CellResult]) -> str:
    """Where the PPO of every cell differs from the paper's (`ppo.config.PAPER`), as a sentence;
    fields that differ between the cells (a task's own) are in `_task_departures`."""
    paper = PAPER.to_record()
    differ = [
        f"{k} {_value(paper[k])} to {_value(v)}"
        for k, v in _shared_config(finals).items()
        if k in paper and k not in VARIANT_FIELDS and paper[k] != v
    ]
    if not differ:
        return "Every field the cells share is the paper's PPO (`ppo.config.PAPER`)."
    return (
        f"This PPO departs from the paper's (`ppo.config.PAPER`, with its authors' earlier code where the "
        f"paper is silent) in {', '.join(differ)}: the verdicts are on this learner at this budget, not on "
        "a shorter run of the paper's (docs/cpu_preset.md has why)."
    )


def _started_by(folder: str) -> str | None:
    """The code version that started a cell: its settings.json's, written at update 0."""
    return (cached(folder, "settings.json") or {}).get("code_version")


PROVENANCE_FILE = "provenance.csv"  # beside FINDINGS_FILE: a row per cell of the page
PROVENANCE_FIELDS = (
    "grid",
    "task",
    "variant",
    "code_version",
    "code_versions",
    "dirty",
    "cpu",
    "reproduced_by",
    "reproduce_updates",
    "reproduce",
    "reproduced_elsewhere_by",
    "reproduce_elsewhere",
)
"""PROVENANCE_FILE's columns: the cell (grid folder, task, variant); the code version that started
it and the versions that trained it (`a to b`, full hashes), `dirty` where one has `+dirty`; its final
record's CPU model; its `reproduce.json` rerun's code version, updates and verdict (`matched`, or
`differ from update U, ...`); its `reproduce_elsewhere.json` rerun's code version and verdict
(`consistent` or `inconsistent`). Empty where the record has none."""


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Which code trained one cell of the page, on what CPU, and what a rerun of it found."""

    grid: str
    """The grid folder the cell lies in (`table`, `ablation`)."""
    task: str
    """As its records name it (`MultiAnt`)."""
    variant: str
    """As its records name it (`3A-Sh-Decent-Comp`)."""
    versions: tuple[str, ...]
    """The code versions that trained it, in order (`_versions`): one unless it was resumed under another."""
    cpu: str
    """The CPU model of its final record's platform ("" where the record predates the field)."""
    rerun: dict | None
    """Its `reproduce.json` (`sweeps.reproduce`: a rerun on the same CPU code, compared bit for bit), or None."""
    elsewhere: dict | None
    """Its `reproduce_elsewhere.json` (a rerun on other CPU code, compared in distribution), or None."""

    @property
    def name(self) -> str:
        return f"{self.task.removeprefix('Multi')} {self.variant}"

    @property
    def dirty(self) -> bool:
        """Whether it started, resumed or finished with uncommitted changes."""
        return any(v.endswith("+dirty") for v in self.versions)


def _versions(cell: CellResult) -> tuple[str, ...]:
    """The code versions that trained a cell: its first (`_started_by`), those its evaluation
    records name (newer records only, so an older cell resumed twice may hide the one in between)
    and its last (its final record)."""
    named = [r.get("code_version") for r in evaluations(cell.folder)]  # in newer records only
    last = cell.platform.get("code_version")
    return tuple(dict.fromkeys(v for v in (_started_by(cell.folder), *named, last) if v))


def provenance(cells: Cells) -> list[Provenance]:
    """Each cell's `Provenance`, in the page's order."""
    return [
        Provenance(
            grid=cell.grid,
            task=task,
            variant=variant,
            versions=_versions(cell),
            cpu=cell.platform.get("cpu", ""),
            rerun=cached(cell.folder, reproduce.RESULT_FILE),
            elsewhere=cached(cell.folder, reproduce.ELSEWHERE_FILE),
        )
        for (task, variant), cell in sorted(cells.items(), key=_task_order)
    ]


def provenance_row(p: Provenance) -> dict:
    """One row of `PROVENANCE_FILE`: code versions in full, a rerun's fields empty where none ran."""
    rerun, elsewhere = p.rerun or {}, p.elsewhere or {}
    return dict(
        grid=p.grid,
        task=p.task,
        variant=p.variant,
        code_version=p.versions[0] if p.versions else "",
        code_versions=" to ".join(p.versions),
        dirty=p.dirty,
        cpu=p.cpu,
        reproduced_by=rerun.get("code_version", ""),
        reproduce_updates=rerun.get("updates", ""),
        reproduce=_verdict(p.rerun) if p.rerun else "",
        reproduced_elsewhere_by=elsewhere.get("code_version", ""),
        reproduce_elsewhere=elsewhere.get("elsewhere", {}).get("verdict", ""),
    )


def write_provenance(root: str, cells: Cells) -> str:
    """Writes root/PROVENANCE_FILE, a row per cell (`provenance_row`); returns its path."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, PROVENANCE_FIELDS)
    writer.writeheader()
    writer.writerows(provenance_row(p) for p in provenance(cells))
    path = os.path.join(root, PROVENANCE_FILE)
    write_atomic(path, buf.getvalue())
    return path


ROUNDING_NOTE = (
    "A cell that differs in its learning only, its rollout equal, by about float32's rounding (1e-7) in "
    "smooth metrics (value loss, entropy) and more in thresholded ones (clip fraction, KL), was trained, with "
    "the same settings (`check_settings`), by a learner program that rounds otherwise, not by another "
    "computation (on HalfCheetah SA bisected to `ppo.DeviceGroups`; docs/reproducibility.md)."
)


def _first_difference(record: dict) -> tuple[int, dict]:
    """(the first update where a `reproduce.json` record's fields differ, {field: relative
    difference there}) (`sweeps.reproduce.differences`)."""
    first = min(d["update"] for d in record["differs"].values())
    return first, {k: d["relative"] for k, d in record["differs"].items() if d["update"] == first}


def _learning_only(record: dict) -> bool:
    """Whether the record's first difference is in its update's learning alone."""
    return set(_first_difference(record)[1]) <= set(reproduce.LEARNING)


def _verdict(record: dict) -> str:
    """A `reproduce.json` record's verdict: `matched`, or where and by how much its records first
    differ from the rerun's."""
    if record["identical"]:
        return "matched"
    first, there = _first_difference(record)
    if None in there.values():
        size = "a record missing"
    else:
        low, high = min(there, key=there.__getitem__), max(there, key=there.__getitem__)
        size = f"relative differences from {there[low]:.1g} ({low}) to {there[high]:.1g} ({high})"
    where = "in its learning only, its rollout equal" if _learning_only(record) else "in its rollout"
    return f"differ from update {first}, {where}: {size}"


def _provenance_line(found: list[Provenance]) -> str:
    """The page's one line on `PROVENANCE_FILE`: how many code versions, resumed and dirty cells,
    and what the reruns found (`_reran`)."""
    versions = {v for p in found for v in p.versions}
    resumed = sum(len(p.versions) > 1 for p in found)
    return (
        f"Provenance of every cell (code versions, resumes, reruns): [`results/{PROVENANCE_FILE}`]({PROVENANCE_FILE}); "
        f"{plural(len(versions), 'code version')}, {plural(resumed, 'cell')} resumed under another version than "
        f"started them, {sum(p.dirty for p in found)} started or finished with uncommitted changes (`+dirty`); {_reran(found)}"
    )


def _reran(found: list[Provenance]) -> str:
    """What `python -m sweep reproduce` found, as the end of `_provenance_line`, with ROUNDING_NOTE
    where a cell differs in its learning only."""
    reran = {p.name: p.rerun for p in found if p.rerun}
    elsewhere = [p.elsewhere["elsewhere"]["verdict"] for p in found if p.elsewhere]
    other = f"; {plural(len(elsewhere), 'cell')} rerun on other CPU code, compared in distribution: " + _counted(elsewhere)
    other = other if elsewhere else ""
    if not reran:
        return f"no cell has been retrained to check it (`python -m sweep reproduce CELL`){other}."
    differ = {name: r for name, r in reran.items() if not r["identical"]}
    learning = [name for name, r in differ.items() if _learning_only(r)]
    rollout = [name for name in differ if name not in learning]
    parts = [
        f"{', '.join(names)}: in their {where}" for names, where in ((learning, "learning only"), (rollout, "rollout")) if names
    ]
    updates = "/".join(map(str, sorted({r["updates"] for r in reran.values()})))
    return (
        f"{len(reran) - len(differ)} of {len(reran)} cells retrained for their first {updates} updates "
        f"(`python -m sweep reproduce`: the code that started each) matched their records bit for bit"
        + (f" (differ: {'; '.join(parts)})" if parts else "")
        + f"{other}."
        + (f" {ROUNDING_NOTE}" if learning else "")
    )


def _counted(verdicts: list[str]) -> str:
    """ "2 consistent, 1 inconsistent": each verdict with how many have it."""
    return ", ".join(f"{verdicts.count(v)} {v}" for v in dict.fromkeys(sorted(verdicts)))


RACE_NOTE = (
    "The paper evaluates alone, the competitive part of the input zero, so a `Comp` or `Noi` policy "
    "meets at evaluation an input it never saw in training, while a `Decent` one saw zeros all along. "
    "The same final policies, run deterministically in their own training race (`python -m "
    "sweeps.race_eval`: N racers, the cell's competition mode, the mean over racers): race / alone "
    "near 1 (within the spread of the ratios of the cells without competition, whose input is zero "
    "in both: the episodes' starts alone move them) says zeroing the input costs the policy nothing; well below "
    "that, that the verdicts above, on solo returns as the paper's, understate what the policy does "
    "in the race. A cell with one policy per racer (`Sp`) is evaluated alone, and in Gymnasium, by "
    "racer 0's policy (the paper does not say which; `ppo.evaluate`), and in its race by all N, each "
    "racer its own, so its ratio here is of the N policies to one of them; the next table has it "
    "against the mean over them. ± is the std over seeds (ddof 0)."
)


def _ratio_spread(cells: Cells) -> str:
    """The range of race / alone over the finished cells of a shared policy without competition, as a
    sentence ("" without one): an `Sp` cell's ratio is of N policies to one, not of the starts alone."""
    ratios = [
        c.race_ratio
        for (_, v), c in cells.items()
        if c.race_ratio is not None
        and np.isfinite(c.race_ratio)
        and (parse(v).competition, parse(v).policy_sharing) == ("none", "shared")
    ]
    if not ratios:
        return ""
    if len(ratios) == 1:
        return f"The one cell without competition (input zero alone and in the race) has race / alone {ratios[0]:.2f}."
    return (
        f"Over the {len(ratios)} cells without competition (input zero alone and in the race) race / alone runs from "
        f"{min(ratios):.2f} to {max(ratios):.2f}: ratios within that say nothing of the input."
    )


EACH_POLICY_NOTE = (
    "A cell with one policy per racer trains N policies side by side, and its solo number is racer "
    "0's. Each of its N policies alone (`python -m sweeps.racer_eval`: the solo evaluation's episodes, "
    "every policy of a seed from the same starts, which are not those of the training's own "
    "evaluations, so racer 0's number here differs from the page's by the starts alone), and the mean "
    "over them: where racer 0's is far from the others', it does not stand for them; the mean over "
    "racers, and its std over seeds, do not hang on which policy is picked. In its race / mean over "
    "racers: the race's mean over its N policies against theirs alone."
)


def _racers_alone_table(cells: Cells) -> str:
    def row(f: CellResult) -> list[str]:
        return [
            f"{f.eval_return_mean:.0f} ± {f.eval_return_std:.0f}",
            ", ".join(f"{m:.0f}" for m in f.racers_alone_return or ()),
            f"{f.racers_alone_mean:.0f} ± {f.racers_alone_std:.0f}",
            # a mean at or below 0 has no ratio that reads as a share
            f"{f.race_return_mean / f.racers_alone_mean:.2f}"
            if f.race_return_mean is not None and f.racers_alone_mean is not None and f.racers_alone_mean > 0
            else "-",
        ]

    return _per_cell_table(
        cells,
        "racers_alone_mean",
        row,
        [
            "alone, racer 0 (the page's)",
            "each racer's policy (mean over seeds)",
            "mean over racers",
            "in its race / mean over racers",
        ],
        "No cell of one policy per racer has finished yet.",
    )


def _per_cell_table(cells: Cells, field: str, row, headers: list[str], empty: str) -> str:
    """A table of task, variant and `row(cell)` (right-aligned) for each cell whose CellResult
    field `field` is set (not None), tasks in the paper's order; `empty` where none is."""
    rows = [
        [task.removeprefix("Multi"), variant, *row(c)]
        for (task, variant), c in sorted(cells.items(), key=_task_order)
        if getattr(c, field) is not None
    ]
    if not rows:
        return empty
    return tabulate(
        rows,
        ["task", "variant", *headers],
        tablefmt="github",
        disable_numparse=True,
        colalign=("left", "left") + ("right",) * len(headers),
    )


def _task_order(item) -> int:
    """Sort key of a Cells item, by `task_key`."""
    return task_key(item[0])


def _race_table(cells: Cells) -> str:
    def row(f: CellResult) -> list[str]:
        return [
            f"{f.eval_return_mean:.0f} ± {f.eval_return_std:.0f}",
            f"{f.race_return_mean:.0f} ± {f.race_return_std:.0f}",
            f"{f.race_ratio:.2f}",
        ]

    return _per_cell_table(
        cells,
        "race_return_mean",
        row,
        ["alone (the paper's evaluation)", "in its own race", "race / alone"],
        "No cell of several racers has finished yet.",
    )


IQM_NOTE = (
    "Each seed's final return divided by its task's SA mean, pooled over the tasks that have both "
    "cells, and the interquartile mean (IQM) of those scores with a 95 % stratified-bootstrap CI "
    "(rliable's method, `sweeps.stats.iqm_over_tasks`). 1 is SA's level; a variant's row is "
    "comparable with another's where both cover the same tasks. The SA means divide as fixed "
    "numbers, as rliable's reference scores do, so the CI is conditional on them and leaves out "
    "SA's own seed spread. At these equal env steps an N-racer variant learned from N times SA's "
    "robot samples (one policy per racer, `Sp`: each of its N from as many as SA's)."
)


def _iqm_table(cells: Cells) -> str:
    iqm = stats.iqm_over_tasks(cells)
    if not iqm:
        return "No variant has finished beside SA on a task yet."
    keys = sorted(cells, key=task_key)
    scores = stats.normalised_scores(cells)  # the same matrices the IQM pools, columns in `cells`' order
    rows = [
        [variant, f"{m:.3f}", f"[{lo:.3f}, {hi:.3f}]", stats.iqm_tasks(keys, variant), _kept(cells, variant, scores[variant])]
        for variant, (m, lo, hi) in iqm.items()
    ]
    return tabulate(
        rows,
        ["variant", "IQM (score 1: SA)", f"{stats.CONFIDENCE:.0%} CI", "tasks", "seeds its middle 50 % keeps, per task"],
        tablefmt="github",
        disable_numparse=True,
    )


def _kept(cells: Cells, variant: str, scores: np.ndarray) -> str:
    """ "Ant 3 of 10, Hopper 2 of 10": `stats.iqm_kept` of the variant's [seeds, tasks] `scores`,
    whose columns are its tasks with SA in `cells`' order (`stats.normalised_scores`)."""
    tasks = [t for t, v in cells if v == variant and (t, "SA") in cells]
    kept = dict(zip(tasks, stats.iqm_kept(scores)))
    ordered = sorted(kept, key=lambda t: task_key((t, "")))
    return ", ".join(f"{t.removeprefix('Multi')} {kept[t]} of {len(scores)}" for t in ordered)


ACROSS_NOTE = (
    "The IQM trims a quarter of the pooled scores from each end, so a task whose scores lie far from "
    "the other tasks' (above or below them, or spread wider) enters it with few seeds: the column above says how "
    "many of each. So also: each task's mean normalised score per variant, with a 95 % bootstrap CI over "
    "its own seeds (rliable), and each claim's treatment against its control pooled over the claim's "
    "tasks: the difference of mean scores (each task weighs alike), of IQMs, and, for competition "
    "against none, rliable's probability of improvement (P(a treatment seed beats a control seed), the "
    "mean over tasks: 0.5 is no effect), each with a 95 % stratified-bootstrap CI ({reps:,} resamples; "
    "`sweeps.across`; [methods]({link})). The SA means divide as fixed numbers here too."
)


def _across_section(cells: Cells) -> list[str]:
    """The per-task means and the claims' contrasts across tasks (`sweeps.across`)."""
    if not any(v == "SA" for _, v in cells):
        return []
    found = across.contrasts(cells)
    return [
        ACROSS_NOTE.format(reps=across.CONTRAST_RESAMPLES, link=sensitivity.METHODS_LINK),
        across.task_means_table(cells),
        across.contrasts_table(found) if found else "No claim has its cells and SA yet.",
    ]


SENSITIVITY_NOTE = (
    "Each claim test again under alternatives that each change one of the table's choices, each "
    "Holm-corrected over the file's families as the table is ([methods]({link}) says each and why): "
    "(a) the table's own test, of each seed's last evaluation; (b) the primary endpoint; (c) exact "
    "permutation tests of the difference of means (scipy) in place of both Welch tests; (d) the paper's "
    "effect ruled out with its own uncertainty: our log ratio of means against the paper's, the "
    "variances of both (its table's stds over its {seeds} seeds) summed; (e) for a cell of one policy per "
    "racer (`Sp`), the mean over its racers' policies alone (`racer_eval.json`) in place of racer 0's. "
    'A cell: the verdict, then the Holm p of the two-sided test and, after ";", of the ruled-out test; '
    '"-": the alternative does not apply. A verdict is **robust** where every alternative that applies '
    "gives it, else **fragile**."
)


def _sensitivity_section(cells: Cells, robust: list) -> str:
    """The primary endpoint, the verdicts under each alternative (`sweeps.sensitivity`), and how
    alike paired cells' seeds are."""
    fragile = [
        f"{s.test.env_steps.task.removeprefix('Multi')} {s.test.claim.treatment} vs {s.test.claim.control}"
        for s in robust
        if not s.robust
    ]
    count = f"{len(robust) - len(fragile)} of {len(robust)} verdicts are robust" + (
        f"; fragile: {', '.join(fragile)}." if fragile else "."
    )
    pairs = sensitivity.pairings(cells)
    return "\n\n".join(
        [
            sensitivity.primary_sentence(cells),
            SENSITIVITY_NOTE.format(link=sensitivity.METHODS_LINK, seeds=sensitivity.PAPER_SEEDS),
            count,
            sensitivity.sensitivity_table(robust),
            sensitivity.pairing_sentence(pairs),
            *([sensitivity.pairing_table(pairs)] if pairs else []),
        ]
    )


CURVES_NOTE = (
    "Evaluation return alone, mean over seeds (shaded: ± std), one line per variant, against env "
    "steps (the paper's axis: what each cell's verdict compares) and against robot samples (the "
    "data a shared policy learned from: N per env step; each of an `Sp` cell's N policies learned "
    "from 1/N of them). Drawn by each grid's report."
)


def _curves_table(cells: Cells, root: str) -> str:
    """Each grid's curve PNGs under `root`, a row per task: links relative to results/README.md."""
    rows = []
    for grid_dir in dict.fromkeys(os.path.dirname(c.folder) for c in cells.values()):
        for task in dict.fromkeys(
            t for (t, _), c in sorted(cells.items(), key=_task_order) if os.path.dirname(c.folder) == grid_dir
        ):
            paths = [curve_path(grid_dir, task, x) for x in X_AXES]
            if all(map(os.path.exists, paths)):
                links = [f"![{os.path.basename(p)}]({os.path.relpath(p, root)})" for p in paths]
                rows.append([f"{task.removeprefix('Multi')} (`{os.path.basename(grid_dir)}`)", *links])
    if not rows:
        return "No grid's report has drawn curves yet."
    return tabulate(rows, ["task (grid)", *(f"against {label}" for label in X_AXES.values())], tablefmt="github")


PAPER_BUDGET_NOTE = (
    "The paper's authors' earlier code trains each cell for 30M env steps (50M for Walker2d; the paper "
    "itself says only that it records its numbers after convergence), 30-50x this budget, with the paper's "
    "full-batch PPO (`--budget paper`, a GPU job: the same commands with `--budget paper` on an "
    "accelerator, where `auto` picks the MJX backend)."
)
TREND_NOTE = (
    "So the verdicts on the cells still rising are about early learning: whether competition "
    "speeds learning up, not where it converges. An effect that shows only near convergence, as "
    "the paper measured, is outside what this budget can test; its claims stay open there."
)
UNSHOWN_NOTE = (
    "On {tasks} most cells were not shown to be still rising: where their change is small too, "
    "the verdicts there are nearer to where learning converges with these settings, though not "
    "with the paper's."
)


def _trend_rows(cells: Cells) -> list[tuple[tuple[str, str], stats.Trend, float]]:
    """((task, variant), `sweeps.stats.trend`, its p Holm-corrected over the cells) per finished
    cell, tasks in the paper's order."""
    ordered = sorted(cells.items(), key=_task_order)
    trends = [stats.trend(c.folder) for _, c in ordered]
    corrected = stats.holm_p({i: t.p_value for i, t in enumerate(trends)}).values()
    return [(key, t, p) for (key, _), t, p in zip(ordered, trends, corrected)]


def _rising_per_task(rows: list) -> tuple[dict, dict]:
    """({(task, variant): still rising}, {task: (cells rising, cells)}) of `_trend_rows`' rows."""
    rising = {key: p < ALPHA for key, _, p in rows}  # nan: no seed moved
    tasks = dict.fromkeys(t for (t, _), _, _ in rows)
    return rising, {t: (sum(r for (u, _), r in rising.items() if u == t), sum(u == t for u, _ in rising)) for t in tasks}


def _counts(per_task: dict) -> str:
    """ "Ant 7 of 8, Walker2d 3 of 13": cells rising of cells, per task."""
    return ", ".join(f"{t.removeprefix('Multi')} {r} of {n}" for t, (r, n) in per_task.items())


def _rising_line(rows: list) -> str:
    """ "In short"'s line on the cells still rising at the end (`_trend_rows`' rows)."""
    rising, per_task = _rising_per_task(rows)
    head = (
        f"- {sum(rising.values())} of {len(rows)} finished cells were still rising when they ended (by task: {_counts(per_task)})"
    )
    if not any(rising.values()):
        return head + ' (below, "What the paper\'s budget would add").'
    return (
        head + ": the verdicts on them are about early learning, where the paper compares after convergence "
        '(below, "What the paper\'s budget would add").'
    )


def _trend_sentences(found: list[Test], rows: list, share: str) -> str:
    """How many cells rose, per task; which decided verdicts rest on a rising cell; where most
    levelled off."""
    rising, per_task = _rising_per_task(rows)
    unshown = [f"{t.removeprefix('Multi')} {v} ({_pct(tr.relative)})" for (t, v), tr, p in rows if not p < ALPHA]
    counts = _counts(per_task)
    decided = [
        f"{t.env_steps.task.removeprefix('Multi')} {t.claim.treatment} vs {t.claim.control} ({t.verdict})"
        for t in found
        if t.verdict != "inconclusive" and any(rising.get((t.env_steps.task, v)) for v in (t.claim.treatment, t.claim.control))
    ]
    levelled = [t.removeprefix("Multi") for t, (r, n) in per_task.items() if 2 * r < n]
    return (
        f"At this budget {sum(rising.values())} of {len(rows)} finished cells (each task and variant once "
        f"over both grids) were still rising when they ended (each seed's mean evaluation return over the "
        f"last {share} of its evaluations against the {share} before: paired t-test over seeds, one-sided, "
        f"Holm-corrected over the cells, p < {ALPHA}; a small rise can be significant, so read the change "
        f"beside it); by task: {counts}"
        + (f"; not shown to rise: {', '.join(unshown)}" if unshown else "")
        + (f". {TREND_NOTE} " if any(rising.values()) else ". ")
        + (
            f"Verdicts other than inconclusive with a cell still rising: {'; '.join(decided)}."
            if decided
            else "No verdict other than inconclusive has a cell still rising."
        )
        + (" " + UNSHOWN_NOTE.format(tasks=_join(levelled)) if levelled else "")
    )


def _join(names: list[str]) -> str:
    """ "A", "A and B", "A, B and C"."""
    return " and ".join(filter(None, [", ".join(names[:-1]), names[-1]]))


def _trend_section(found: list[Test], found_rows: list) -> str:
    """The paper's budget, and whether each finished cell was still learning at ours
    (`found_rows`: `_trend_rows`), with the table behind it."""
    if not found_rows:
        return PAPER_BUDGET_NOTE
    share = f"{100 * stats.TREND_SHARE:.0f} %"
    rows = [
        [
            task.removeprefix("Multi"),
            variant,
            f"{t.first_update}-{t.last_update}",
            f"{t.before:.0f}",
            f"{t.after:.0f}",
            _pct(t.relative),
            f"{t.rising} of {t.seeds}",
            "-" if np.isnan(t.p_value) else f"{t.p_value:.3g}",
            "-" if np.isnan(p) else f"{p:.3g}",
        ]
        for (task, variant), t, p in found_rows
    ]
    table = tabulate(
        rows,
        [
            "task",
            "variant",
            f"last {share} (updates)",
            f"mean return, the {share} before",
            f"mean return, last {share}",
            "change",
            "seeds rising",
            "p",
            "p (Holm)",
        ],
        tablefmt="github",
        disable_numparse=True,
        colalign=("left", "left", *["right"] * 7),
    )
    return "\n\n".join([PAPER_BUDGET_NOTE, _trend_sentences(found, found_rows, share), table])


def _short(t: Test, robustness: str | None = None) -> str:
    """ "Ant **supported** (robust, +74.2 %; at equal robot samples -8.8 %)": `robustness` where
    given (`sweeps.sensitivity`); the last part only where the two cells' racers differ, so that
    equal robot samples is another comparison."""
    e, r = t.env_steps, t.robot_samples
    return (
        f"{e.task.removeprefix('Multi')} **{t.verdict}** ({robustness + ', ' if robustness else ''}{_pct(e.relative)}"
        + (f"; at equal robot samples {_pct(r.relative)}" if r is not None else "")
        + ")"
    )


def _in_short(found: list[Test], powers: list[Power], robust: list | None = None) -> str:
    """The robust verdicts' headline, then one line per claim tested: its verdict, whether it is
    robust, and relative difference per task; then what the seeds could detect beside the paper's
    own gains (`powers`: `power_of` each test; `robust`: `sweeps.sensitivity.sensitivity` of them)."""
    marks = {id(s.test): sensitivity.robustness(s) for s in robust or []}
    lines = [sensitivity.headline(robust)] if robust else []
    for claim in CLAIMS:
        mine = [t for t in found if t.claim is claim]
        if mine:
            lines.append(f"- {claim.text}: " + ", ".join(_short(t, marks.get(id(t))) for t in mine) + ".")
    if line := _power_line(powers):
        lines.append(line)
    return "\n".join(lines)


def _pct_range(values: list[float]) -> str:
    return f"{100 * min(values):.1f} to {100 * max(values):.1f} %"


def _power_line(powers: list[Power]) -> str | None:
    """What the seeds detect, over the tests where the paper's table gives a gain the claim states
    (beside those gains) and over all; None where no test has a relative detectable difference
    (a control mean of 0)."""
    relative = [p.relative for p in powers if p.relative is not None]
    claimed = [(p.claimed, p.relative) for p in powers if p.claimed is not None and p.relative is not None]
    if not relative:
        return None
    head = (
        f"- At these seeds' spread Welch's two-sided t-test (p < {ALPHA}, before Holm's correction) finds with "
        f"{100 * POWER:.0f} % power a difference of"
    )
    tail = '(below, "What the seeds can tell apart").'
    if not claimed:
        return f"{head} {_pct_range(relative)} of the control {tail}"
    below = sum(gain < detectable for gain, detectable in claimed)
    return (
        f"{head} {_pct_range([d for _, d in claimed])} of the control on the {plural(len(claimed), 'test')} where "
        f"the paper's table gives a gain the claim states ({_pct_range(relative)} over all "
        f"{plural(len(relative), 'test')}); the paper's own gain is smaller than that on {below} of them {tail}"
    )


RACERS_NOTE = (
    "Each table task's final return alone against the number of racers N sharing the policy, at "
    "equal env steps (ours {steps}; the paper's after convergence, 30M in its authors' code, 50M for Walker2d), "
    "mean ± std over seeds (ddof 0); "
    "N = 1 is SA on both lines, and a shared policy learns from N times its robot samples. Solid: "
    "ours; dotted, hollow: the paper's table (`sweeps/paper_table.csv`)."
)


def racers_by_task(cells: Cells) -> dict[str, dict[str, CellResult]]:
    """{task: {variant: its cell}} of the table tasks with a cell finished, for `plot_racers`."""
    by_task: dict[str, dict[str, CellResult]] = {}
    for (task, variant), cell in sorted(cells.items(), key=_task_order):
        if task in TABLE_TASKS:
            by_task.setdefault(task, {})[variant] = cell
    return by_task


def _racers_section(cells: Cells, drawn: bool, pooled: str | None) -> str:
    """The note and `RACERS_FILE` where `write_findings` drew it from `cells`, and the `_sign_test`
    sentence `pooled`."""
    if not drawn:
        return "No table task's cell has finished yet."
    steps = ", ".join(f"{s:,}" for s in sorted({c.env_steps for c in cells.values()}))
    pooled = f"{pooled}." if pooled else "No racer count has both its Comp and Decent cells yet."
    return f"{RACERS_NOTE.format(steps=steps)}\n\n![{RACERS_FILE}]({RACERS_FILE})\n\n{pooled}"


def _pooled_line(pooled: str | None) -> str:
    return f'\n- {pooled} (below, "Against the number of racers").' if pooled else ""


def competition_signs(cells: Cells) -> list[float]:
    """Comp's mean minus Decent's, one per (task, N >= 2) of the tasks the paper sees a gain on
    (IMPROVED_TASKS) where both cells finished, in task then N order."""
    pairs = [(task, n) for task in IMPROVED_TASKS for n in range(2, PAPER_MAX_RACERS + 1)]
    return [
        cells[t, f"{n}A-Sh-Decent-Comp"].eval_return_mean - cells[t, f"{n}A-Sh-Decent"].eval_return_mean
        for t, n in pairs
        if (t, f"{n}A-Sh-Decent-Comp") in cells and (t, f"{n}A-Sh-Decent") in cells
    ]


def _sign_test(cells: Cells) -> str | None:
    """Whether Comp beats Decent regardless of N (the Discussion's claim), pooled: a sign test, as a
    sentence without its full stop (None: no pair yet)."""
    differences = [d for d in competition_signs(cells) if d != 0]  # a tie says nothing either way
    if not differences:
        return None
    below = sum(d < 0 for d in differences)
    p = sps.binomtest(below, len(differences)).pvalue
    return (
        f"Pooled over racer counts (the Discussion: competition helps regardless of N), on "
        f"{task_names(IMPROVED_TASKS)}: Comp's mean is below Decent's on "
        f"{below} of {len(differences)} (task, N) pairs. A two-sided sign test over them (each pair from its own "
        f"training runs, of its own task or racer count, so the signs are independent under no effect; one "
        f"test, outside the page's Holm families): p = {p:.2g}"
    )


def _conclusion(robust: list, cells: Cells, root: str) -> str:
    line = conclusion.conclusion_line(robust, cells, root)
    return f"{line}\n" if line else ""


def findings_markdown(cells: Cells, done: dict, table_finals: list[CellResult], root: str, racers: bool = False) -> str:
    """The whole of results/README.md, which lies in `root`; `done`: {grid: (cells done, cells in all)};
    `racers`: whether `RACERS_FILE` was drawn from `cells` beside it."""
    found = tests(cells)
    robust = sensitivity.sensitivity(cells, found)  # for "In short" and its own section
    powers = [power_of(t, cells) for t in found]  # for "In short" and the power table
    pooled = _sign_test(cells)  # for "In short" and the racers' section
    trends = _trend_rows(cells)  # for "In short" and the budget's section
    progress = ", ".join(f"`{g}` {d} of {n}" for g, (d, n) in done.items())
    counts = {v: sum(t.verdict == v for t in found) for v in ("supported", "not supported", "inconclusive")}
    missing = _missing(cells)
    parts = [
        "# Does competition help? The paper's claims at the CPU budget",
        f"Written by `python -m sweep table` and `python -m sweep ablation` from the records under "
        f"`results/` (`sweeps/findings.py`). Cells done: {progress}.",
        *(
            [
                "## In short",
                _conclusion(robust, cells, root)
                + _in_short(found, powers, robust)
                + _pooled_line(pooled)
                + f"\n{_rising_line(trends)}",
            ]
            if found
            else []
        ),
        "## What ran",
        _settings(cells) if cells else "No cell has finished yet.",
        *([_provenance_line(provenance(cells))] if cells else []),
        "## The claims, tested",
        (__doc__.split("\n\n", 1)[1].strip()),
        f"Verdicts so far: {counts['supported']} supported, {counts['not supported']} not supported, "
        f"{counts['inconclusive']} inconclusive, of {len(found)} tests.",
        _claims_table(found) if found else "No claim has both of its cells yet.",
    ]
    if missing:
        parts += ["Still to run:", "\n".join(missing)]
    if found:
        parts += [
            "### How much the verdicts hang on the choices",
            _sensitivity_section(cells, robust),
            "### What the seeds can tell apart",
            POWER_NOTE,
            _power_table(found, powers),
        ]
    return "\n\n".join(parts + _beside_the_paper(cells, table_finals, root, racers, pooled, found, trends)) + "\n"


def _beside_the_paper(
    cells: Cells, table_finals: list[CellResult], root: str, racers: bool, pooled: str | None, found: list[Test], trends: list
) -> list[str]:
    """The page's sections after the claims: the table, across tasks, racers, curves, races, budget."""
    return [
        "## The table beside the paper's",
        "Returns alone, with the real-Gymnasium ratio (the share of the return the same policy "
        "keeps in Gymnasium's own v5 env); ± is the std over seeds (ddof 0, as the records keep it); "
        "`table/report.md` has the per-grid statistics (Holm-corrected over that grid's own rows, and at "
        "equal robot samples read at SA's, so its p-values differ from this page's).",
        table_markdown(table_finals) if table_finals else "No `table` cell has finished yet.",
        "## Across tasks",
        IQM_NOTE,
        _iqm_table(cells),
        *_across_section(cells),
        "## Against the number of racers",
        _racers_section(cells, racers, pooled),
        "## Learning curves",
        CURVES_NOTE,
        _curves_table(cells, root),
        "## Alone and in the race",
        RACE_NOTE,
        _race_table(cells),
        _ratio_spread(cells) or "No cell without competition has run in its race yet.",
        EACH_POLICY_NOTE,
        _racers_alone_table(cells),
        "## What the paper's budget would add",
        _trend_section(found, trends),
    ]


def write_findings(root: str, cells: Cells, done: dict, table_finals: list[CellResult]) -> str:
    """Writes root/FINDINGS_FILE and, beside it, PROVENANCE_FILE (and RACERS_FILE where a table task
    has a cell); returns the page's path."""
    path = os.path.join(root, FINDINGS_FILE)
    if by_task := racers_by_task(cells):
        plot_racers(os.path.join(root, RACERS_FILE), by_task)
    write_provenance(root, cells)
    write_atomic(path, findings_markdown(cells, done, table_finals, root, racers=bool(by_task)))
    return path
