"""Writing files so that a reader, or a crash, never sees half of one: everything the project
writes (records, reports, plots, videos, checkpoint configs) goes to a temporary name beside its
path and is renamed over it once complete."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


def temporary_path(path: str) -> str:
    """`dir/name.tmp.ext` beside `dir/name.ext` (the extension kept: writers choose by it)."""
    stem, ext = os.path.splitext(path)
    return f"{stem}.tmp{ext}"


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """Yields a temporary path to write `path` under; renames it over `path` if the block
    completes, removes it if the block fails."""
    tmp = temporary_path(path)
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    os.replace(tmp, path)


def write_atomic(path: str, text: str) -> None:
    """Writes `text` to `path`: readers see the old file or the new, never a part."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)
