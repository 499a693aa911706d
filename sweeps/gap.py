"""How much of the Comp-Decent gap a mechanism closes (`results/mechanism/gap.md`).

A mechanism cell (`3A-Sh-Decent-Comp+rival-fixed-scale`, ...) is read against the plain pair of
its task and racer count in `results/table`: the gap is Decent's score minus the plain treated
variant's (Comp, or Noi for a noise mechanism). A mechanism that changes only the treated variant
closes (treated+m - treated) / gap of it; one that changes Decent too (own-x, layernorm) is read
against its own Decent+m where that cell has run: 1 - (Decent+m - treated+m) / gap (until then
as one of the treated variant only, and the page says so). 1 closes the gap, 0 leaves it, below
0 widens it. A mechanism of both can close the gap by lowering Decent+m more than treated+m: the
Decent twin column below shows which. Scores are the means over seeds of each seed's primary
endpoint (its mean over the last tenth of its evaluations, `stats.primary_returns`), not the last
evaluation that `results/table/table.md` shows, so the two pages' means differ. The 95 % CI
resamples every cell's seeds on its own (a percentile bootstrap, fixed seed), as the cells are
independent runs; it is not adjusted for the page's several cells, and with 10 seeds per cell a
percentile bootstrap is somewhat narrower than a t interval. `rival-spread-scale`'s scales were
set from this grid's first cells, so its cells follow up what those showed; they are not a test
planned before the data.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from tabulate import tabulate

from mjx_race.atomic import write_atomic
from mjx_race.base import PAIR_SIZE
from ppo import policy as policy_file
from sweeps import stats
from sweeps.records import CellResult
from sweeps.text import plural
from sweeps.variants import MECHANISMS, Variant, parse

GAP_FILE = "gap.md"
RESAMPLES = 10_000
SEED = 0


@dataclasses.dataclass(frozen=True)
class Gap:
    """One mechanism cell against the plain cells of its task and racer count."""

    task: str
    variant: str
    """The mechanism cell's variant (`3A-Sh-Decent-Comp+own-x`)."""
    control: str
    """The plain Decent cell (table) or its mechanism twin, whichever the closed share uses."""
    treated: float
    plain: float
    decent: float
    closed: float
    """Share of the plain gap closed (1: all of it)."""
    ci: tuple[float, float]
    twin: float | None = None
    """The Decent twin's score (Decent+m) where the share is read against it, else None."""
    twin_pending: bool = False
    """The mechanism also changes Decent but its Decent twin has not run: read against the table's Decent."""


def _decent_name(v: Variant) -> str:
    return dataclasses.replace(v, competition="none", mechanism="").name


def _closed(treated: np.ndarray, plain: np.ndarray, decent: np.ndarray, twin: np.ndarray | None) -> float:
    gap = decent.mean() - plain.mean()
    if twin is None:
        return float((treated.mean() - plain.mean()) / gap)
    return float(1.0 - (twin.mean() - treated.mean()) / gap)


def _bootstrap(
    samples: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None], rng: np.random.Generator
) -> tuple[float, float]:
    """Percentile CI of `_closed` over independent resamples of each cell's seeds (`_closed`'s
    arguments, drawn in their order)."""

    def drawn(s: np.ndarray) -> np.ndarray:
        return s[rng.integers(0, len(s), len(s))]

    treated, plain, decent, twin = samples
    draws = []
    for _ in range(RESAMPLES):
        draws.append(_closed(drawn(treated), drawn(plain), drawn(decent), None if twin is None else drawn(twin)))
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return float(lo), float(hi)


