"""The two layouts of a race world, behind one interface.

`VmapPhysics` steps N copies of the single-robot model, vmapped over the racer axis.
`SharedPhysics` steps one MjModel that holds N robots in lanes (built with `mujoco.MjSpec`).
Both expose the world as per-racer arrays (`RacerView`, leading axis N) indexed exactly as in the
single-robot model (body 0 is the world body), so that observation and reward code is the same.
"""

from __future__ import annotations

import abc
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_race.tasks import INTEGRATORS, SOLVERS, PhysicsProfile, TaskConfig

# Robots in different lanes must never collide; each racer gets its own collision bit, so the
# number of racers in one shared model is bounded by the width of MuJoCo's bit masks.
MAX_SHARED_RACERS = 31
ROBOT_ROOT_BODY = "torso"
FLOOR_GEOM = "floor"
LANE_PREFIX = "racer"  # racer k's bodies in the shared model are named f"racer{k}/<body>"


@struct.dataclass
class RacerView:
    """Per-racer physics quantities, each with a leading racer axis [N, ...]. The `c` backend
    computes only the fields the task reads (`mjx_race.env.read_fields`): the others are None."""

    qpos: jax.Array  # [N, nq]
    qvel: jax.Array  # [N, nv]
    xpos: jax.Array | None  # [N, nbody, 3]
    xipos: jax.Array | None  # [N, nbody, 3]
    cinert: jax.Array | None  # [N, nbody, 10]
    cvel: jax.Array | None  # [N, nbody, 6]
    cfrc_ext: jax.Array | None  # [N, nbody, 6]
    qfrc_actuator: jax.Array | None  # [N, nv]

    def computed(self, name: str) -> jax.Array:
        """The derived field `name` (`xpos`, ...); one the backend left out (not in the task's
        `read_fields`) is an error naming it, not a None read further on."""
        value = getattr(self, name)
        if value is None:
            raise ValueError(
                f"RacerView.{name} was not computed: the c backend computes only the fields "
                f"the task reads (mjx_race.env.read_fields)"
            )
        return value


def apply_profile(model: mujoco.MjModel, profile: PhysicsProfile) -> mujoco.MjModel:
    """Sets the integrator and solver settings of `model` in place and returns it."""
    model.opt.integrator = INTEGRATORS[profile.integrator]
    model.opt.solver = SOLVERS[profile.solver]
    model.opt.iterations = profile.iterations
    model.opt.ls_iterations = profile.ls_iterations
    return model


NO_TOTAL_MASS = -1.0  # MjSpec's compiler.settotalmass when the model sets none


def load_spec(xml_path: str) -> tuple[mujoco.MjSpec, float]:
    """(spec, total mass) of a Gymnasium asset, its compiler's `settotalmass` (HalfCheetah's 14 kg)
    taken out of the spec: MuJoCo deprecates that attribute, and `compile_spec` applies the mass
    to the compiled model as MuJoCo recommends instead (NO_TOTAL_MASS where the asset sets none)."""
    spec = mujoco.MjSpec.from_file(xml_path)
    total = float(spec.compiler.settotalmass)
    spec.compiler.settotalmass = NO_TOTAL_MASS
    return spec, total


def compile_spec(spec: mujoco.MjSpec, total_mass: float = NO_TOTAL_MASS) -> mujoco.MjModel:
    """`spec` compiled, its masses and inertias scaled to `total_mass` (mj_setTotalmass, then
    mj_setConst for the constants derived from them) where it is set."""
    model = spec.compile()
    if total_mass > 0:
        mujoco.mj_setTotalmass(model, total_mass)
        mujoco.mj_setConst(model, mujoco.MjData(model))
    return model


def single_model(task: TaskConfig) -> mujoco.MjModel:
    """The Gymnasium robot's MjModel with our physics profile."""
    return apply_profile(compile_spec(*load_spec(task.xml_path)), task.physics)


def _lane_bit(lane: int) -> int:
    return 1 << (lane + 1)


def _robot_spec(task: TaskConfig, lane: int) -> mujoco.MjSpec:
    """One robot's spec, stripped of the floor and lights, with collision bits of its lane only."""
    spec, _ = load_spec(task.xml_path)  # its masses come from `single_model` (see `shared_model`)
    spec.delete(spec.geom(FLOOR_GEOM))
    for light in list(spec.worldbody.lights):
        spec.delete(light)
    for geom in spec.body(ROBOT_ROOT_BODY).find_all(mujoco.mjtObj.mjOBJ_GEOM):
        geom.contype = _lane_bit(lane) if geom.contype else 0
        geom.conaffinity = _lane_bit(lane) if geom.conaffinity else 0
    return spec


