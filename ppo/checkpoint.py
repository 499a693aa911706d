"""Checkpoints of a whole `TrainState` (parameters, optimiser, normaliser, worlds, key, update
count) with orbax, plus the run's config as JSON beside it.

Leaves are stored under their tree path (`actor.params.MLP_0.Dense_0.kernel`), so a restore into a
state of another structure names the leaves that differ instead of misassigning them; a checkpoint
from code whose leaves had other names is such a mismatch too (none is renamed on the way in). A
resume (`restore_latest`) falls back on the previous checkpoint where the newest does not read
back. Orbax's noise around all this is quieted in `ppo._orbax_quiet`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjx_race.atomic import write_atomic
from ppo import _orbax_quiet
from ppo.config import PPOConfig
from ppo.train import TrainState

CONFIG_FILE = "ppo_config.json"
KEEP = 2  # newest checkpoints kept per directory: the latest, and one to fall back on
NAMES_SHOWN = 6  # leaf names an error lists before "... (n in all)"
ROOT_KEY = "root"  # the key of a state that is a single leaf (an empty tree path)
ORBAX_JSON_FILES = ("_CHECKPOINT_METADATA", "_METADATA")  # orbax's metadata beside the arrays


def save(
    directory: str, state: TrainState, cfg: PPOConfig, step: int | None = None, extra: dict | None = None, keep: int = KEEP
) -> str:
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


def latest(directory: str) -> str | None:
    """The newest complete checkpoint under `directory`, or None."""
    done = _complete(directory)
    return os.path.join(directory, done[-1]) if done else None


def _complete(directory: str) -> list[str]:
    if not os.path.isdir(directory):
        return []
    return [
        d
        for d in sorted(os.listdir(directory))
        if d.startswith("update_") and os.path.exists(os.path.join(directory, d, CONFIG_FILE))
    ]


STEP_FOLDER = re.compile(r"update_(\d+)")  # `save` names a checkpoint's folder after its step


def update_of(path: str) -> int:
    """Updates done by the checkpoint at `path`, read from its folder's name (`save` writes the
    same step there and in its config file), so a damaged config file cannot hide it."""
    match = STEP_FOLDER.fullmatch(os.path.basename(os.path.normpath(path)))
    if match is None:
        raise ValueError(f"{path!r} is not a checkpoint folder (update_NNNNNNNN, as `save` names them)")
    return int(match.group(1))


def _check_json(path: str) -> None:
    """Raises unless the checkpoint's JSON files parse: ours (`load` needs it) and orbax's, which
    orbax itself reads past with a logged error where they are damaged."""
    read_meta(path)
    for name in ORBAX_JSON_FILES:
        if os.path.exists(os.path.join(path, name)):
            with open(os.path.join(path, name)) as f:
                json.load(f)


def read_meta(path: str) -> dict:
    """The config file of the checkpoint at `path`: {config, update, and `save`'s extra}."""
    with open(os.path.join(path, CONFIG_FILE)) as f:
        meta = json.load(f)
    if meta.get("update") != update_of(path):
        raise ValueError(f"{CONFIG_FILE} of {path!r} says update {meta.get('update')!r}")
    return meta


def restore(path: str, like: TrainState) -> TrainState:
    """The TrainState saved at `path`, with the structure and shardings of `like`.

    Leaves are matched by tree path; a checkpoint whose leaves (names or shapes) differ from
    `like`'s raises CheckpointMismatch naming them. `like` leaves without a sharding (numpy arrays
    on the host) land on this process's first device. Damaged files raise what orbax raises.
    """
    if not os.path.exists(os.path.join(path, CONFIG_FILE)):
        raise FileNotFoundError(f"no complete checkpoint at {path!r} (missing {CONFIG_FILE})")
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])  # device 0 may be another process's

    def target(x):  # the shardings of `like`, whatever devices the checkpoint was written from
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=getattr(x, "sharding", here))

    payload, where = _payload(like), os.path.abspath(path)
    _orbax_quiet.drop_restore_aftermath()  # before reading: a failed read's aftermath can come before its error
    with ocp.StandardCheckpointer() as ckpt:
        _check_leaves(path, _orbax_quiet.saved_shapes(ckpt, where), payload)
        saved = ckpt.restore(where, jax.tree.map(target, payload))
    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    return jax.tree.unflatten(treedef, [saved.get(_key(p), x) for p, x in flat])


class CheckpointMismatch(ValueError):
    """A checkpoint's leaves are not those of the state restored into (another config or code)."""


class NoCheckpoint(FileNotFoundError):
    """No complete checkpoint at or under a folder (a sweep cell read back from a clone has none:
    checkpoints are not committed)."""


class CheckpointUnreadable(RuntimeError):
    """No complete checkpoint of a folder could be read back (damaged files)."""


