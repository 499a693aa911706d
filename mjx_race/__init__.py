"""Multi-robot races of Gymnasium's MuJoCo robots in MJX (see README.md)."""

import os as _os
import sys as _sys

# MuJoCo picks its OpenGL backend when imported: headless Linux renders with EGL (a GPU's, or
# Mesa's software one); MUJOCO_GL set by the user (osmesa, glfw, ...) wins.
if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

from mjx_race.env import (
    COMPETITION_MODES,
    LAYOUTS,
    EpisodeStats,
    RaceEnv,
    RaceState,
    RewardTerms,
    competitive_obs,
    from_spec,
    make,
)
from mjx_race.tasks import TASKS as _TASK_CONFIGS
from mjx_race.tasks import PhysicsProfile, TaskConfig

TASKS: tuple[str, ...] = tuple(_TASK_CONFIGS)

__all__ = [
    "COMPETITION_MODES", "LAYOUTS", "TASKS", "EpisodeStats", "PhysicsProfile", "RaceEnv",
    "RaceState", "RewardTerms", "TaskConfig", "competitive_obs", "from_spec", "make",
]
