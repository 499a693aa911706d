"""`results/README.md`: each claim of the paper with our verdict and the numbers behind it.

Written from the committed records of the `table` and `ablation` grids (`python -m sweep table`
and `python -m sweep ablation` rewrite it after their own report), so every number in it is
regenerated from `results/`. A claim is tested per task as "treatment beats control" on the final
evaluations of 10 seeds each (equal env steps, as the paper compares): Welch's t-test and a
bootstrap 95 % CI of the difference (`sweeps.stats.compare`), Holm-corrected over every test in
the file. The same tests at equal robot samples are shown beside them. Each of the two kinds of
test below (better or worse; the paper's effect ruled out) is its own Holm family, so each kind's
error rate over the file is held at 5 %.

Verdicts, per test:
- `supported`: the treatment is better, Holm p < 0.05;
- `not supported`: the treatment is worse (Holm p < 0.05), or its mean is below the control's
  times 1 + the effect the paper's table reports for that task (one-sided Welch test against the
  control's seeds so scaled, Holm-corrected over the file's tests of that kind, p < 0.05: the
  paper's effect is ruled out at this budget);
- `inconclusive`: neither;
and for a claim of no improvement (Hopper's), `supported` where the smallest gain the paper
reports elsewhere for it is ruled out so, `not supported` where the treatment is significantly
better. Claims the paper shows only in figures have no effect to rule out.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
from scipy import optimize
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests
from tabulate import tabulate

from mjx_race.atomic import write_atomic
from sweeps import reproduce, stats
from sweeps.grids import PAPER_TABLE_TASKS
from sweeps.records import short_version
from sweeps.report import X_AXES, curve_path, paper_numbers, paper_setting, table_markdown
from sweeps.variants import parse

ALPHA = stats.ALPHA
TABLE_TASKS = PAPER_TABLE_TASKS
IMPROVED_TASKS = ("MultiAnt", "MultiWalker2d", "MultiHalfCheetah")  # where the paper sees a gain
FINDINGS_FILE = "README.md"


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
    effect: float | None = None
    """The relative effect a test must rule out to contradict the claim (or, for no improvement,
    to support it); None: the paper's own effect on the task, from its table, where it has one."""


CLAIMS = (
    Claim("Competition improves a shared 3-racer policy (Results; its text says about +13 % Ant, +16 % "
          "Walker2d, +11 % HalfCheetah, its table gives the effects tested)", "3A-Sh-Decent-Comp", "3A-Sh-Decent",
          IMPROVED_TASKS),
    # the smallest gain of the claim above in the paper's table: Ant and HalfCheetah, +7.3 %
    Claim("... but not on Hopper, whose potential is already explored (Results)",
          "3A-Sh-Decent-Comp", "3A-Sh-Decent", ("MultiHopper",), improves=False, effect=0.073),
    Claim("Agents learn from the rivals' information, beyond what noise of its size gives "
          "(Learning from competition)", "3A-Sh-Decent-Comp", "3A-Sh-Decent-Noi", IMPROVED_TASKS),
    Claim("Noise in that place already helps exploration (Learning from competition)",
          "3A-Sh-Decent-Noi", "3A-Sh-Decent", IMPROVED_TASKS),
    Claim("Competition helps with 2 racers (Discussion: regardless of racer number, except Hopper)",
          "2A-Sh-Decent-Comp", "2A-Sh-Decent", IMPROVED_TASKS),
    Claim("... with 4 racers", "4A-Sh-Decent-Comp", "4A-Sh-Decent", IMPROVED_TASKS),
    Claim("... with 5 racers", "5A-Sh-Decent-Comp", "5A-Sh-Decent", IMPROVED_TASKS),
    Claim("3 racers sharing a policy, without competition, beat one robot: more data (Results)",
          "3A-Sh-Decent", "SA", IMPROVED_TASKS),
    Claim("A shared policy beats one policy per racer, on every task (Ablation)",
          "3A-Sh-Decent-Comp", "3A-Sp-Decent-Comp", TABLE_TASKS),
    Claim("A centralised critic input harms (Ablation)", "3A-Sh-Decent-Comp", "3A-Sh-Cent-Comp", TABLE_TASKS),
)


