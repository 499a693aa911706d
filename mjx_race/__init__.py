"""Multi-robot races of Gymnasium's MuJoCo robots in MJX (see README.md)."""

# Before MuJoCo and MJX are imported: the OpenGL backend, a missing OSMesa, Warp's import lines.
from mjx_race._startup import GL_BACKEND_ERROR  # noqa: F401, I001 (re-exported; first: see above)

from mjx_race.base import (  # noqa: E402
    AutoReset,
    Env,
    EpisodeStatistics,
    EpisodeStats,
    RaceState,
    RewardTerms,
    Wrapper,
    wrap,
)
from mjx_race.env import (  # noqa: E402
    BACKENDS,
    COMPETITION_MODES,
    LAYOUTS,
    RaceEnv,
    competition_index,
    competitive_obs,
    from_spec,
    gymnasium_options,
    make,
)
from mjx_race.c_host import cpu_count, threads  # noqa: E402
from mjx_race.tasks import TASKS as _TASK_CONFIGS  # noqa: E402
from mjx_race.tasks import PhysicsProfile, TaskConfig  # noqa: E402

TASKS: tuple[str, ...] = tuple(_TASK_CONFIGS)

__all__ = [
    "BACKENDS",
    "COMPETITION_MODES",
    "LAYOUTS",
    "TASKS",
    "AutoReset",
    "Env",
    "EpisodeStatistics",
    "EpisodeStats",
    "PhysicsProfile",
    "RaceEnv",
    "RaceState",
    "RewardTerms",
    "TaskConfig",
    "Wrapper",
    "competition_index",
    "competitive_obs",
    "cpu_count",
    "from_spec",
    "gymnasium_options",
    "make",
    "threads",
    "wrap",
]