def shared_model(task: TaskConfig, num_racers: int) -> mujoco.MjModel:
    """One MjModel with `num_racers` copies of the robot, lane k at y = k * lane_spacing.

    Masses and inertias are copied from the single-robot model, so that HalfCheetah's total mass
    weighs each robot as Gymnasium does (not the whole scene).
    """
    if num_racers > MAX_SHARED_RACERS:
        raise ValueError(f"layout='shared' supports at most {MAX_SHARED_RACERS} racers, got {num_racers}")
    scene, _ = load_spec(task.xml_path)
    scene.delete(scene.body(ROBOT_ROOT_BODY))
    every_lane = sum(_lane_bit(k) for k in range(num_racers))
    for geom in scene.worldbody.geoms:
        geom.contype = every_lane if geom.contype else 0
        geom.conaffinity = every_lane if geom.conaffinity else 0
    for lane in range(num_racers):
        frame = scene.worldbody.add_frame(pos=[0.0, lane * task.lane_spacing, 0.0])
        frame.attach_body(_robot_spec(task, lane).body(ROBOT_ROOT_BODY), f"{LANE_PREFIX}{lane}/", "")
    model = scene.compile()
    single = single_model(task)
    model.body_mass[1:] = np.tile(single.body_mass[1:], num_racers)
    model.body_inertia[1:] = np.tile(single.body_inertia[1:], (num_racers, 1))
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return apply_profile(model, task.physics)


def lane_of_body(name: str) -> int | None:
    """The racer (lane) a body of the shared model belongs to, None for the scene's own."""
    return int(name[len(LANE_PREFIX) :].split("/")[0]) if name.startswith(LANE_PREFIX) else None


def lane_qpos_offset(shared: mujoco.MjModel, single: mujoco.MjModel, num_racers: int) -> np.ndarray:
    """[N, nq] what racer k's qpos in the shared model adds to its own: free joints store world
    positions, so the lane offset shows in qpos (hinge and slide joints: zeros)."""
    return shared.qpos0.reshape(num_racers, single.nq) - single.qpos0