def paper_effect(claim: Claim, task: str) -> float | None:
    """The relative effect the claim needs ruled out on `task` (see `Claim.effect`)."""
    if claim.effect is not None:
        return claim.effect
    paper = paper_numbers()
    key = lambda v: (task.removeprefix("Multi"), paper_setting(v), parse(v).num_racers)  # noqa: E731
    treat, ctrl = paper.get(key(claim.treatment)), paper.get(key(claim.control))
    if not (treat and ctrl and treat[0] and ctrl[0]):
        return None
    return float(treat[0]) / float(ctrl[0]) - 1


def verdict(claim: Claim, c: stats.Comparison, p_ruled_out: float | None) -> str:
    """`supported`, `not supported` or `inconclusive` (the module's docstring says when);
    `p_ruled_out`: `ruled_out_p` Holm-corrected, None where the claim has no effect to rule out."""
    better, worse = c.p_holm < ALPHA and c.difference > 0, c.p_holm < ALPHA and c.difference < 0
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
    """A claim on one task: final evaluations (equal env steps) and curves at equal robot samples."""

    claim: Claim
    env_steps: stats.Comparison
    robot_samples: stats.Comparison
    p_ruled_out: float | None = None
    """`ruled_out_p` of the paper's effect at equal env steps, Holm-corrected over the file's
    tests that have one; None where the claim has no effect to rule out."""

    @property
    def verdict(self) -> str:
        return verdict(self.claim, self.env_steps, self.p_ruled_out)


Cells = dict  # {(task, variant): (final record, folder)} of finished, finite cells


def _compare(task: str, treat: tuple, ctrl: tuple, basis: str) -> stats.Comparison:
    (f_t, dir_t), (f_c, dir_c) = treat, ctrl
    if basis == "env steps":
        at, returns = f_t["env_steps"], [stats.seed_returns(d) for d in (dir_t, dir_c)]
    else:  # the fewer robot samples of the two: where both curves are known
        at = min(f_t["robot_samples"], f_c["robot_samples"])
        returns = [stats.seed_returns(d, at) for d in (dir_t, dir_c)]
    return stats.Comparison(task, f_t["variant"], f_c["variant"], basis, at, **stats.compare(*returns))


def tests(cells: Cells) -> list[Test]:
    """Every claim on every task whose two cells finished, Holm-corrected over the file per basis,
    and the paper's effect ruled out (`ruled_out_p`) corrected as a family of its own."""
    pairs = [(claim, task) for claim in CLAIMS for task in claim.tasks
             if (task, claim.treatment) in cells and (task, claim.control) in cells]
    by_basis = {}
    for basis in ("env steps", "robot samples"):
        found = [_compare(task, cells[task, claim.treatment], cells[task, claim.control], basis)
                 for claim, task in pairs]
        by_basis[basis] = stats.holm(found)
    ruled = {}
    for i, (claim, task) in enumerate(pairs):
        effect = paper_effect(claim, task)
        if effect is not None and effect > 0:
            returns = [stats.seed_returns(cells[task, v][1]) for v in (claim.treatment, claim.control)]
            if (p := ruled_out_p(*returns, effect)) is not None:
                ruled[i] = p
    corrected = dict(zip(ruled, multipletests(list(ruled.values()), method="holm")[1])) if ruled else {}
    return [Test(claim, e, r, float(corrected[i]) if i in corrected else None)
            for i, ((claim, _), e, r) in enumerate(zip(pairs, by_basis["env steps"], by_basis["robot samples"]))]


def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %"


