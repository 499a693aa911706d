"""One writer per output folder: a claim file naming the host and process that writes it.

A run that trains into a folder first claims it: `CLAIM_FILE` is created there atomically (a
complete temporary file hard-linked into place, which fails if the name exists, on local disks and
NFS alike) and removed when the run ends. A second run finds the claim and stops with one line
naming the folder and its holder. A claim whose process is gone (same host, no such process, or a
process started at another time: its pid was reused) is stale and taken over with a line saying
so; a claim of another host cannot be checked from here, so the message says what to delete.
Reading finished cells back (`--report-only`, `--plan`) takes no claim.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import socket
from collections.abc import Iterator

CLAIM_FILE = ".claim.json"
TAKE_OVER_TRIES = 3  # another run may take over the same stale claim at the same moment


class FolderClaimed(RuntimeError):
    """Another live run writes this folder (the message names it and what to do)."""


@dataclasses.dataclass(frozen=True)
class Holder:
    """Who writes a folder."""

    host: str
    """`socket.gethostname()` of the writing process."""
    pid: int
    """Its process id on that host."""
    started: str | None
    """Its start time in clock ticks since boot (Linux `/proc/PID/stat`), to tell a reused pid."""
    since: str
    """When it claimed the folder (UTC, ISO 8601)."""

    def describe(self) -> str:
        return f"process {self.pid} on host {self.host} (since {self.since})"


def _start_ticks(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]  # field 22, after the command name
    except (OSError, IndexError):
        return None


def _alive(holder: Holder) -> bool:
    """Whether `holder`, a process of this host, still runs (and is the same process)."""
    try:
        os.kill(holder.pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return holder.started is None or _start_ticks(holder.pid) in (None, holder.started)


def me() -> Holder:
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return Holder(socket.gethostname(), os.getpid(), _start_ticks(os.getpid()), now)


def holder_of(folder: str) -> Holder | None:
    """The claim on `folder`, or None (no claim, or one a crash left unreadable)."""
    try:
        with open(os.path.join(folder, CLAIM_FILE)) as f:
            return Holder(**json.load(f))
    except (OSError, ValueError, TypeError):  # none there, or one a crash cut short
        return None


def _try_create(path: str, holder: Holder) -> bool:
    tmp = f"{path}.{holder.host}.{holder.pid}.tmp"
    with open(tmp, "w") as f:
        json.dump(dataclasses.asdict(holder), f)
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    finally:
        os.unlink(tmp)


def acquire(folder: str, say=print) -> Holder:
    """Claims `folder` for this process (FolderClaimed if a live run holds it); returns the claim."""
    path, mine = os.path.join(folder, CLAIM_FILE), me()
    for _ in range(TAKE_OVER_TRIES):
        if _try_create(path, mine):
            return mine
        held = holder_of(folder)
        if held is not None and (held.host != mine.host or _alive(held)):
            where = "" if held.host == mine.host else f"; if it is gone, delete {path}"
            raise FolderClaimed(
                f"{folder} is being written by {held.describe()}: one writer per "
                f"folder; wait for it, or pass another --out{where}"
            )
        with contextlib.suppress(FileNotFoundError):  # another run may have taken it over first
            os.replace(path, f"{path}.stale.{mine.pid}")
            os.unlink(f"{path}.stale.{mine.pid}")
            say(f"{folder}: taking over the claim of {held.describe() if held else 'an unreadable file'} (that process is gone)")
    raise FolderClaimed(f"{folder}: could not claim it after {TAKE_OVER_TRIES} tries; another run keeps taking it over")


def release(folder: str, holder: Holder) -> None:
    """Removes this process's claim (one another run took over is left alone)."""
    if holder_of(folder) == holder:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(os.path.join(folder, CLAIM_FILE))


@contextlib.contextmanager
def claimed(folder: str, say=print) -> Iterator[Holder]:
    """`acquire` for the block, `release` after it (on an error too)."""
    holder = acquire(folder, say)
    try:
        yield holder
    finally:
        release(folder, holder)
