"""Checkpoints of a whole `TrainState` (parameters, optimiser, normaliser, worlds, key, update
count) with orbax, plus the run's config as JSON beside it."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp

from ppo.config import PPOConfig
from ppo.train import TrainState

CONFIG_FILE = "ppo_config.json"


def save(directory: str, state: TrainState, cfg: PPOConfig, extra: dict | None = None) -> str:
    """Writes `state` under directory/update_<n> (atomically: orbax finalises by rename)."""
    step = int(np.max(np.asarray(state.update)))  # a seed-batched state has update [S]
    path = os.path.abspath(os.path.join(directory, f"update_{step:08d}"))
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(path, _payload(state), force=True)
    meta = {"config": dataclasses.asdict(cfg), "update": step, **(extra or {})}
    write_atomic(os.path.join(path, CONFIG_FILE), json.dumps(meta, indent=1))
    return path


def write_atomic(path: str, text: str) -> None:
    """Writes `text` to a temporary name, then renames it: readers see the old file or the new."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def latest(directory: str) -> str | None:
    """The newest complete checkpoint under `directory`, or None."""
    if not os.path.isdir(directory):
        return None
    done = [d for d in sorted(os.listdir(directory))
            if d.startswith("update_") and os.path.exists(os.path.join(directory, d, CONFIG_FILE))]
    return os.path.join(directory, done[-1]) if done else None


def restore(path: str, like: TrainState) -> TrainState:
    """The TrainState saved at `path`, with the structure of `like` (e.g. `trainer.init(key)`)."""
    if not os.path.exists(os.path.join(path, CONFIG_FILE)):
        raise FileNotFoundError(f"no complete checkpoint at {path!r} (missing {CONFIG_FILE})")
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), _payload(like))
    with ocp.StandardCheckpointer() as ckpt:
        saved = ckpt.restore(os.path.abspath(path), abstract)
    leaves, treedef = jax.tree.flatten(like)
    return jax.tree.unflatten(treedef, [saved.get(str(i), x) for i, x in enumerate(leaves)])


def _payload(state: TrainState) -> dict:
    """The state's leaves by index, less the zero-size ones (MJX data has some; orbax refuses
    them, and `restore` takes them from its `like`)."""
    return {str(i): x for i, x in enumerate(jax.tree.leaves(state)) if np.size(x) > 0}


def load_config(path: str) -> PPOConfig:
    with open(os.path.join(path, CONFIG_FILE)) as f:
        raw = json.load(f)["config"]
    raw["hidden_sizes"] = tuple(raw["hidden_sizes"])
    return PPOConfig(**raw)