def _claims_table(found: list[Test]) -> str:
    rows = []
    for t in found:
        e, r, effect = t.env_steps, t.robot_samples, paper_effect(t.claim, t.env_steps.task)
        below = f" (p {t.p_ruled_out:.3g})" if t.p_ruled_out is not None else ""
        rows.append([t.claim.text, e.task.removeprefix("Multi"), f"{e.treatment} vs {e.control}",
                     f"{e.treatment_mean:.0f} vs {e.control_mean:.0f}", f"{e.difference:+.0f} ({_pct(e.relative)})",
                     f"[{e.ci_low:+.0f}, {e.ci_high:+.0f}]", f"{e.p_holm:.3g}",
                     _pct(effect) + below if effect is not None else "-",
                     f"**{t.verdict}**", f"{_pct(r.relative)} at {r.at:,}, p {r.p_holm:.3g}"])
    return tabulate(rows, ["claim (paper's section)", "task", "treatment vs control", "ours: means",
                           "difference (relative)", "95 % CI", "p (Holm)",
                           "paper's effect (Holm p that ours is below it)", "verdict",
                           "at equal robot samples (Holm p)"], tablefmt="github")


POWER = 0.8  # the power of the detectable-effect table
MIN_SEEDS = 2  # a two-sample t-test's fewest per sample
MAX_SEEDS = 10_000_000
MAX_SIZE = 100.0  # standard deviations: beyond any detectable size of two seeds or more
POWER_NOTE = (
    f"How large a difference these seeds can tell apart: the smallest one a two-sided two-sample "
    f"t-test at p < {ALPHA} (before Holm's correction, which asks for more) finds with "
    f"{100 * POWER:.0f} % power, at the two cells' pooled spread (noncentral t, "
    f"`sweeps.findings.t_test_power`), and the seeds per cell the same test would need for the "
    f"paper's effect. An inconclusive verdict whose paper's effect is far below what the seeds can "
    f"detect says only that: more seeds, not more evidence against the claim, would settle it.")


@dataclasses.dataclass(frozen=True)
class Power:
    """What a test's seeds can detect (`power_of`)."""

    seeds: tuple[int, int]
    """(treatment, control)."""
    spread: float
    """The pooled standard deviation of the two cells' final returns (ddof 1)."""
    detectable: float
    """The difference they detect with POWER (`detectable_size` x spread)."""
    relative: float | None
    """detectable / |control mean|; None for a control mean of 0."""
    effect: float | None
    """The paper's relative effect (`paper_effect`)."""
    needed: str
    """Seeds per cell for the paper's effect (`_seeds_needed`), "-" where it has none."""


def power_of(t: Test, cells: Cells) -> Power:
    e = t.env_steps
    treat, ctrl = (stats.seed_returns(cells[e.task, v][1]) for v in (e.treatment, e.control))
    n, m = len(treat), len(ctrl)
    spread = float(np.sqrt(((n - 1) * treat.var(ddof=1) + (m - 1) * ctrl.var(ddof=1)) / (n + m - 2)))
    detectable = detectable_size(n, m) * spread
    effect = paper_effect(t.claim, e.task)
    needed = "-"
    if effect is not None and effect != 0 and spread > 0:
        needed = _seeds_needed(abs(effect * e.control_mean) / spread)
    relative = detectable / abs(e.control_mean) if e.control_mean else None
    return Power((n, m), spread, detectable, relative, effect, needed)


def _power_row(t: Test, p: Power) -> list[str]:
    e = t.env_steps
    relative = f" ({100 * p.relative:.1f} %)" if p.relative is not None else ""
    return [e.task.removeprefix("Multi"), f"{e.treatment} vs {e.control}", f"{p.seeds[0]}, {p.seeds[1]}",
            f"{p.spread:.0f}", f"{p.detectable:.0f}{relative}", _pct(p.effect) if p.effect is not None else "-",
            p.needed]


def t_test_power(size: float, n: int, m: int | None = None) -> float:
    """Power of a two-sided two-sample t-test at level ALPHA with n and m seeds (m: default n)
    for a difference of `size` standard deviations (noncentral t, both tails)."""
    m = n if m is None else m
    df, nc = n + m - 2, size * np.sqrt(n * m / (n + m))
    critical = sps.t.isf(ALPHA / 2, df)
    return float(sps.nct.sf(critical, df, nc) + sps.nct.sf(critical, df, -nc))


def detectable_size(n: int, m: int | None = None) -> float:
    """The smallest difference, in standard deviations, that a two-sided t-test at level ALPHA
    with n and m seeds (m: default n) detects with POWER."""
    return float(optimize.brentq(lambda size: t_test_power(size, n, m) - POWER, 0.0, MAX_SIZE))


