"""The physics of a race world, by backend and layout: one factory over the MJX classes
(`mjx_race.physics`) and MuJoCo's C engine (`mjx_race.cphysics`), which both build on the
model builders of `mjx_race.physics` and never import each other the other way."""

from __future__ import annotations

from mjx_race.cphysics import CPhysics
from mjx_race.physics import SharedPhysics, VmapPhysics
from mjx_race.tasks import TaskConfig

MJX_LAYOUTS = {"vmap": VmapPhysics, "shared": SharedPhysics}


def make_physics(
    task: TaskConfig,
    num_racers: int,
    layout: str,
    fields: frozenset[str],
    backend: str = "mjx",
    exact_contact_forces: bool = False,
):
    """The world's physics: MJX in the `vmap` or `shared` layout, or the C engine (`vmap` only).
    `fields`: the derived RacerView fields the task reads; MJX computes every field (cfrc_ext
    only if read), the C engine only these."""
    if layout not in MJX_LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; allowed: {sorted(MJX_LAYOUTS)}")
    if backend == "c":
        if layout != "vmap":
            raise ValueError(f"backend='c' steps each racer as its own simulation: layout must be 'vmap', got {layout!r}")
        return CPhysics(task, num_racers, fields, exact_contact_forces=exact_contact_forces)
    return MJX_LAYOUTS[layout](task, num_racers, "cfrc_ext" in fields)
