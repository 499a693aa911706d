"""The `cpu` preset's tuning, tabulated: `python -m sweep tuning [ROOT]`.

`sweeps/tune_cpu_preset.sh` trains each candidate (the preset, or the preset with `--set`
overrides) into ROOT/<candidate>/table/<cell>/; this reads every finished cell back and writes
ROOT/tuning.md: per cell, each candidate's final evaluation return per seed and its mean, the
overrides that make it, and its wall time.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

from tabulate import tabulate

from mjx_race.atomic import write_atomic
from ppo.config import CPU_1M
from sweeps.grids import GRIDS, preset_for
from sweeps.stats import seed_returns

TUNING_ROOT = os.path.join("results", "tuning")


def finished_cells(root: str) -> list[dict]:
    """Every finished cell under root/<candidate>/<grid>/<cell>/final.json, with its candidate."""
    out = []
    for path in sorted(glob.glob(os.path.join(root, "*", "*", "*", "final.json"))):
        with open(path) as f:
            final = json.load(f)
        final["candidate"] = path.split(os.sep)[-4]
        final["per_seed"] = seed_returns(os.path.dirname(path)).tolist()
        # read at the robot samples of a 1M-step SA run: an N-racer race has seen N times more at the end
        at = min(final["robot_samples"], CPU_1M.total_env_steps)
        final["at_samples"] = (at, seed_returns(os.path.dirname(path), at))
        out.append(final)
    return out


def differences(config: dict, task: str) -> str:
    """The fields where a run's config differs from what the preset gives its task (its `--set`
    overrides; the cell's own sharing and critic input are left out)."""
    preset = preset_for(task, GRIDS["table"].budgets["cpu"]).to_record()
    own = {"policy_sharing", "critic_input", "total_env_steps"}
    diff = {k: v for k, v in config.items() if k not in own and preset.get(k) != v}
    return ", ".join(f"{k}={v}" for k, v in sorted(diff.items())) or "the preset"


def tuning_table(cells: list[dict]) -> str:
    rows = [
        [
            c["task"].removeprefix("Multi"),
            c["variant"],
            c["candidate"],
            differences(c["config"], c["task"]),
            f"{c['eval_return_mean']:.0f} ± {c['eval_return_std']:.0f}" if c.get("finite", True) else "failed",
            ", ".join(f"{r:.0f}" for r in c["per_seed"]),
            f"{c['at_samples'][1].mean():.0f} ± {c['at_samples'][1].std():.0f} at {c['at_samples'][0]:,}",
            f"{c['env_steps']:,}",
            f"{c['wall_s']:.0f}",
        ]
        for c in sorted(cells, key=lambda c: (c["task"], c["variant"], c["candidate"]))
    ]
    headers = [
        "task",
        "variant",
        "candidate",
        "differs from the preset in",
        "final eval return",
        "per seed",
        "at equal robot samples",
        "env steps",
        "wall s",
    ]
    return tabulate(rows, headers, tablefmt="github")


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(
        prog="python -m sweep tuning", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "root",
        nargs="?",
        default=TUNING_ROOT,
        metavar="ROOT",
        help=f"the candidates' folder, ROOT/<candidate>/<grid>/<cell>/ (default {TUNING_ROOT})",
    )
    args = parser.parse_args(argv)
    cells = finished_cells(args.root)
    if not cells:
        raise SystemExit(f"no finished cell under {args.root}/<candidate>/<grid>/<cell>/")
    table = tuning_table(cells)
    write_atomic(os.path.join(args.root, "tuning.md"), f"# The cpu preset's tuning\n\n{table}\n")
    print(table)
    return table


if __name__ == "__main__":
    main()