def _seeds_needed(size: float) -> str:
    """Seeds per cell (both cells alike) for POWER at `size` standard deviations: the least
    n >= MIN_SEEDS, by bisection on n (the power grows with it), or more than MAX_SEEDS."""
    low, high = MIN_SEEDS, MAX_SEEDS
    if t_test_power(size, high) < POWER:
        return f"> {MAX_SEEDS:,}"
    while low < high:  # the least n in [low, high] with enough power
        mid = (low + high) // 2
        low, high = (low, mid) if t_test_power(size, mid) >= POWER else (mid + 1, high)
    return f"{low:,}"


def _power_table(found: list[Test], powers: list[Power]) -> str:
    rows = [_power_row(t, p) for t, p in zip(found, powers)]
    return tabulate(rows, ["task", "treatment vs control", "seeds", "pooled std",
                           f"detectable difference ({100 * POWER:.0f} % power)", "paper's effect",
                           "seeds per cell for the paper's effect"], tablefmt="github", disable_numparse=True)


def _missing(cells: Cells) -> list[str]:
    """The claims' tasks still waiting for a cell."""
    out = []
    for claim in CLAIMS:
        waiting = [t.removeprefix("Multi") for t in claim.tasks
                   if (t, claim.treatment) not in cells or (t, claim.control) not in cells]
        if waiting:
            out.append(f"- {claim.text}: {claim.treatment} vs {claim.control} on {', '.join(waiting)}")
    return out


def _settings(cells: Cells) -> str:
    """What every cell ran with: the PPO preset's shape, the physics per task, the code versions."""
    finals = [f for f, _ in cells.values()]
    cfg = finals[0]["config"]
    physics = {f["task"].removeprefix("Multi"): "{integrator} {solver} {iterations}/{ls_iterations}".format(**f["physics"])
               for f in finals if "physics" in f}
    versions = sorted({short_version(f.get("platform", {}).get("code_version", "?")) for f in finals})
    devices = sorted({f.get("platform", {}).get("devices", "?") for f in finals}, key=str)
    return (f"Every cell: the `cpu` preset (`ppo.config.CPU_1M`): {cfg['total_env_steps']:,} env steps, "
            f"{cfg['num_worlds']} worlds x {cfg['rollout_length']} steps per update, {cfg['num_minibatches']} "
            f"minibatches x {cfg['num_epochs']} epochs, Adam {cfg['learning_rate']:g} annealed; "
            f"{finals[0]['seeds']} seeds per cell; backend `{finals[0]['env']['backend']}`, JAX devices "
            f"{', '.join(map(str, devices))}; physics (integrator, solver, iterations / line search): "
            + ", ".join(f"{t} {p}" for t, p in physics.items())
            + f". Code versions: {', '.join(versions)}. The runs read back refuse other settings "
            "(`sweeps/runner.check_settings`), so none of them mixes settings.")


ROUNDING_NOTE = (
    "Records that first differ in an update's learning, its rollout equal, and there by about "
    "float32's rounding (1e-7) in smooth metrics (value loss, entropy) but more in those of "
    "thresholds and cancellations (clip fraction, KL, policy loss), come from a learner program "
    "that rounds otherwise, not from another computation: the settings are the same "
    "(`check_settings`), and from there the runs part, as two runs a rounding apart do. On "
    "HalfCheetah SA this was bisected to `ppo.DeviceGroups` (the top README, \"Does the code here "
    "still compute what trained a cell?\").")


def _first_difference(record: dict) -> tuple[int, dict]:
    """(the first update where a `reproduce.json` record's fields differ, {field: relative
    difference there}) (`sweeps.reproduce.differences`)."""
    first = min(d["update"] for d in record["differs"].values())
    return first, {k: d["relative"] for k, d in record["differs"].items() if d["update"] == first}


def _learning_only(record: dict) -> bool:
    """Whether the record's first difference is in its update's learning alone."""
    return set(_first_difference(record)[1]) <= set(reproduce.LEARNING)