def gap_of(task: str, variant: str, mechanism_root: str, table_root: str) -> Gap | None:
    """The Gap of a finished mechanism cell, None where a plain cell it needs has not run."""
    v = parse(variant)
    plain, decent = dataclasses.replace(v, mechanism="").name, _decent_name(v)
    folders = [os.path.join(table_root, f"{task}__{name}") for name in (plain, decent)]
    twin_name = dataclasses.replace(v, competition="none").name
    twin = os.path.join(mechanism_root, f"{task}__{twin_name}")
    if not all(os.path.exists(os.path.join(f, "final.json")) for f in folders):
        return None
    treated = stats.primary_returns(os.path.join(mechanism_root, f"{task}__{variant}"))
    plain_s, decent_s = map(stats.primary_returns, folders)
    changes_decent = twin_name != variant and "none" in MECHANISMS[v.mechanism].competitions
    twin_ran = changes_decent and os.path.exists(os.path.join(twin, "final.json"))
    twin_s = stats.primary_returns(twin) if twin_ran else None
    samples = (treated, plain_s, decent_s, twin_s)
    # until its Decent twin has run, a mechanism of both is read as one of the treated variant only
    pending = changes_decent and not twin_ran
    control = twin_name if twin_ran else decent + (f" (table; {twin_name} not run yet)" if pending else "")
    return Gap(
        task,
        variant,
        control,
        float(treated.mean()),
        float(plain_s.mean()),
        float(decent_s.mean()),
        _closed(*samples),
        _bootstrap(samples, np.random.default_rng(SEED)),
        None if twin_s is None else float(twin_s.mean()),
        pending,
    )


def gap_markdown(gaps: list[Gap]) -> str:
    rows = [
        [
            g.task.removeprefix("Multi"),
            g.variant,
            f"{g.treated:.0f}",
            f"{g.plain:.0f}",
            f"{g.decent:.0f}",
            "-" if g.twin is None else f"{g.twin:.0f}",
            g.control,
            f"{g.closed:+.2f} [{g.ci[0]:+.2f}, {g.ci[1]:+.2f}]",
        ]
        for g in gaps
    ]
    headers = [
        "task",
        "mechanism cell",
        "its score",
        "plain treated (table)",
        "Decent (table)",
        "its Decent twin (Decent+m)",
        "read against",
        "share of the gap closed [95 % CI]",
    ]
    return tabulate(rows, headers, tablefmt="github") if rows else "No mechanism cell with its plain cells yet."


READINGS = ("closes some of it", "no change told apart from 0", "widens it")


def reading(g: Gap) -> str:
    """What a Gap's 95 % CI says (one of READINGS): it closes some of the gap (the CI lies above
    0), widens it (below 0), or neither."""
    low, high = g.ci
    closes, unclear, widens = READINGS
    return closes if low > 0 else widens if high < 0 else unclear


def described(g: Gap) -> str:
    """A Gap as the sentences name it: its cell, the share it closes and its 95 % CI."""
    twin = " (read against the table's Decent: its Decent twin has not run)" if g.twin_pending else ""
    return f"{g.task.removeprefix('Multi')} {g.variant} {g.closed:+.2f} [{g.ci[0]:+.2f}, {g.ci[1]:+.2f}]{twin}"


def readings_sentence(gaps: list[Gap], flag_explored: bool = True) -> str:
    """Which mechanism cells close the gap, by their CIs, with each one's share and CI, readings in
    READINGS' order, as a sentence; "" where none has run. `flag_explored`: say that
    `rival-spread-scale`'s scales came from the grid's first cells, where one of its cells is read
    (gap.md says it in its method text)."""
    if not gaps:
        return ""
    named = {r: [described(g) for g in gaps if reading(g) == r] for r in READINGS}
    parts = "; ".join(f"{r}: {', '.join(cells)}" for r, cells in named.items() if cells)
    closing = len(named[READINGS[0]])
    verdict = (
        f"{closing} of the {len(gaps)} mechanism cells {'closes' if closing == 1 else 'close'} some of the gap"
        if closing
        else f"none of the {len(gaps)} mechanism cells closes any of the gap"
    )
    explored = (
        " `rival-spread-scale`'s scales were set from this grid's first cells."
        if flag_explored and any(parse(g.variant).mechanism == "rival-spread-scale" for g in gaps)
        else ""
    )
    return f"By their 95 % CIs (not adjusted for the {plural(len(gaps), 'cell')}), {verdict} ({parts}).{explored}"


def mechanisms_markdown() -> str:
    """What each mechanism changes (`sweeps.variants.MECHANISMS`), as a list."""
    return "\n".join(f"- `{name}`: {m.text}." for name, m in MECHANISMS.items())


