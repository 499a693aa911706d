"""Multi-robot races of Gymnasium's MuJoCo robots in MJX (see README.md)."""

from mjx_race.env import (
    COMPETITION_MODES,
    LAYOUTS,
    EpisodeStats,
    RaceEnv,
    RaceState,
    RewardTerms,
    competitive_obs,
    make,
)
from mjx_race.tasks import TASKS as _TASK_CONFIGS
from mjx_race.tasks import PhysicsProfile, TaskConfig

TASKS: tuple[str, ...] = tuple(_TASK_CONFIGS)

__all__ = [
    "COMPETITION_MODES", "LAYOUTS", "TASKS", "EpisodeStats", "PhysicsProfile", "RaceEnv",
    "RaceState", "RewardTerms", "TaskConfig", "competitive_obs", "make",
]