def _fresh(model: mjx.Model, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
    """Fresh data at (qpos, qvel) with what a reset observation needs: body poses, com inertias
    and velocities.

    Gymnasium's reset (mj_resetData, set_state, mj_forward) leaves contact and actuator forces at
    zero (ctrl is zero, every actuator of these robots is a motor) and carries no warm start; a
    full `mjx.forward` would give the same observation at about twice the compile time, and
    `mjx.step` recomputes everything from qpos and qvel anyway.
    """
    data = mjx.make_data(model, device=jax.local_devices()[0]).replace(qpos=qpos, qvel=qvel)
    return mjx.com_vel(model, mjx.com_pos(model, mjx.kinematics(model, data)))


def _multi_step(model: mjx.Model, data: mjx.Data, ctrl: jax.Array, frame_skip: int, post: bool):
    """`frame_skip` physics steps under one control, then (for contact forces) RNE post-constraint."""
    data = data.replace(ctrl=ctrl)
    data = jax.lax.fori_loop(0, frame_skip, lambda _, d: mjx.step(model, d), data)
    return mjx.rne_postconstraint(model, data) if post else data


@functools.cache
def _programs(task: TaskConfig, shared_racers: int | None, post: bool):
    """(MjModel, mjx model, jitted fresh-data, jitted multi-step) of the single-robot model
    (shared_racers None) or of the shared model of that many racers, built once per process.

    Tracing MJX dominates the time to compile a world; the jitted pieces are traced once and their
    jaxprs reused wherever they are called (training rollouts, auto-resets, evaluation, every N),
    each call site only re-batching the cached jaxpr.
    """
    mj_model = single_model(task) if shared_racers is None else shared_model(task, shared_racers)
    # MJX's default is jax.devices()[0], process 0's in a multi-host run: a program of any other
    # process may not close over it
    model = mjx.put_model(mj_model, device=jax.local_devices()[0])
    fresh = jax.jit(functools.partial(_fresh, model))
    step = jax.jit(functools.partial(_multi_step, model, frame_skip=task.frame_skip, post=post))
    return mj_model, model, fresh, step


class _MJXPhysics(abc.ABC):
    """What the MJX layouts share: holding racers, and fault reports (MJX has none)."""

    backend = "mjx"
    num_racers: int

    @abc.abstractmethod
    def view(self, data: mjx.Data) -> RacerView:
        """The racers' RacerView [N, ...] of the world's data."""

    @abc.abstractmethod
    def set_state(self, data: mjx.Data, qpos: jax.Array, qvel: jax.Array, clear_warmstart: jax.Array | None = None) -> mjx.Data:
        """Racer states qpos [N, nq], qvel [N, nv] (see the layouts')."""

    def hold(self, data: mjx.Data, out: jax.Array, qpos: jax.Array, clear_warmstart: jax.Array) -> mjx.Data:
        """Racers where `out` [N] to qpos [N, nq] at rest (a fallen racer is held where it fell)."""
        view = self.view(data)
        return self.set_state(
            data, jnp.where(out[:, None], qpos, view.qpos), jnp.where(out[:, None], 0.0, view.qvel), clear_warmstart
        )

    def fault(self, data: mjx.Data) -> jax.Array:
        """[N] bool: the engine reported a failed step (MJX reports none; non-finite states are
        caught by the race)."""
        return jnp.zeros(self.num_racers, bool)


class VmapPhysics(_MJXPhysics):
    """N single-robot MJX models stepped under `vmap` over the racer axis."""

    layout = "vmap"

    def __init__(self, task: TaskConfig, num_racers: int, needs_cfrc: bool):
        self.num_racers = num_racers
        self.mj_model, self.model, self._fresh, self._step = _programs(task, None, needs_cfrc)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Fresh data of the world with racer states qpos [N, nq], qvel [N, nv] (see `_fresh`)."""
        return jax.vmap(self._fresh)(qpos, qvel)

    def step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """One environment step of every racer under ctrl [N, nu]."""
        return jax.vmap(self._step)(data, ctrl)

    def set_state(self, data: mjx.Data, qpos: jax.Array, qvel: jax.Array, clear_warmstart: jax.Array | None = None) -> mjx.Data:
        """Racer states qpos [N, nq], qvel [N, nv]; the solver's warm start is zeroed for racers
        where `clear_warmstart` [N] (a diverged step's would poison the next one)."""
        data = data.replace(qpos=qpos, qvel=qvel)
        if clear_warmstart is None:
            return data
        return data.replace(qacc_warmstart=jnp.where(clear_warmstart[:, None], 0.0, data.qacc_warmstart))

    def view(self, data: mjx.Data) -> RacerView:
        return RacerView(
            qpos=data.qpos,
            qvel=data.qvel,
            xpos=data.xpos,
            xipos=data.xipos,
            cinert=data._impl.cinert,
            cvel=data.cvel,
            cfrc_ext=data._impl.cfrc_ext,
            qfrc_actuator=data.qfrc_actuator,
        )


class SharedPhysics(_MJXPhysics):
    """One MJX model holding all N robots in lanes; per-racer views by reshaping."""

    layout = "shared"

    def __init__(self, task: TaskConfig, num_racers: int, needs_cfrc: bool):
        self.num_racers = num_racers
        single = single_model(task)
        self.nq, self.nv, self.nu, self.nbody = single.nq, single.nv, single.nu, single.nbody
        self.mj_model, self.model, self._fresh, self._step = _programs(task, num_racers, needs_cfrc)
        # racers see their own qpos, as in the single-robot model
        self.qpos_offset = jnp.asarray(lane_qpos_offset(self.mj_model, single, num_racers), jnp.float32)
        lanes = np.arange(num_racers) * task.lane_spacing
        # [N, nbody, 3]: the y offset of each racer's lane, zero on the world body's row.
        shift = np.zeros((num_racers, self.nbody, 3), np.float32)
        shift[:, 1:, 1] = lanes[:, None]
        self.lane_shift = jnp.asarray(shift)

    def _racers(self, x: jax.Array) -> jax.Array:
        """[N * k, ...] -> [N, k, ...]."""
        return x.reshape((self.num_racers, -1) + x.shape[1:])

    def _bodies(self, x: jax.Array) -> jax.Array:
        """[1 + N * (nbody - 1), d] -> [N, nbody, d], each racer's rows behind the world body's."""
        world = jnp.broadcast_to(x[:1], (self.num_racers, 1) + x.shape[1:])
        return jnp.concatenate([world, self._racers(x[1:])], axis=1)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        return self._fresh((qpos + self.qpos_offset).reshape(-1), qvel.reshape(-1))

    def step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        return self._step(data, ctrl.reshape(-1))

    def set_state(self, data: mjx.Data, qpos: jax.Array, qvel: jax.Array, clear_warmstart: jax.Array | None = None) -> mjx.Data:
        data = data.replace(qpos=(qpos + self.qpos_offset).reshape(-1), qvel=qvel.reshape(-1))
        if clear_warmstart is None:
            return data
        warm = jnp.where(clear_warmstart[:, None], 0.0, self._racers(data.qacc_warmstart))
        return data.replace(qacc_warmstart=warm.reshape(-1))

    def view(self, data: mjx.Data) -> RacerView:
        return RacerView(
            qpos=self._racers(data.qpos) - self.qpos_offset,
            qvel=self._racers(data.qvel),
            xpos=self._bodies(data.xpos) - self.lane_shift,
            xipos=self._bodies(data.xipos) - self.lane_shift,
            cinert=self._bodies(data._impl.cinert),
            cvel=self._bodies(data.cvel),
            cfrc_ext=self._bodies(data._impl.cfrc_ext),
            qfrc_actuator=self._racers(data.qfrc_actuator),
        )
