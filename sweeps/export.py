"""A sweep cell's policies as a file beside its records (`ppo.policy`), and the cell's policies
read back from its checkpoint or, without one (a clone: checkpoints are not committed), that file.

Every finished cell writes CELL/policies.msgpack (`runner.run_cell`, before final.json). `python -m
sweep export CELL [CELL ...]` writes it from a finished cell's newest checkpoint (cells finished
before the file existed, whose checkpoint is still here); `--onnx DIR` also writes one ONNX model
per seed (`ppo.onnx_export`: the deterministic action of a raw observation, without JAX).
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from ppo import checkpoint
from ppo import policy as policy_file
from sweeps.records import final_evaluations, final_policies, final_record
from sweeps.variants import parse


def write_policies(folder: str, trainer, state, variant, code_version: str) -> str | None:
    """Writes folder/POLICY_FILE of a seed-batched `state` [S] of `trainer`, trained as `variant`
    (a `sweeps.variants.Variant`); every process calls it (the gather), process 0 writes."""
    arrays = policy_file.policy_arrays(state)
    update = int(np.max(np.asarray(_host(state.update))))
    seeds = int(arrays["normalizer"]["mean"].shape[0])
    meta = policy_file.describe(trainer, seeds, update, variant.competition, variant.name, code_version)
    if jax.process_index() != 0:
        return None
    return policy_file.save_policies(os.path.join(folder, policy_file.POLICY_FILE), meta, arrays)


def _host(x):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(x, tiled=True)
    return jax.device_get(x)


def export_cell(folder: str) -> str:
    """Writes folder/POLICY_FILE from the finished cell's newest checkpoint (which must be at its
    final update); the code version is the one its final record names (the code that trained it)."""
    update, _ = final_evaluations(folder)
    trainer, state = final_policies(folder, update)  # NoCheckpoint, ValueError: not here, not finished
    final = final_record(folder)
    version = final.get("platform", {}).get("code_version", "unknown")
    path = write_policies(folder, trainer, state, parse(final["variant"]), version)
    if path is None:  # `python -m sweep export` is one process, process 0
        raise RuntimeError(
            f"export_cell runs in one process; this is process {jax.process_index()}, and only process 0 writes the policy file"
        )
    return path


def cell_policies(folder: str, update: int):
    """(trainer, seed-batched state [S]) of the finished cell: its newest checkpoint's, which must be
    at `update`; without a checkpoint, its policy file's (`ppo.policy.evaluation_state`: the same
    actions and evaluations), which must be at `update` too. Neither: checkpoint.NoCheckpoint."""
    try:
        return final_policies(folder, update)
    except checkpoint.NoCheckpoint as err:
        path = os.path.join(folder, policy_file.POLICY_FILE)
        if not os.path.exists(path):
            raise checkpoint.NoCheckpoint(f"{err}; nor a policy file {path!r}") from None
    meta, _ = policy_file.read_policies(path)
    if meta.update != update:
        raise ValueError(
            f"{path} is at update {meta.update}, but {folder}/evals.jsonl ends at update {update}: a policy file of another run"
        )
    return policy_file.evaluation_state(path)


def main(argv=None) -> list[str]:
    """`python -m sweep export CELL [CELL ...] [--onnx DIR]`: the policy files written, then the
    ONNX models."""
    parser = argparse.ArgumentParser(
        prog="python -m sweep export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "cells", nargs="+", help="finished sweep cell folders with a checkpoint, e.g. results/table/MultiAnt__5A-Sh-Decent-Comp"
    )
    parser.add_argument(
        "--onnx",
        metavar="DIR",
        default=None,
        help="also write one ONNX model per seed (and racer) into DIR (DIR/CELL with "
        "several cells); a cell without a checkpoint converts its policy file",
    )
    args = parser.parse_args(argv)
    written = []
    for folder in args.cells:
        try:
            path = _policy_file_of(folder, convert=args.onnx is not None)
        except (FileNotFoundError, ValueError) as err:  # NoCheckpoint is a FileNotFoundError
            raise SystemExit(f"python -m sweep export {folder}: {err}") from None
        written.append(path)
        if args.onnx is not None:
            from ppo.onnx_export import write_onnx  # the `export` extra: onnx

            name = os.path.basename(os.path.normpath(folder))
            where = args.onnx if len(args.cells) == 1 else os.path.join(args.onnx, name)
            written += write_onnx(path, where)
            print(f"{folder}: wrote {len(written) - written.index(path) - 1} ONNX models into {where}")
    return written


def _policy_file_of(folder: str, convert: bool) -> str:
    """The cell's policy file written from its checkpoint; with `convert`, where the cell has no
    checkpoint, its policy file as it is."""
    existing = os.path.join(folder, policy_file.POLICY_FILE)
    try:
        path = export_cell(folder)
    except checkpoint.NoCheckpoint:
        if not (convert and os.path.exists(existing)):
            raise
        print(f"{folder}: no checkpoint; converting its {policy_file.POLICY_FILE}")
        return existing
    print(f"{folder}: wrote {path} ({os.path.getsize(path):,} bytes)")
    return path
