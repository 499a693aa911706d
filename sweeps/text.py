"""Small wording helpers the results pages share."""

from __future__ import annotations

from collections.abc import Iterable


def plural(n: int, thing: str) -> str:
    """ "1 cell", "2 cells"."""
    return f"{n} {thing}{'' if n == 1 else 's'}"


def task_names(tasks: Iterable[str]) -> str:
    """ "Ant, Walker2d": task names without their `Multi` prefix, comma-separated."""
    return ", ".join(t.removeprefix("Multi") for t in tasks)
