"""Checkpoints: leaves matched by tree path, host leaves restored on this process's device, a
damaged newest checkpoint skipped for the previous one, and run lengths in whole updates (on the
probe race, which compiles fast)."""

from __future__ import annotations

import glob
import os
import sys
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import ppo
from ppo import _orbax_quiet, checkpoint
import probe_env
from sweeps import cli, grids

pytestmark = pytest.mark.xdist_group("ppo")

CHUNK = 2  # updates per chunk: a run of UPDATES leaves checkpoints at 2 and 4
UPDATES = 4
TINY = ppo.PPOConfig(rollout_length=10, num_worlds=4, total_env_steps=10 * 4 * UPDATES, num_epochs=2, eval_episodes=1)
RACERS = 2


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _host_state(trainer: ppo.Trainer, seed: int = 0):
    """A TrainState of numpy arrays (no sharding), from an unjitted init: nothing to compile."""
    return jax.tree.map(np.asarray, trainer.init(jax.random.PRNGKey(seed)))


def _zeros_like(state):
    return jax.tree.map(lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), state)


@pytest.fixture(scope="module")
def trainer():
    return ppo.make_train(probe_env.make(RACERS), TINY)


@pytest.fixture(scope="module")
def saved(trainer, tmp_path_factory):
    """(checkpoint path, the host state saved there)."""
    state = _host_state(trainer)
    path = checkpoint.save(str(tmp_path_factory.mktemp("saved")), state, TINY, step=1)
    return path, state


# ---------------------------------------------------------------- 1. leaves by tree path


