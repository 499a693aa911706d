"""Orbax quieted for `ppo.checkpoint`: a failed read's aftermath dropped, its metadata warning made
an error, its (TensorStore) errors shortened to one line.

Private to `ppo.checkpoint`, and apart from it, because all of it leans on orbax's and asyncio's
internals (orbax's source folder, the text of its log message and of asyncio's closed-loop error,
the shape of TensorStore's messages) that an orbax upgrade may change: this file is what to check
then, and checkpoint.py reads as what a checkpoint is.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import traceback
from collections.abc import Callable

import orbax.checkpoint as ocp

REASON_CHARS = 240  # of a damaged checkpoint's error, in the one line that reports it
# where orbax's and tensorstore's read errors go on with a (many-line) TensorStore spec
TENSORSTORE_TAILS = (" [tensorstore_spec=", " See full TensorStore details")
TENSORSTORE_LEAF = r"""['"]path['"]: ?['"]([^'"/]+)/['"]"""  # a spec's leaf key ('path': 'update/')
CLOSED_LOOP_MESSAGE = "Event loop is closed"  # asyncio's, see `drop_restore_aftermath`
ORBAX_DIR = os.path.dirname(ocp.__file__) + os.sep
ABSL_LOGGER = "absl"  # orbax logs through absl, whose Python logger this is
ORBAX_NO_METADATA = "Failed to get item metadata"  # orbax's warning where it cannot read them


def saved_shapes(ckpt: ocp.StandardCheckpointer, path: str) -> dict[str, tuple]:
    """{key: shape} of the arrays saved at `path`. Where orbax cannot read them it logs a warning
    and returns None: here that is an OSError instead (the caller reports it), not a log line."""
    logger = logging.getLogger(ABSL_LOGGER)
    quiet = _DropLog(ORBAX_NO_METADATA)
    logger.addFilter(quiet)
    try:
        saved = ckpt.metadata(path).item_metadata
    finally:
        logger.removeFilter(quiet)
    if saved is None:
        raise OSError("orbax could not read the checkpoint's array metadata (damaged or missing files)")
    return {k: tuple(m.shape) for k, m in saved.items()}


class _DropLog(logging.Filter):
    """Drops the log records whose message starts with `prefix`."""

    def __init__(self, prefix: str):
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


def short_reason(err: Exception) -> str:
    """`err` in one short line: tensorstore's messages run on with their spec (dropped here, less
    the leaf it names) and nest the cause last, so a long one keeps its head and tail."""
    full = text = str(err)
    for tail in TENSORSTORE_TAILS:
        text = text.split(tail)[0]
    text = " ".join(text.split()) or "no message"
    if len(text) > REASON_CHARS:
        text = f"{text[: REASON_CHARS // 2]} ... {text[-REASON_CHARS // 2 :]}"
    leaves = re.findall(TENSORSTORE_LEAF, full)
    return f"{type(err).__name__}: {text}" + (f" (leaf {leaves[-1]})" if leaves else "")


def drop_restore_aftermath() -> None:
    """Silences what a failed orbax read leaves behind. Orbax closes its event loop on the first
    error; each tensorstore read still in flight then fails to call back into it (an unraisable
    RuntimeError 'Event loop is closed') and each read coroutine dies with its own copy of the
    error, each with a traceback: hundreds of lines, from other threads, some before the error
    reaches `restore` and some after. Installs (once per process) a `sys.unraisablehook` that
    drops exactly those; any other unraisable exception goes to the hook there was before. The
    read's own error is raised as usual (and `restore_latest` reports it in one line)."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_restore_aftermath", False):
        return
    sys.unraisablehook = _AftermathHook(previous)


class _AftermathHook:
    """A `sys.unraisablehook`: drops what `_restore_aftermath` recognises, hands anything else to
    the hook installed before it."""

    drops_restore_aftermath = True  # marks the hook as installed (once per process)

    def __init__(self, previous: Callable[[sys.UnraisableHookArgs], object]):
        self.previous = previous

    def __call__(self, unraisable: sys.UnraisableHookArgs) -> None:
        if not _restore_aftermath(unraisable):
            self.previous(unraisable)


def _restore_aftermath(unraisable) -> bool:
    """An unraisable exception asyncio's closed loop raised, or one raised in orbax's own code."""
    err = unraisable.exc_value
    if isinstance(err, RuntimeError) and str(err) == CLOSED_LOOP_MESSAGE:
        return True
    return any(f.filename.startswith(ORBAX_DIR) for f in traceback.extract_tb(unraisable.exc_traceback))
