"""`python -m sweep tensorboard RESULTS_DIR [--logdir DIR]`: a sweep's records as TensorBoard event
files (tensorboardX, the `export` extra), one run per cell and seed, then `tensorboard --logdir DIR`.

Every cell folder under RESULTS_DIR (one holding metrics.parquet or metrics.jsonl) becomes the runs
DIR/<its path under RESULTS_DIR>/seed_S, rewritten whole each time: `train/<name>` for every
training metric of every update (returns, losses, KL, entropy, ...), `eval/<name>` for every
evaluation (return, length, distance, throughput, wall time), each at its env step.
"""

from __future__ import annotations

import argparse
import os
import shutil

from sweeps.records import METRICS_JSONL, METRICS_PARQUET, read_jsonl, read_metrics

NOT_SCALARS = ("update", "seed", "env_steps", "robot_samples")  # a record's keys, not its curves
DEFAULT_LOGDIR = "runs"  # TensorBoard's and PyTorch's usual folder


def cell_folders(results: str) -> list[str]:
    """Every cell folder (one holding metrics.parquet, a finished cell's, or metrics.jsonl) under
    `results`, sorted."""
    return sorted(root for root, _, files in os.walk(results) if METRICS_PARQUET in files or METRICS_JSONL in files)


def write_cell(folder: str, logdir: str) -> list[str]:
    """Writes the cell's runs logdir/seed_S (replacing any there); returns their folders."""
    from tensorboardX import SummaryWriter  # the `export` extra: only where event files are written

    metrics = read_metrics(folder)
    evals_path = os.path.join(folder, "evals.jsonl")
    evals = read_jsonl(evals_path) if os.path.exists(evals_path) else []
    runs = []
    for seed in sorted({r["seed"] for r in metrics}):
        run = os.path.join(logdir, f"seed_{seed}")
        shutil.rmtree(run, ignore_errors=True)  # a rewrite, never events appended to an old run's
        with SummaryWriter(run) as writer:
            for prefix, records in (("train", metrics), ("eval", evals)):
                for record in (r for r in records if r["seed"] == seed):
                    _add(writer, prefix, record)
        runs.append(run)
    return runs


def _add(writer, prefix: str, record: dict) -> None:
    step = int(record.get("env_steps", record["update"]))
    for name, value in record.items():
        if name not in NOT_SCALARS and isinstance(value, (int, float)) and not isinstance(value, bool):
            writer.add_scalar(f"{prefix}/{name}", float(value), step)


def write_results(results: str, logdir: str) -> list[str]:
    """Every cell under `results` as runs under `logdir`; the run folders written."""
    cells = cell_folders(results)
    if not cells:
        raise SystemExit(
            f"python -m sweep tensorboard: no cell (a folder with {METRICS_PARQUET} or {METRICS_JSONL}) under {results!r}"
        )
    return [run for cell in cells for run in write_cell(cell, os.path.join(logdir, os.path.relpath(cell, results)))]


def main(argv=None) -> list[str]:
    parser = argparse.ArgumentParser(
        prog="python -m sweep tensorboard", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("results", help="a results folder, a grid's folder or one cell's, e.g. results/quick")
    parser.add_argument("--logdir", default=DEFAULT_LOGDIR, help=f"where the runs go (default {DEFAULT_LOGDIR}/)")
    args = parser.parse_args(argv)
    runs = write_results(args.results, args.logdir)
    print(f"wrote {len(runs)} runs under {args.logdir}: tensorboard --logdir {args.logdir}")
    return runs