def _difference(name: str, record: dict) -> str:
    """A cell that did not reproduce: which code trained it, and where and by how much its records
    first differ from the rerun's."""
    first, there = _first_difference(record)
    if None in there.values():
        size = "a record missing"
    else:
        low, high = min(there, key=there.get), max(there, key=there.get)
        size = f"relative differences from {there[low]:.1g} ({low}) to {there[high]:.1g} ({high})"
    where = "in its learning only, its rollout equal" if _learning_only(record) else "in its rollout"
    return f"{name}, trained by {short_version(record['trained_by'])} (from update {first}, {where}: {size})"


def _reproduced(cells: Cells) -> str:
    """What `python -m sweeps.reproduce` found: which cells the code of a later version retrained
    the beginning of and matched, bit for bit (their `reproduce.json`)."""
    found, missing = {}, []
    for (task, variant), (_, folder) in sorted(cells.items(), key=_task_order):
        name, path = f"{task.removeprefix('Multi')} {variant}", os.path.join(folder, reproduce.RESULT_FILE)
        if os.path.exists(path):
            with open(path) as f:
                found[name] = json.load(f)
        else:
            missing.append(name)
    if not found:
        return "No cell has been retrained to check it (`python -m sweeps.reproduce CELL`)."
    versions = sorted({short_version(r["code_version"]) for r in found.values()})
    updates = sorted({r["updates"] for r in found.values()})
    same = [name for name, r in found.items() if r["identical"]]
    differing = {name: r for name, r in found.items() if not r["identical"]}
    differ = [_difference(name, r) for name, r in differing.items()]
    return (f"Retrained by code version {', '.join(versions)} for their first {'/'.join(map(str, updates))} updates "
            f"(`python -m sweeps.reproduce`), {len(same)} of {len(found)} cells matched their records bit for bit"
            + (f"; differ: {'; '.join(differ)}" if differ else "")
            + (f"; not retrained: {', '.join(missing)}" if missing else "") + "."
            + (" " + ROUNDING_NOTE if any(map(_learning_only, differing.values())) else ""))


RACE_NOTE = (
    "The paper evaluates alone, the competitive part of the input zero, so a `Comp` or `Noi` policy "
    "meets at evaluation an input it never saw in training, while a `Decent` one saw zeros all along. "
    "The same final policies, run deterministically in their own training race (`python -m "
    "sweeps.race_eval`: N racers, the cell's competition mode, the mean over racers): race / alone "
    "near 1 says zeroing the input costs the policy nothing; well below 1, that the verdicts above, "
    "on solo returns as the paper's, understate what the policy does in the race.")


def _task_key(key: tuple[str, str]) -> int:
    """Sort key of a (task, variant): by task in the paper's order (the sort is stable: each
    task's cells stay in run order)."""
    return PAPER_TABLE_TASKS.index(key[0]) if key[0] in PAPER_TABLE_TASKS else len(PAPER_TABLE_TASKS)


def _task_order(item) -> int:
    """Sort key of a Cells item, by `_task_key`."""
    return _task_key(item[0])


def _race_table(cells: Cells) -> str:
    rows = []
    for (task, variant), (f, _) in sorted(cells.items(), key=_task_order):
        if "race_return_mean" in f:
            rows.append([task.removeprefix("Multi"), variant, f"{f['eval_return_mean']:.0f} ± {f['eval_return_std']:.0f}",
                         f"{f['race_return_mean']:.0f} ± {f['race_return_std']:.0f}", f"{f['race_ratio']:.2f}"])
    if not rows:
        return "No cell of several racers has finished yet."
    return tabulate(rows, ["task", "variant", "alone (the paper's evaluation)", "in its own race", "race / alone"],
                    tablefmt="github", disable_numparse=True, colalign=("left", "left", "right", "right", "right"))


IQM_NOTE = (
    "Each seed's final return divided by its task's SA mean, pooled over the tasks that have both "
    "cells, and the interquartile mean (IQM) of those scores with a 95 % stratified-bootstrap CI "
    "(rliable's method, `sweeps.stats.iqm_over_tasks`). 1 is SA's level; a variant's row is "
    "comparable with another's where both cover the same tasks.")


