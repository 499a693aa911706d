"""Entry point of `python -m sweep` (the machinery lives in `sweeps/`).

On a CPU, JAX shows one device unless told otherwise; a sweep shards its seeds and worlds over
devices, so before JAX is imported this asks for one host device per core (a GPU or TPU machine
uses its accelerators instead; an XLA_FLAGS that sets the count itself is left alone).
"""

import os

# XLA logs a C++ warning each time it loads a program from the persistent compilation cache;
# they would scroll the progress bars away (errors still print). TF_CPP_MIN_LOG_LEVEL=0 shows them.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from mjx_race import xla_log  # noqa: E402
from mjx_race.host_devices import request_host_devices  # noqa: E402

request_host_devices()  # before JAX's first use; a count set in XLA_FLAGS wins
from sweeps.cli import main  # noqa: E402

if __name__ == "__main__":
    # Reruns load their programs from the persistent compilation cache, and on an AVX-512 CPU XLA
    # logs a false "SIGILL" ERROR per loaded program (mjx_race/xla_log.py says why); this drops
    # just those lines. In the entry point, not in sweeps/cli.py, because tests call cli.main
    # under pytest, whose capture owns file descriptor 2.
    xla_log.drop_cache_false_alarms()
    main()
