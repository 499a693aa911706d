"""One process of the two-process test (tests/test_multihost.py): the probe race trained through
`ppo.fit_seeds` and its checkpoints, over every process's devices.

    python multihost_worker.py PROCESS_ID NUM_PROCESSES PORT CKPT_DIR OUT [--stop-after K]

Each process has one host device. `--stop-after K` stops both processes at the K-th chunk, before
its checkpoint (a run killed there: the newest checkpoint is chunk K-1's); otherwise process 0
writes the gathered final actor parameters to OUT (.npz).
"""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

import ppo  # noqa: E402
import probe_env  # noqa: E402
from mjx_race.host_devices import request_host_devices  # noqa: E402


CFG = ppo.PPOConfig(rollout_length=10, num_worlds=4, total_env_steps=10 * 4 * 4, num_epochs=2, eval_episodes=2)
SEEDS, RACERS, CHUNK = 2, 2, 2
INIT_TIMEOUT_S = 60


class Stop(Exception):
    pass


def main(argv: list[str]) -> None:
    # here, not at import: the test imports this module for its constants, in a pytest worker
    # whose JAX must keep conftest's two devices (XLA reads the flag when its backend starts)
    request_host_devices(1, override=True)
    pid, nproc, port, ckpt_dir, out = int(argv[0]), int(argv[1]), argv[2], argv[3], argv[4]
    stop_after = int(argv[argv.index("--stop-after") + 1]) if "--stop-after" in argv else None
    jax.distributed.initialize(f"127.0.0.1:{port}", nproc, pid, initialization_timeout=INIT_TIMEOUT_S)
    assert len(jax.devices()) == nproc and len(jax.local_devices()) == 1
    trainer = ppo.make_train(probe_env.make(RACERS), CFG)
    chunks = []

    def on_chunk(record):  # called before the chunk's checkpoint is written
        chunks.append(record)
        if len(chunks) == stop_after:
            raise Stop

    try:
        state, _ = ppo.fit_seeds(trainer, ppo.seed_keys(0, SEEDS), CHUNK, ckpt_dir, on_chunk, progress=False)
    except Stop:
        return
    from jax.experimental import multihost_utils

    leaves = [np.asarray(multihost_utils.process_allgather(x, tiled=True)) for x in jax.tree.leaves(state.actor)]
    if pid == 0:
        np.savez(out, *leaves)


if __name__ == "__main__":
    main(sys.argv[1:])