@pytest.mark.slow
def test_leaves_are_keyed_by_tree_path_and_round_trip(saved):
    path, state = saved
    keys = set(checkpoint._payload(state))
    assert "actor.params.MLP_0.Dense_0.kernel" in keys and "update" in keys
    restored = checkpoint.restore(path, _zeros_like(state))
    for a, b in zip(_leaves(state), _leaves(restored)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_other_hidden_sizes_name_the_leaves_and_the_checkpoint(saved):
    path, _ = saved
    other = ppo.make_train(probe_env.make(RACERS), TINY.replace(hidden_sizes=(32,)))
    like = _host_state(other)
    with pytest.raises(checkpoint.CheckpointMismatch) as err:
        checkpoint.restore(path, like)
    message = str(err.value)
    assert path in message and "\n" not in message
    obs = probe_env.make(RACERS).obs_size
    assert f"actor.params.MLP_0.Dense_0.kernel ({obs}, 64) saved, ({obs}, 32) expected" in message
    assert "shape differs: actor.params.MLP_0.Dense_0.bias (64,) saved, (32,) expected" in message
    assert "in the checkpoint only: actor.params.MLP_0.Dense_2.bias" in message
    with pytest.raises(checkpoint.CheckpointMismatch):  # not taken for damage: no fallback
        checkpoint.restore_latest(os.path.dirname(path), like)


@pytest.mark.slow
def test_a_renamed_leaf_is_named_not_misassigned(saved):
    """Same leaf count and shapes, one name changed: index matching would restore it silently."""
    path, state = saved
    params = dict(state.actor["params"])
    params["Renamed"] = params.pop("MLP_0")
    like = state.replace(actor={"params": params})
    with pytest.raises(
        ValueError,
        match=r"missing from the checkpoint: actor\.params\.Renamed\.Dense_0\.bias"
        r".*in the checkpoint only: actor\.params\.MLP_0\.Dense_0\.bias",
    ) as err:
        checkpoint.restore(path, like)
    assert path in str(err.value)


def test_a_checkpoint_with_leaves_of_older_code_is_a_mismatch_naming_them(trainer, tmp_path, monkeypatch):
    """Leaves renamed (env_state.raced was env_state.active) or no longer kept (the c backend's
    unread derived fields, until 0e0b9ae) are not migrated: the restore names them, at once."""
    state = _host_state(trainer)
    keyed = checkpoint._payload

    def older(s):
        out = {("env_state.active" if k == "env_state.raced" else k): x for k, x in keyed(s).items()}
        return {**out, "env_state.data.cinert": np.ones((RACERS, 3, 10), np.float32)}

    monkeypatch.setattr(checkpoint, "_payload", older)
    path = checkpoint.save(str(tmp_path), state, TINY, step=1)
    monkeypatch.setattr(checkpoint, "_payload", keyed)
    expected = (
        f"checkpoint {path!r} does not match the state to restore into; missing from the checkpoint: "
        "env_state.raced; in the checkpoint only: env_state.active, env_state.data.cinert"
    )
    with pytest.raises(checkpoint.CheckpointMismatch) as err:
        checkpoint.restore(path, _zeros_like(state))
    assert str(err.value) == expected
    with pytest.raises(checkpoint.CheckpointMismatch):  # not taken for damage: no fallback
        checkpoint.restore_latest(str(tmp_path), _zeros_like(state))


# ---------------------------------------------------------------- 2. host leaves on a local device


def test_host_leaves_land_on_this_processs_first_device(saved, monkeypatch):
    """Made to differ from jax.devices()[0], as for a process of a multi-host run whose devices
    come after another's."""
    path, state = saved
    mine = jax.devices()[-1]
    assert mine != jax.devices()[0], "conftest asks for 2 host devices"
    monkeypatch.setattr(jax, "local_devices", lambda *args, **kwargs: [mine])
    restored = checkpoint.restore(path, _zeros_like(state))
    assert {d for x in jax.tree.leaves(restored) for d in x.sharding.device_set} == {mine}


# ---------------------------------------------------------------- 3. a damaged checkpoint


# OCDBT data files of a checkpoint: all of them (the arrays' metadata too: orbax cannot list them)
# or only the arrays' chunks (listed, then unreadable)
DAMAGE = {
    "all data": os.path.join("**", "d", "*"),
    "array chunks": os.path.join("ocdbt.process_*", "d", "*"),
    # and each other kind of file it holds: ours, orbax's metadata, OCDBT's manifests, all at once
    "config file": checkpoint.CONFIG_FILE,
    "array metadata": "_METADATA",
    "checkpoint metadata": "_CHECKPOINT_METADATA",
    "manifests": os.path.join("**", "manifest.ocdbt"),
    "every file": os.path.join("**", "*"),
}


def _damage(path: str, pattern: str = DAMAGE["all data"]) -> None:
    """Truncates the checkpoint's data files matching `pattern` to half their size."""
    files = [f for f in glob.glob(os.path.join(path, pattern), recursive=True) if os.path.isfile(f)]
    assert files, f"no data files {pattern} under {path}"
    for name in files:
        os.truncate(name, os.path.getsize(name) // 2)


@pytest.fixture(scope="module")
def uninterrupted(trainer):
    """(final state, records) of the run the resumed ones must match."""
    return ppo.fit_seeds(trainer, ppo.seed_keys(0, 1), CHUNK, progress=False)


def _train(trainer, ckpt_dir):
    return ppo.fit_seeds(trainer, ppo.seed_keys(0, 1), CHUNK, str(ckpt_dir), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_newest_checkpoint_falls_back_to_the_previous(trainer, uninterrupted, tmp_path, capfd, damage):
    _train(trainer, tmp_path)
    newest, previous = (os.path.join(tmp_path, f"update_{u:08d}") for u in (UPDATES, CHUNK))
    assert checkpoint.latest(str(tmp_path)) == newest and os.path.isdir(previous)
    _damage(newest, DAMAGE[damage])
    capfd.readouterr()
    resumed, records = _train(trainer, tmp_path)
    assert [r["update"] for r in records] == [UPDATES]  # the chunk after update 2, again
    for a, b in zip(_leaves(uninterrupted[0]), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(records[-1]["evaluation"]["eval_return"], uninterrupted[1][-1]["evaluation"]["eval_return"])
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if "checkpoint" in line]
    assert len(lines) == 1 and lines[0].startswith(f"could not read checkpoint {newest} ("), err
    assert lines[0].endswith(f"; resuming from {previous} (update {CHUNK}) instead"), err
    assert "Event loop is closed" not in err and "Traceback" not in err, err
    # the rerun wrote update 4 again, whole: it restores
    assert checkpoint.restore_latest(str(tmp_path), resumed)[1] == UPDATES


@pytest.mark.slow
def test_no_readable_checkpoint_is_one_line_naming_the_folder(trainer, uninterrupted, tmp_path, capfd):
    _train(trainer, tmp_path)
    for path in glob.glob(os.path.join(tmp_path, "update_*")):
        _damage(path)
    capfd.readouterr()
    with pytest.raises(checkpoint.CheckpointUnreadable) as err:
        _train(trainer, tmp_path)
    message = str(err.value)
    assert "\n" not in message and f"no checkpoint in {str(tmp_path)!r} could be read" in message
    assert f"update_{CHUNK:08d}" in message and f"update_{UPDATES:08d}" in message
    assert message.endswith(
        f"To start this run over, delete those damaged folders (update_{UPDATES:08d}, "
        f"update_{CHUNK:08d}) or the whole folder {str(tmp_path)!r}"
    )
    assert err.value.__cause__ is None and err.value.__suppress_context__  # no orbax traceback below it
    assert "Event loop is closed" not in capfd.readouterr().err


def test_restore_latest_of_an_empty_folder_is_none(trainer, tmp_path):
    assert checkpoint.restore_latest(str(tmp_path / "nowhere"), _host_state(trainer)) is None


def _unraisable(err: BaseException, filename: str = __file__):
    """What Python hands `sys.unraisablehook`: `err` raised in code of `filename`."""
    try:
        exec(compile("raise err", filename, "exec"), {"err": err})
    except BaseException as raised:  # noqa: BLE001
        return SimpleNamespace(
            exc_type=type(raised), exc_value=raised, exc_traceback=raised.__traceback__, err_msg=None, object=None
        )


def test_only_a_failed_reads_aftermath_is_dropped(monkeypatch):
    """asyncio's closed-loop error and errors raised in orbax's code are dropped; the rest reach
    the hook there was before."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    _orbax_quiet.drop_restore_aftermath()
    _orbax_quiet.drop_restore_aftermath()  # once: not a second wrapper
    assert sys.unraisablehook is not seen.append
    closed = _unraisable(RuntimeError("Event loop is closed"))
    in_orbax = _unraisable(
        Exception("Encountered error while reading array index"),
        os.path.join(_orbax_quiet.ORBAX_DIR, "_src", "serialization", "serialization.py"),
    )
    others = [_unraisable(RuntimeError("something else")), _unraisable(ValueError("Event loop is closed"))]
    for unraisable in [closed, in_orbax, *others]:
        sys.unraisablehook(unraisable)
    assert seen == others


# ---------------------------------------------------------------- 4. whole updates


def test_a_total_that_is_not_whole_updates_names_both_and_the_nearest():
    cfg = ppo.PPOConfig(total_env_steps=50_000_000)  # 1000 x 15 = 15,000 steps per update
    expected = (
        r"total_env_steps=50_000_000 is not a whole number of updates of "
        r"env_steps_per_update=15_000 \(rollout_length=1000 x num_worlds=15\); nearest valid "
        r"total_env_steps: 49_995_000 \(3333 updates\) or 50_010_000 \(3334 updates\)"
    )
    with pytest.raises(ValueError, match=expected):
        ppo.make_train(probe_env.make(RACERS), TINY.replace(total_env_steps=50_000_000, rollout_length=1000, num_worlds=15))
    with pytest.raises(ValueError, match=expected):
        cfg.num_updates  # noqa: B018 - no silent floor either
    one = r"total_env_steps=100 .* nearest valid total_env_steps: 15_000 \(1 update\)$"
    with pytest.raises(ValueError, match=one):
        ppo.PPOConfig(total_env_steps=100).validate(RACERS)
    assert ppo.PPOConfig().num_updates == 2000


@pytest.mark.parametrize("grid", sorted(grids.GRIDS))
def test_every_grid_budget_is_whole_updates(grid):
    for budget in grids.GRIDS[grid].budgets:
        for cell in cli.cells_of(grid, budget, 1, None):
            cell.cfg.validate(cell.variant.num_racers)
            assert cell.cfg.num_updates * cell.cfg.env_steps_per_update == cell.cfg.total_env_steps
    paper = grids.GRIDS["table"].budgets["paper"]
    assert paper.steps_for("MultiWalker2d") == 3333 * 15_000 == 49_995_000
    assert paper.steps_for("MultiHopper") == 30_000_000
