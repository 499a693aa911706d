"""The first line of results/README.md's "In short": what the records conclude about the paper's
main claim (competition improves a shared policy), at which budget, and what is still open: the
mechanism cells (`results/mechanism/gap.md`) and the 5x longer run (`results/long`)."""

from __future__ import annotations

import json
import os

from sweeps import claims, gap, longrun, sensitivity, stats
from sweeps.grids import GRIDS
from sweeps.text import task_names
from sweeps.variants import parse

MECHANISM_GRID, LONG_GRID = "mechanism", "long"


def competition_tests(found: list[sensitivity.Sensitivity]) -> list[sensitivity.Sensitivity]:
    """The tests of N-racer Comp against N-racer Decent (shared policy) on the tasks the paper sees
    a gain on: the main claim at every N."""
    return [
        s
        for s in found
        if s.test.env_steps.task in claims.IMPROVED_TASKS
        and s.test.claim.treatment.endswith("A-Sh-Decent-Comp")
        and s.test.claim.control == s.test.claim.treatment.removesuffix("-Comp")
    ]


def _finished(root: str, grid: str) -> list[dict]:
    """The final records of `grid`'s finished cells under `root`, in the grid's run order."""
    out = []
    for task, variant in GRIDS[grid].run_order():
        path = os.path.join(root, grid, f"{task}__{variant}", "final.json")
        if os.path.exists(path):
            with open(path) as f:
                out.append(json.load(f))
    return out


def _verdict(supported: int, not_supported: int, tests: int) -> str:
    if supported == 0 and not_supported > 0:
        return "no test finds that competition improves a shared policy here"
    if supported > tests / 2:
        return "competition improves a shared policy on most of the tests here"
    return "the tests do not settle whether competition improves a shared policy here"


def _worse(s: sensitivity.Sensitivity) -> bool:
    """Whether a test finds the treatment worse by Welch's test (Holm), not only short of the
    paper's effect."""
    c = s.test.env_steps
    return c.p_holm < stats.ALPHA and c.difference < 0


def _how_not_supported(tests: list[sensitivity.Sensitivity]) -> str:
    """How many of the `not supported` tests find Comp worse by Welch's test and how many only rule
    the paper's gain out, as a sentence after a space; "" where there are none."""
    if not tests:
        return ""
    worse = sum(map(_worse, tests))
    short = len(tests) - worse
    parts = [
        f"{worse} {'finds' if worse == 1 else 'find'} Comp worse by Welch's test" if worse else "",
        f"{short} only {'rules' if short == 1 else 'rule'} the paper's gain out" if short else "",
    ]
    return f" Of the {len(tests)} not supported, {' and '.join(filter(None, parts))}."


def _mechanisms(root: str) -> str:
    """What the mechanism cells that have run say, as a sentence."""
    finals = _finished(root, MECHANISM_GRID)
    gaps = [
        g
        for f in finals
        if parse(f["variant"]).competition != "none"
        if (g := gap.gap_of(f["task"], f["variant"], os.path.join(root, MECHANISM_GRID), os.path.join(root, "table")))
    ]
    total = len(GRIDS[MECHANISM_GRID].run_order())
    if not gaps:
        return f"No mechanism cell has run yet ({len(finals)} of {total})."
    twins = sum(parse(f["variant"]).competition == "none" for f in finals)
    return (
        f"The share of the Comp-Decent gap each mechanism cell closes (1 - the gap with it / the gap without "
        f"it, on the primary endpoint; 1: all of it, 0: none, below 0: it widens), with its 95 % CI "
        f"(`results/mechanism/gap.md`, which says what each mechanism changes; {len(finals)} of its {total} "
        f"cells run, {twins} of them {'a Decent twin' if twins == 1 else 'Decent twins'}). {gap.readings_sentence(gaps)}"
    )


def _long(root: str) -> str:
    """What the long cells that have run say about Comp against Decent, as a sentence."""
    finals = _finished(root, LONG_GRID)
    total = len(GRIDS[LONG_GRID].run_order())
    folders = {  # a run that produced NaN failed: it tests nothing
        (f["task"], f["variant"]): os.path.join(root, LONG_GRID, f"{f['task']}__{f['variant']}") for f in finals if f["finite"]
    }
    end = max((f["env_steps"] for f in finals), default=0)
    pair = [
        t
        for t in longrun.long_tests(folders, os.path.join(root, "table"), end)
        if (t.claim.treatment, t.claim.control) == longrun.MAIN_PAIR and t.env_steps == end
    ]

    def still_open(where: str, counted: bool) -> str:
        count = "" if counted else f" ({len(finals)} of its {total} cells)"
        return f"Whether the gap closes{where} with a 5x longer run is open until the `long` grid has run{count}."

    if not pair:
        return still_open("", counted=False)
    tested = "; ".join(
        f"{t.task.removeprefix('Multi')} {100 * t.comparison['relative']:+.1f} % (**{t.verdict}**"
        + ("" if t.claim.improves else ", the paper's claim of no gain there")
        + ")"
        for t in pair
    )
    found = (
        f"At {end:,} env steps (`results/long/long.md`, {len(finals)} of its {total} cells run), "
        f"3A-Sh-Decent-Comp against 3A-Sh-Decent on the primary endpoint: {tested}."
    )
    untested = [task for task in claims.IMPROVED_TASKS if task not in {t.task for t in pair}]
    if len(untested) == len(claims.IMPROVED_TASKS):
        return f"{found} {still_open(' where the paper claims a gain', counted=True)}"
    return f"{found} The pairs on {task_names(untested)} have not run yet." if untested else found


def conclusion_line(found: list[sensitivity.Sensitivity], cells: claims.Cells, root: str) -> str:
    """ "In short"'s first item (a line, then the mechanism's and the long run's as sub-items);
    `found`: the page's tests under every alternative."""
    mine = competition_tests(found)
    if not mine:
        return ""
    count = {v: sum(s.test.verdict == v for s in mine) for v in ("supported", "not supported", "inconclusive")}
    robust = {v: sum(s.test.verdict == v and s.robust for s in mine) for v in count}
    how = _how_not_supported([s for s in mine if s.test.verdict == "not supported"])
    steps = ", ".join(f"{s:,}" for s in sorted({c.env_steps for c in cells.values()}))
    return (
        f"- **What this concludes, at {steps} env steps per run** (the `cpu` preset; the paper compares "
        f"after 30M-50M, converged): {_verdict(count['supported'], count['not supported'], len(mine))}. The "
        f"{len(mine)} tests of Comp against Decent with 2 to 5 racers on "
        f"{task_names(claims.IMPROVED_TASKS)}: {count['supported']} supported "
        f"({robust['supported']} robust), {count['not supported']} not supported ({robust['not supported']} robust), "
        f"{count['inconclusive']} inconclusive.{how}\n  - {_mechanisms(root)}\n  - {_long(root)}"
    )
