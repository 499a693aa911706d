"""Checkpoints of a whole `TrainState` (parameters, optimiser, normaliser, worlds, key, update
count) with orbax, plus the run's config as JSON beside it."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp

from ppo.config import PPOConfig
from ppo.train import TrainState

CONFIG_FILE = "ppo_config.json"
KEEP = 2  # newest checkpoints kept per directory: the latest, and one to fall back on


def save(directory: str, state: TrainState, cfg: PPOConfig, step: int | None = None,
         extra: dict | None = None, keep: int = KEEP) -> str:
    """Writes `state` under directory/update_<step> and removes all but the newest `keep`.

    Complete only once its config file is there (written last, atomically): `latest` skips the
    rest. `step` defaults to `state.update` (its max for a seed-batched state [S]). Every process
    of a multi-host run calls it (orbax writes the shards); process 0 writes the config.
    """
    step = int(np.max(np.asarray(state.update))) if step is None else step
    path = os.path.abspath(os.path.join(directory, f"update_{step:08d}"))
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(path, _payload(state), force=True)
    if jax.process_index() == 0:
        meta = {"config": dataclasses.asdict(cfg), "update": step, **(extra or {})}
        write_atomic(os.path.join(path, CONFIG_FILE), json.dumps(meta, indent=1))
        for old in _complete(directory)[:-keep]:
            shutil.rmtree(os.path.join(directory, old), ignore_errors=True)
    return path


def write_atomic(path: str, text: str) -> None:
    """Writes `text` to a temporary name, then renames it: readers see the old file or the new."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def latest(directory: str) -> str | None:
    """The newest complete checkpoint under `directory`, or None."""
    done = _complete(directory)
    return os.path.join(directory, done[-1]) if done else None


def _complete(directory: str) -> list[str]:
    if not os.path.isdir(directory):
        return []
    return [d for d in sorted(os.listdir(directory))
            if d.startswith("update_") and os.path.exists(os.path.join(directory, d, CONFIG_FILE))]


def update_of(path: str) -> int:
    """Updates done by the checkpoint at `path`."""
    with open(os.path.join(path, CONFIG_FILE)) as f:
        return int(json.load(f)["update"])


def restore(path: str, like: TrainState) -> TrainState:
    """The TrainState saved at `path`, with the structure and shardings of `like`."""
    if not os.path.exists(os.path.join(path, CONFIG_FILE)):
        raise FileNotFoundError(f"no complete checkpoint at {path!r} (missing {CONFIG_FILE})")
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])  # for `like` leaves on the host

    def target(x):  # the shardings of `like`, whatever devices the checkpoint was written from
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=getattr(x, "sharding", here))

    abstract = jax.tree.map(target, _payload(like))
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


def resolve(path: str) -> str:
    """A checkpoint folder from itself, a folder of checkpoints, or a sweep cell's folder."""
    for candidate in (path, os.path.join(path, "ckpt")):
        if os.path.exists(os.path.join(candidate, CONFIG_FILE)):
            return candidate
        found = latest(candidate)
        if found:
            return found
    raise FileNotFoundError(f"no complete checkpoint at or under {path!r} (looked for {CONFIG_FILE} "
                            f"in it, in its update_* folders and in its ckpt/ folder)")


def load(path: str):
    """(trainer, state, meta) of the checkpoint at or under `path` (see `resolve`); `state` is
    seed-batched [S, ...] when meta has `seeds` (a sweep or `ppo.fit` checkpoint)."""
    from mjx_race import from_spec  # the env package stays importable without ppo
    from ppo.train import make_train

    path = resolve(path)
    with open(os.path.join(path, CONFIG_FILE)) as f:
        meta = json.load(f)
    if "env" not in meta:
        raise ValueError(f"{path!r} names no environment (saved without `extra={{'env': env.spec()}}`)")
    trainer = make_train(from_spec(meta["env"]), load_config(path))
    init = jax.vmap(trainer.init) if "seeds" in meta else trainer.init
    keys = jax.ShapeDtypeStruct((meta["seeds"], 2) if "seeds" in meta else (2,), np.uint32)
    like = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), jax.eval_shape(init, keys))
    return trainer, restore(path, like), meta
