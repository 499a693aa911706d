"""An exit with one line where a call blocks in C++ past its deadline (nothing Python can interrupt)."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def exit_after(seconds: float, message: str, code: int) -> Iterator[None]:
    """Within the block: after `seconds`, writes `message` (one line) to stderr and exits the process
    with `code` at once; a block that ends first cancels it."""

    def give_up():
        sys.stderr.write(message.rstrip("\n") + "\n")
        sys.stderr.flush()
        os._exit(code)

    timer = threading.Timer(seconds, give_up)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