def _check_leaves(path: str, shapes: dict[str, tuple], payload: dict) -> None:
    """Raises CheckpointMismatch unless the saved {key: shape} are exactly the keys and shapes of
    `payload` (the state restored into, as `_payload` keys it)."""
    missing, extra = sorted(set(payload) - set(shapes)), sorted(set(shapes) - set(payload))
    wrong = [
        f"{k} {shapes[k]} saved, {np.shape(x)} expected"
        for k, x in sorted(payload.items())
        if k in shapes and shapes[k] != np.shape(x)
    ]
    problems = [
        f"{what}: {_listed(names)}"
        for what, names in (("missing from the checkpoint", missing), ("in the checkpoint only", extra), ("shape differs", wrong))
        if names
    ]
    if problems:
        raise CheckpointMismatch(f"checkpoint {path!r} does not match the state to restore into; " + "; ".join(problems))


def _listed(names: list[str]) -> str:
    shown = ", ".join(names[:NAMES_SHOWN])
    return shown + (f", ... ({len(names)} in all)" if len(names) > NAMES_SHOWN else "")


def restore_latest(directory: str, like: TrainState) -> tuple[TrainState, int] | None:
    """(state, updates done) of the newest complete checkpoint in `directory` that reads back, or
    None where there is none.

    A damaged checkpoint (files truncated or missing) is skipped with one line on stderr naming it
    and the one used instead (`save` keeps KEEP for this), so the update returned can be older
    than `latest`'s. Where none reads back, raises CheckpointUnreadable, one line naming the folder
    and what to delete. CheckpointMismatch (the wrong `like`) is raised at once: an older
    checkpoint would not match either.
    """
    failed = []  # "path (why)" of each checkpoint that did not read back, newest first
    for name in reversed(_complete(directory)):
        path = os.path.join(directory, name)
        try:
            _check_json(path)
            state, update = restore(path, like), update_of(path)
        except CheckpointMismatch:
            raise
        except Exception as err:  # noqa: BLE001 - any failure to read it back means damage
            failed.append(f"{path} ({_orbax_quiet.short_reason(err)})")
            continue
        if failed:
            print(
                f"could not read checkpoint {'; nor '.join(failed)}; resuming from {path} (update {update}) instead",
                file=sys.stderr,
                flush=True,
            )
        return state, update
    if failed:
        names = ", ".join(reversed(_complete(directory)))
        raise CheckpointUnreadable(
            f"no checkpoint in {directory!r} could be read: {'; '.join(failed)}. To start this run "
            f"over, delete those damaged folders ({names}) or the whole folder {directory!r}"
        ) from None
    return None


def _payload(state: TrainState) -> dict:
    """The state's leaves by tree path (see `_key`), less the zero-size ones (MJX data has some;
    orbax refuses them, and `restore` takes them from its `like`)."""
    return {k: x for k, x in _keyed(state).items() if np.size(x) > 0}


def _keyed(state) -> dict:
    """{key of the leaf's tree path: leaf} of every leaf; two paths with one key are an error."""
    out: dict[str, object] = {}
    paths: dict[str, str] = {}  # key -> the tree path that took it
    for path, x in jax.tree_util.tree_flatten_with_path(state)[0]:
        key = _key(path)
        if key in out:
            raise ValueError(
                f"leaves {paths[key]} and {jax.tree_util.keystr(path)} both map to checkpoint key {key!r}; rename one"
            )
        out[key], paths[key] = x, jax.tree_util.keystr(path)
    return out


def _key(path) -> str:
    """A tree path as an orbax dict key: `.actor['params']['MLP_0']` -> `actor.params.MLP_0`, any
    character but letters, digits, `_` and `.` made `_` (orbax names files after keys)."""
    simple = jax.tree_util.keystr(path, simple=True, separator=".")
    return re.sub(r"[^A-Za-z0-9_.]", "_", simple) or ROOT_KEY


def load_config(path: str) -> PPOConfig:
    return PPOConfig.from_dict(read_meta(path)["config"])


def resolve(path: str) -> str:
    """A checkpoint folder from itself, a folder of checkpoints, or a sweep cell's folder."""
    for candidate in (path, os.path.join(path, "ckpt")):
        if os.path.exists(os.path.join(candidate, CONFIG_FILE)):
            return candidate
        found = latest(candidate)
        if found:
            return found
    raise NoCheckpoint(
        f"no complete checkpoint at or under {path!r} (looked for {CONFIG_FILE} "
        f"in it, in its update_* folders and in its ckpt/ folder)"
    )


def load(path: str):
    """(trainer, state, meta) of the checkpoint at or under `path` (see `resolve`); `state` is
    seed-batched [S, ...] when meta has `seeds` (a sweep or `ppo.fit` checkpoint)."""
    from mjx_race import from_spec  # the env package stays importable without ppo
    from ppo.train import make_train

    path = resolve(path)
    meta = read_meta(path)
    if "env" not in meta:
        raise ValueError(f"{path!r} names no environment (saved without `extra={{'env': env.spec()}}`)")
    trainer = make_train(from_spec(meta["env"]), load_config(path))
    init = jax.vmap(trainer.init) if "seeds" in meta else trainer.init
    keys = jax.ShapeDtypeStruct((meta["seeds"], 2) if "seeds" in meta else (2,), np.uint32)
    like = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), jax.eval_shape(init, keys))
    return trainer, restore(path, like), meta