@dataclasses.dataclass(frozen=True)
class RivalInputs:
    """A cell's competitive entries over its whole training, as its running normaliser tracked
    them (its policy file's statistics; the racer's own zero slot pooled in, as the normaliser
    pools it): the std of the forward gap (m) and of the speed difference (m/s), the mean over
    seeds and slots, and the same as the networks saw them."""

    task: str
    variant: str
    x_std: float
    v_std: float
    seen_x: float
    """1 under the running normaliser (it standardises them); x_std / rival_x_scale at a fixed scale,
    before the networks' clip."""
    seen_v: float


def rival_inputs(task: str, variant: str, folder: str) -> RivalInputs | None:
    """The RivalInputs of a finished cell, None where it has no policy file or no running
    statistics (`normalize_obs` off)."""
    if not os.path.exists(os.path.join(folder, policy_file.POLICY_FILE)):
        return None
    meta, arrays = policy_file.read_policies(folder)
    cfg = policy_file.policy_config(meta)
    if not cfg.normalize_obs:
        return None
    var = np.asarray(arrays["normalizer"]["var"])[..., meta.obs.competitive_start :]  # [S, (N,) slots * pair]
    std = np.sqrt(var).reshape(-1, meta.obs.obs_slots, PAIR_SIZE)  # [x gap, v gap] per slot
    x, v = float(std[..., 0].mean()), float(std[..., 1].mean())
    fixed = cfg.rival_obs == "fixed_scale"
    seen = (x / cfg.rival_x_scale, v / cfg.rival_v_scale) if fixed else (1.0, 1.0)
    return RivalInputs(task, variant, x, v, *seen)


def rival_inputs_markdown(rows: list[RivalInputs]) -> str:
    table = [[r.task.removeprefix("Multi"), r.variant, r.x_std, r.v_std, r.seen_x, r.seen_v] for r in rows]
    headers = ["task", "mechanism cell", "x gap std (m)", "v gap std (m/s)", "as the networks see them (before the clip): x", "v"]
    if not table:
        return "No mechanism cell with a policy file yet."
    return tabulate(table, headers, tablefmt="github", floatfmt=".2f")


RIVAL_INPUTS_TEXT = (
    "## The rival inputs in training\n\nThe std of each Comp mechanism cell's competitive entries over "
    "its whole training, as its running normaliser tracked them (`gap.rival_inputs`, from its policy "
    "file; the mean over seeds and rival slots, the racer's own zero slot pooled in, as the normaliser "
    "pools it), and the same as its networks saw them: the running normaliser standardises them to 1; "
    "a fixed scale (`rival-fixed-scale`: 1 m and 1 m/s; `rival-spread-scale`: "
    "`sweeps.variants.RIVAL_SPREAD`) divides them by the scale. These columns are before the networks' "
    "clip at 10, so a std near or above 10 means many of its inputs were clipped. "
    "`rival-spread-scale` sets each task's scale to the spread its gaps reached in the first cells here, "
    "so that late in training they reach the networks at about the scale the running normaliser gives "
    "them, while an early race's centimetre gaps stay small, where the running normaliser blows them "
    "up to 1. Cells without running statistics (`layernorm`) are left out."
)


def write_gap(mechanism_root: str, table_root: str, finals: list[CellResult]) -> str:
    """Writes mechanism_root/GAP_FILE from the finished mechanism cells `finals`; returns its path."""
    found = [
        g
        for f in finals
        if parse(f.variant).mechanism and parse(f.variant).competition != "none"
        if (g := gap_of(f.task, f.variant, mechanism_root, table_root)) is not None
    ]
    inputs = [
        r
        for f in finals
        if parse(f.variant).competition == "relative"
        if (r := rival_inputs(f.task, f.variant, os.path.join(mechanism_root, f"{f.task}__{f.variant}"))) is not None
    ]
    parts = [
        "# How much of the Comp-Decent gap each mechanism closes",
        " ".join(__doc__.split("\n\n", 1)[1].split()),  # the title says its first line
        "The mechanisms (`sweeps.variants.MECHANISMS`):\n\n" + mechanisms_markdown(),
        readings_sentence(found, flag_explored=False),
        gap_markdown(found),
        RIVAL_INPUTS_TEXT,
        rival_inputs_markdown(inputs),
    ]
    text = "\n\n".join(filter(None, parts)) + "\n"
    path = os.path.join(mechanism_root, GAP_FILE)
    write_atomic(path, text)
    return path