def _iqm_table(cells: Cells) -> str:
    iqm = stats.iqm_over_tasks(cells)
    if not iqm:
        return "No variant has finished beside SA on a task yet."
    sa_tasks = [t for t, v in cells if v == "SA"]
    rows = [[variant, f"{m:.3f}", f"[{lo:.3f}, {hi:.3f}]",
             ", ".join(t.removeprefix("Multi") for t, v in sorted(cells, key=_task_key) if v == variant and t in sa_tasks)]
            for variant, (m, lo, hi) in iqm.items()]
    return tabulate(rows, ["variant", "IQM (score 1: SA)", f"{stats.CONFIDENCE:.0%} CI", "tasks"], tablefmt="github",
                    disable_numparse=True)


CURVES_NOTE = (
    "Evaluation return alone, mean over seeds (shaded: ± std), one line per variant, against env "
    "steps (the paper's axis: what each cell's verdict compares) and against robot samples (the "
    "data a shared policy learned from: N per env step). Drawn by each grid's report.")


def _curves_table(cells: Cells, root: str) -> str:
    """Each grid's curve PNGs under `root`, a row per task: links relative to results/README.md."""
    rows = []
    for grid_dir in dict.fromkeys(os.path.dirname(d) for _, d in cells.values()):
        for task in dict.fromkeys(t for (t, _), (_, d) in sorted(cells.items(), key=_task_order)
                                  if os.path.dirname(d) == grid_dir):
            paths = [curve_path(grid_dir, task, x) for x in X_AXES]
            if all(map(os.path.exists, paths)):
                links = [f"![{os.path.basename(p)}]({os.path.relpath(p, root)})" for p in paths]
                rows.append([f"{task.removeprefix('Multi')} (`{os.path.basename(grid_dir)}`)", *links])
    if not rows:
        return "No grid's report has drawn curves yet."
    return tabulate(rows, ["task (grid)", *(f"against {label}" for label in X_AXES.values())], tablefmt="github")


PAPER_BUDGET_NOTE = (
    "The paper trained each cell for 30M env steps (50M for Walker2d), 30-50x this budget, with its "
    "full-batch PPO (`--budget paper`, a GPU job: the same commands with `--budget paper` on an "
    "accelerator, where `auto` picks the MJX backend).")
TREND_NOTE = (
    "So most verdicts are about early learning: whether competition speeds learning up, not where "
    "it converges. An effect that shows only near convergence, as the paper measured, is outside "
    "what this budget can test; its claims stay open there.")
LEVELLED_NOTE = ("Most cells had levelled off, so the verdicts are nearer to where learning converges "
                 "with these settings, though not with the paper's.")


def _trend_section(cells: Cells) -> str:
    """The paper's budget, and whether each finished cell was still learning at ours
    (`sweeps.stats.trend`), with the table behind it."""
    if not cells:
        return PAPER_BUDGET_NOTE
    rows, levelled = [], []
    for (task, variant), (_, folder) in sorted(cells.items(), key=_task_order):
        t = stats.trend(folder)
        if not t.still_rising:
            levelled.append(f"{task.removeprefix('Multi')} {variant} ({_pct(t.relative)})")
        rows.append([task.removeprefix("Multi"), variant, f"{t.first_update}-{t.last_update}", f"{t.before:.0f}",
                     f"{t.after:.0f}", _pct(t.relative), f"{t.rising} of {t.seeds}",
                     "-" if np.isnan(t.p_value) else f"{t.p_value:.2g}"])
    share = f"{100 * stats.TREND_SHARE:.0f} %"
    sentence = (f"At this budget {len(rows) - len(levelled)} of {len(rows)} finished cells were still rising "
                f"when they ended (each seed's mean evaluation return over the last {share} of its "
                f"evaluations against the {share} before: paired t-test over seeds, one-sided p < {ALPHA})"
                + (f"; levelled off: {', '.join(levelled)}" if levelled else "") + ". "
                + (TREND_NOTE if 2 * len(levelled) < len(rows) else LEVELLED_NOTE))
    table = tabulate(rows, ["task", "variant", f"last {share} (updates)", f"mean return, the {share} before",
                            f"mean return, last {share}",
                            "change", "seeds rising", "p"], tablefmt="github", disable_numparse=True,
                     colalign=("left", "left", "right", "right", "right", "right", "right", "right"))
    return "\n\n".join([PAPER_BUDGET_NOTE, sentence, table])


