"""How many XLA devices a CPU shows: the one place that sets XLA's host-device count.

On a CPU, JAX shows one device unless XLA_FLAGS asks for more; sweeps shard seeds and worlds over
devices, so entry points ask for one per core. XLA reads the flag when JAX first uses a backend
(importing `jax` or `mjx_race` does not), so call this before the first array or `jax.devices()`.
"""

from __future__ import annotations

import os

HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def request_host_devices(count: int | None = None, *, override: bool = False) -> None:
    """Sets XLA_FLAGS to show `count` CPU devices (default: one per core). A count the user's
    XLA_FLAGS already sets is kept unless `override`; XLA's other flags are always kept."""
    flags = os.environ.get("XLA_FLAGS", "")
    if HOST_DEVICES_FLAG in flags and not override:
        return
    kept = [f for f in flags.split() if not f.startswith(HOST_DEVICES_FLAG)]
    count = count if count is not None else (os.cpu_count() or 1)
    os.environ["XLA_FLAGS"] = " ".join(kept + [f"{HOST_DEVICES_FLAG}={count}"])
