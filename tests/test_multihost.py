"""The multi-host path, run: two processes on localhost (one host device each) train the probe
race through `ppo.fit_seeds` and its checkpoints, equal one process with two devices (to float32
rounding: XLA compiles the two layouts apart), and resume a killed run bit for bit."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

import ppo
import probe_env

WORKER = os.path.join(os.path.dirname(__file__), "multihost_worker.py")
sys.path.insert(0, os.path.dirname(__file__))
import multihost_worker as worker  # noqa: E402

PROCESS_TIMEOUT_S = 240


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(ckpt_dir, out, *extra) -> None:
    """Both processes of one two-process run; fails with their output if either fails."""
    port = str(_free_port())
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [
        subprocess.Popen(
            [sys.executable, WORKER, str(i), "2", port, str(ckpt_dir), str(out), *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=PROCESS_TIMEOUT_S)[0] for p in procs]
    for i, (p, text) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, f"process {i} exited {p.returncode}:\n{text[-3000:]}"


@pytest.fixture(scope="module")
def one_process():
    """The same run in this process: 2 seeds over its 2 host devices (conftest)."""
    import jax

    trainer = ppo.make_train(probe_env.make(worker.RACERS), worker.CFG)
    state, _ = ppo.fit_seeds(trainer, ppo.seed_keys(0, worker.SEEDS), worker.CHUNK, progress=False, devices=tuple(jax.devices()))
    return [np.asarray(x) for x in jax.tree.leaves(state.actor)]


def _actor(path) -> list[np.ndarray]:
    with np.load(path) as saved:
        return [saved[f"arr_{i}"] for i in range(len(saved.files))]


@pytest.fixture(scope="module")
def two_processes(tmp_path_factory):
    """The run under two processes: (its folder, its final actor parameters)."""
    folder = tmp_path_factory.mktemp("two")
    _launch(folder / "ckpt", folder / "actor.npz")
    return folder, _actor(folder / "actor.npz")


@pytest.mark.slow
@pytest.mark.xdist_group("multihost")
def test_two_processes_train_what_one_process_does_to_float32_rounding(one_process, two_processes):
    folder, actor = two_processes
    for ours, theirs in zip(actor, one_process):
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)
    assert sorted(os.listdir(folder / "ckpt")) == ["update_00000002", "update_00000004"]


@pytest.mark.slow
@pytest.mark.xdist_group("multihost")
def test_two_processes_killed_after_a_checkpoint_resume_to_the_same_numbers(two_processes, tmp_path):
    _launch(tmp_path / "ckpt", tmp_path / "actor.npz", "--stop-after", "2")
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["update_00000002"]  # killed before the second
    assert not (tmp_path / "actor.npz").exists()
    _launch(tmp_path / "ckpt", tmp_path / "actor.npz")  # resumes from update 2
    for ours, theirs in zip(_actor(tmp_path / "actor.npz"), two_processes[1]):
        np.testing.assert_array_equal(ours, theirs)  # the same programs on the same devices: bitwise