def _short(t: Test) -> str:
    """"Ant **supported** (+74.2 %; at equal robot samples -8.8 %)": the second part only where
    the two cells' racers differ, so that equal robot samples is another comparison."""
    e, r = t.env_steps, t.robot_samples
    other = parse(e.treatment).num_racers != parse(e.control).num_racers
    return (f"{e.task.removeprefix('Multi')} **{t.verdict}** ({_pct(e.relative)}"
            + (f"; at equal robot samples {_pct(r.relative)}" if other else "") + ")")


def _in_short(found: list[Test], powers: list[Power]) -> str:
    """One line per claim tested: its verdict and relative difference per task; then what the
    seeds could detect beside the paper's effects (`powers`: `power_of` each test)."""
    lines = []
    for claim in CLAIMS:
        mine = [t for t in found if t.claim is claim]
        if mine:
            lines.append(f"- {claim.text}: " + ", ".join(map(_short, mine)) + ".")
    relative = [p.relative for p in powers if p.relative is not None]
    with_effect = [p for p in powers if p.effect is not None and p.relative is not None]
    if relative:
        below = sum(abs(p.effect) < p.relative for p in with_effect)
        lines.append(f"- At these seeds' spread a two-sided t-test (p < {ALPHA}, before Holm's correction) finds "
                     f"with {100 * POWER:.0f} % power a difference of {100 * min(relative):.1f} to "
                     f"{100 * max(relative):.1f} % of the control; the paper's effect is smaller than that on "
                     f"{below} of the {len(with_effect)} tests that have one (below, \"What the seeds can tell apart\").")
    return "\n".join(lines)


def findings_markdown(cells: Cells, done: dict, table_finals: list[dict], root: str) -> str:
    """The whole of results/README.md, which lies in `root`; `done`: {grid: (cells done, cells in all)}."""
    found = tests(cells)
    powers = [power_of(t, cells) for t in found]  # for "In short" and the power table
    progress = ", ".join(f"`{g}` {d} of {n}" for g, (d, n) in done.items())
    counts = {v: sum(t.verdict == v for t in found) for v in ("supported", "not supported", "inconclusive")}
    missing = _missing(cells)
    parts = [
        "# Does competition help? The paper's claims at the CPU budget",
        f"Written by `python -m sweep table` and `python -m sweep ablation` from the records under "
        f"`results/` (`sweeps/findings.py`). Cells done: {progress}.",
        *(["## In short", _in_short(found, powers)] if found else []),
        "## What ran",
        _settings(cells) if cells else "No cell has finished yet.",
        *([_reproduced(cells)] if cells else []),
        "## The claims, tested",
        (__doc__.split("\n\n", 1)[1].strip()),
        f"Verdicts so far: {counts['supported']} supported, {counts['not supported']} not supported, "
        f"{counts['inconclusive']} inconclusive, of {len(found)} tests.",
        _claims_table(found) if found else "No claim has both of its cells yet.",
    ]
    if missing:
        parts += ["Still to run:", "\n".join(missing)]
    if found:
        parts += ["### What the seeds can tell apart", POWER_NOTE, _power_table(found, powers)]
    parts += ["## The table beside the paper's",
              "Returns alone, with the real-Gymnasium ratio (the share of the return the same policy "
              "keeps in Gymnasium's own v5 env); `table/report.md` has the per-grid statistics.",
              table_markdown(table_finals) if table_finals else "No `table` cell has finished yet.",
              "## Across tasks", IQM_NOTE, _iqm_table(cells),
              "## Learning curves", CURVES_NOTE, _curves_table(cells, root),
              "## Alone and in the race", RACE_NOTE, _race_table(cells),
              "## What the paper's budget would add", _trend_section(cells)]
    return "\n\n".join(parts) + "\n"


def write_findings(root: str, cells: Cells, done: dict, table_finals: list[dict]) -> str:
    path = os.path.join(root, FINDINGS_FILE)
    write_atomic(path, findings_markdown(cells, done, table_finals, root))
    return path
