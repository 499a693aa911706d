"""Task configurations: one frozen dataclass per robot, holding Gymnasium v5's defaults.

Every number that defines a task (reward weights, health ranges, reset noise, frame skip, and the
physics profile that we change for speed) is a named field here, so that an override is a keyword
of `mjx_race.make` and a paper variant is a config, not a code path.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Literal

import gymnasium

ASSET_DIR = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")

INF = math.inf

# MuJoCo enum values, spelled out so that configs stay readable.
INTEGRATORS = {"euler": 0, "rk4": 1, "implicit": 2, "implicitfast": 3}
SOLVERS = {"pgs": 0, "cg": 1, "newton": 2}

ForwardMeasure = Literal["root_x", "main_body_x", "mass_center_x"]
HealthCheck = Literal["none", "hopper", "walker", "ant", "humanoid"]
NoiseLaw = Literal["uniform", "normal"]


@dataclasses.dataclass(frozen=True)
class PhysicsProfile:
    """Integrator and constraint-solver settings of a task's MuJoCo model."""

    integrator: str
    """One of `INTEGRATORS` (MuJoCo's `opt.integrator`)."""
    solver: str
    """One of `SOLVERS`; MJX has no PGS, so Humanoid cannot keep Gymnasium's."""
    iterations: int
    """Maximum constraint-solver iterations per physics step (MuJoCo's `opt.iterations`)."""
    ls_iterations: int
    """Maximum line-search iterations per solver iteration (MuJoCo's `opt.ls_iterations`)."""

    def validate(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; allowed: {sorted(INTEGRATORS)}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; allowed: {sorted(SOLVERS)}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError(f"iterations and ls_iterations must be >= 1, got {self.iterations}, {self.ls_iterations}")


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """A single robot's task, as Gymnasium v5 defines it, plus the race's own settings."""

    name: str
    """Gymnasium id of the robot this task races (`Hopper-v5`, ...)."""
    xml_file: str
    """Model file in Gymnasium's asset folder."""
    frame_skip: int
    """Physics steps per environment step."""
    forward_reward_weight: float
    """Weight of the forward velocity term."""
    ctrl_cost_weight: float
    """Weight of the squared (clipped) action cost."""
    healthy_reward: float
    """Reward per step while healthy (0 for tasks without a health check)."""
    contact_cost_weight: float = 0.0
    """Weight of the squared external contact force cost (Ant, Humanoid)."""
    health_check: HealthCheck = "none"
    """Which of Gymnasium's `is_healthy` rules applies; `none` never terminates."""
    healthy_z_range: tuple[float, float] = (-INF, INF)
    """Allowed torso height."""
    healthy_angle_range: tuple[float, float] = (-INF, INF)
    """Allowed torso pitch (Hopper, Walker2d)."""
    healthy_state_range: tuple[float, float] = (-INF, INF)
    """Allowed range of every state entry after the first two (Hopper only)."""
    contact_force_range: tuple[float, float] = (-INF, INF)
    """Clip range of each external contact force entry (Ant)."""
    contact_cost_range: tuple[float, float] = (-INF, INF)
    """Clip range of the total contact cost (Humanoid)."""
    reset_noise_scale: float = 0.0
    """Scale of the reset noise on qpos (uniform) and qvel (`qvel_noise` law)."""
    qvel_noise: NoiseLaw = "uniform"
    """Law of the qvel reset noise: uniform in +-scale, or scale * standard normal."""
    excluded_qpos: int = 1
    """Leading qpos entries left out of the observation (x, or x and y)."""
    clip_qvel: float = INF
    """Symmetric clip of qvel in the observation (10 for Hopper and Walker2d)."""
    obs_extras: tuple[str, ...] = ()
    """Extra observation blocks, in order: `cfrc_ext_clipped` (Ant), `cinert`, `cvel`,
    `qfrc_actuator`, `cfrc_ext` (Humanoid)."""
    forward_measure: ForwardMeasure = "root_x"
    """What the forward position x is: qpos[0], the main body's x, or the mass centre's x."""
    physics: PhysicsProfile = PhysicsProfile("euler", "newton", 1, 4)
    """Our physics settings (chosen for speed, see docs/physics.md's profile table)."""
    gymnasium_physics: PhysicsProfile = PhysicsProfile("rk4", "newton", 100, 50)
    """Gymnasium's settings for the same model: parity tests, the `sa` grid, reference."""
    c_physics: PhysicsProfile = PhysicsProfile("rk4", "newton", 100, 50)
    """The `c` backend's default: Gymnasium's solver options, with Euler where measured to keep
    the return in Gymnasium and to learn as well (docs/physics.md: a cheaper c profile); Gymnasium's own
    options elsewhere."""
    episode_length: int = 1000
    """Steps before a world is truncated."""
    lane_spacing: float = 2.0
    """Distance in y between neighbouring lanes of the `shared` layout."""
    observe_own_x: bool = False
    """Put the root's forward position qpos[0] first in the racer's own observation, as Gymnasium's
    `exclude_current_positions_from_observation=False` does (less the y of tasks that exclude two
    entries: Ant, Swimmer, Humanoid) and as the paper's authors' race envs do."""
    hide_fallen_rivals: bool = False
    """A racer that is out (fallen, or put out by a non-finite step) reads zero in its rivals'
    competitive slots from the step it goes out, instead of its held gap and zero velocity."""

    @property
    def xml_path(self) -> str:
        return os.path.join(ASSET_DIR, self.xml_file)

    def validate(self) -> None:
        self.physics.validate()
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip must be >= 1, got {self.frame_skip}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.observe_own_x and self.excluded_qpos < 1:
            raise ValueError(
                f"observe_own_x=True with excluded_qpos={self.excluded_qpos}: x (qpos[0]) is in the observation already"
            )


# Physics profiles. Euler is about 3.5x cheaper than RK4 in MJX (docs/physics.md); solver iterations are
# the biggest lever on speed, so each task takes the fewest at which one MJX step in contact
# still matches C MuJoCo's step with the same options (tests/test_env_tasks.py) AND the robot
# stays finite under bang-bang and uniform controls, 256 worlds x 1000 steps, in MJX and in C
# (mjx_race.stability, tests/test_stability.py, docs/stability.md).
_FAST = PhysicsProfile("euler", "newton", 1, 4)
# At 1 / 4 HalfCheetah (MJX: 11 of 64 worlds non-finite under bang-bang, |qvel| 2e20), Walker2d
# and Humanoid (C: |qvel| 1e10 and 5e11) diverge under bang-bang controls; at 4 / 8 they stay
# below 130. Ant's four pyramidal-friction feet need it too: at 1 / 4 one contact step of MJX and
# C MuJoCo disagree by up to 0.5 in joint velocity, at 4 / 8 by < 1e-4.
_STABLE = PhysicsProfile("euler", "newton", 4, 8)
_RK4_GYM = PhysicsProfile("rk4", "newton", 100, 50)
# In C, RK4 costs about 4x Euler and a converged Newton solver almost nothing. Trained under Euler
# with Gymnasium's solver options, SA policies kept 0.99 (Hopper) and 0.96 (Walker2d) of their
# return in Gymnasium's own RK4 env, and no world diverged under bang-bang controls (docs/physics.md: a
# cheaper c profile). Ant keeps Gymnasium's RK4: at its 5x longer timestep, 10 Euler-trained SA
# seeds walked 21 m where RK4-trained ones walked 70 m (Gymnasium return 1381 against 2019).
# Swimmer and Humanoid, not measured, keep Gymnasium's options.
_EULER_GYM = PhysicsProfile("euler", "newton", 100, 50)
_HUMANOID_GYM = PhysicsProfile("rk4", "pgs", 50, 50)  # MJX has no PGS: Humanoid's mjx profile is Newton

TASKS: dict[str, TaskConfig] = {
    "MultiHopper": TaskConfig(
        name="Hopper-v5",
        xml_file="hopper.xml",
        frame_skip=4,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        health_check="hopper",
        healthy_z_range=(0.7, INF),
        healthy_angle_range=(-0.2, 0.2),
        healthy_state_range=(-100.0, 100.0),
        reset_noise_scale=5e-3,
        excluded_qpos=1,
        clip_qvel=10.0,
        physics=_FAST,
        gymnasium_physics=_RK4_GYM,
        c_physics=_EULER_GYM,
    ),
    "MultiWalker2d": TaskConfig(
        name="Walker2d-v5",
        xml_file="walker2d_v5.xml",
        frame_skip=4,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        health_check="walker",
        healthy_z_range=(0.8, 2.0),
        healthy_angle_range=(-1.0, 1.0),
        reset_noise_scale=5e-3,
        excluded_qpos=1,
        clip_qvel=10.0,
        physics=_STABLE,
        gymnasium_physics=_RK4_GYM,
        c_physics=_EULER_GYM,
    ),
    "MultiHalfCheetah": TaskConfig(
        name="HalfCheetah-v5",
        xml_file="half_cheetah.xml",
        frame_skip=5,
        forward_reward_weight=1.0,
        ctrl_cost_weight=0.1,
        healthy_reward=0.0,
        reset_noise_scale=0.1,
        qvel_noise="normal",
        excluded_qpos=1,
        physics=_STABLE,
        gymnasium_physics=_EULER_GYM,
        c_physics=_EULER_GYM,
    ),
    "MultiSwimmer": TaskConfig(
        name="Swimmer-v5",
        xml_file="swimmer.xml",
        frame_skip=4,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-4,
        healthy_reward=0.0,
        reset_noise_scale=0.1,
        excluded_qpos=2,
        physics=_FAST,
        gymnasium_physics=_RK4_GYM,
        c_physics=_RK4_GYM,
    ),
    "MultiAnt": TaskConfig(
        name="Ant-v5",
        xml_file="ant.xml",
        frame_skip=5,
        forward_reward_weight=1.0,
        ctrl_cost_weight=0.5,
        contact_cost_weight=5e-4,
        healthy_reward=1.0,
        health_check="ant",
        healthy_z_range=(0.2, 1.0),
        contact_force_range=(-1.0, 1.0),
        reset_noise_scale=0.1,
        qvel_noise="normal",
        excluded_qpos=2,
        obs_extras=("cfrc_ext_clipped",),
        forward_measure="main_body_x",
        physics=_STABLE,
        gymnasium_physics=_RK4_GYM,
        c_physics=_RK4_GYM,
        lane_spacing=4.0,
    ),
    "MultiHumanoid": TaskConfig(
        name="Humanoid-v5",
        xml_file="humanoid.xml",
        frame_skip=5,
        forward_reward_weight=1.25,
        ctrl_cost_weight=0.1,
        contact_cost_weight=5e-7,
        contact_cost_range=(-INF, 10.0),
        healthy_reward=5.0,
        health_check="humanoid",
        healthy_z_range=(1.0, 2.0),
        reset_noise_scale=1e-2,
        excluded_qpos=2,
        obs_extras=("cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
        forward_measure="mass_center_x",
        physics=_STABLE,
        gymnasium_physics=_HUMANOID_GYM,
        c_physics=_HUMANOID_GYM,
        lane_spacing=3.0,
    ),
}
