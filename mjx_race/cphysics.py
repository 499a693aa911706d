"""The `c` physics backend: MuJoCo's C engine (its batch API) stepped from inside jitted JAX.

Each racer is one simulation of the single-robot model. Its whole integration state
(`mjSTATE_INTEGRATION`: time, qpos, qvel, warm start, ctrl, ...) lives in the race state as the
float64 row's bits (uint32 pairs, since JAX runs float32), so a step is stateless and exact: the
same state and control give bit for bit what MuJoCo (and Gymnasium) compute (the engine's
objects only hold scratch memory and this step's warning counts). A step is ONE call, for every
vmapped seed, world and racer, on a MuJoCo batch's thread pool: an XLA FFI handler into MuJoCo's C
batch API (`mjx_race.ffi`, built once per machine), or where it cannot be built a
`jax.pure_callback` into `mujoco.batch`, with the same results bit for bit (both under the default
floating-point environment, not XLA's flushed denormals). It returns the next state and, as
float32, the derived fields that observations and rewards read. A simulation that raises, or that
MuJoCo warns about during the step (a blow-up, after which MuJoCo resets it), is reported in
`fault`: the race puts that racer out.

This module is the JAX side: the state as the race carries it (`CData`) and `CPhysics`, which
traces the call. The callback's host function and what both ways share (the state layout, the
thread count) are `mjx_race.c_host`; the floating-point environment is `mjx_race.fenv`. Split
that way so that what runs in a trace and what runs on the host in numpy sit in separate files.
"""

from __future__ import annotations

import dataclasses
import functools
import weakref
from collections.abc import Collection

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mjx_race import c_host, ffi
from mjx_race.c_host import DERIVED, STATE_SPEC
from mjx_race.physics import RacerView, apply_profile, compile_spec, load_spec, single_model
from mjx_race.tasks import TaskConfig

WORDS = 2  # uint32 words per float64
KINEMATIC = DERIVED[:4]  # the derived fields a reset computes (mj_forward to the velocity stage)
# Gymnasium calls mj_rnePostConstraint after its steps for cfrc_ext; mujoco.batch has no such
# call, so a sensor that needs it makes MuJoCo compute cfrc_ext within the last substep: the same
# numbers under Euler (and the implicit integrators), but those of the substep's first stage
# under RK4, whose later stages skip sensors. With `exact_contact_forces`, RK4 tasks that read
# cfrc_ext (Ant, Humanoid) are stepped as Gymnasium does, calling mj_rnePostConstraint after the
# step: by the FFI handlers through mjb_apply (as fast as the default step), or on the callback
# path by a pool of threads over one MjData each (3x slower; benchmarks/c_backend.py --exact).
RNE_SITE = "mjx_race_rne_probe"
RK4 = mujoco.mjtIntegrator.mjINT_RK4


@struct.dataclass
class CData:
    """One racer's C simulation (a leading racer axis N in the race state). Of the derived fields,
    only those the task reads (`CPhysics.fields`) are computed; the others are None."""

    state: jax.Array  # [2 * nstate] uint32: the float64 integration state's bits
    qpos: jax.Array  # [nq] float32, as every field below
    qvel: jax.Array  # [nv]
    fault: jax.Array  # [] bool: MuJoCo raised or warned in the last step
    xpos: jax.Array | None = None  # [nbody, 3]
    xipos: jax.Array | None = None  # [nbody, 3]
    cinert: jax.Array | None = None  # [nbody, 10]
    cvel: jax.Array | None = None  # [nbody, 6]
    cfrc_ext: jax.Array | None = None  # [nbody, 6]
    qfrc_actuator: jax.Array | None = None  # [nv]


def f64_bits(x: jax.Array) -> jax.Array:
    """float32 [...] -> uint32 [..., 2]: the little-endian words of each value as a float64
    (exact: every float32 is a float64; subnormals flush to signed zero)."""
    b = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    sign, exp, man = b >> 31, (b >> 23) & 0xFF, b & 0x7FFFFF
    exp64 = jnp.where(exp == 0xFF, jnp.uint32(0x7FF), exp + jnp.uint32(1023 - 127))
    normal = exp != 0
    hi = jnp.where(normal, (sign << 31) | (exp64 << 20) | (man >> 3), sign << 31)
    lo = jnp.where(normal, (man & 7) << 29, jnp.uint32(0))
    return jnp.stack([lo, hi], axis=-1).astype(jnp.uint32)


def c_model(task: TaskConfig, needs_cfrc: bool) -> mujoco.MjModel:
    """The single-robot model with the task's profile, plus a probe sensor where cfrc_ext is read."""
    if not needs_cfrc:
        return single_model(task)
    spec, total_mass = load_spec(task.xml_path)
    spec.worldbody.first_body().add_site(name=RNE_SITE)
    spec.add_sensor(type=mujoco.mjtSensor.mjSENS_ACCELEROMETER, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=RNE_SITE)
    return apply_profile(compile_spec(spec, total_mass), task.physics)


class CPhysics:
    """N single-robot C simulations, one per racer (the `vmap` layout's semantics)."""

    layout = "vmap"
    backend = "c"

    def __init__(
        self,
        task: TaskConfig,
        num_racers: int,
        fields: Collection[str] = DERIVED,
        nthread: int | None = None,
        exact_contact_forces: bool = False,
        call: str | None = None,
    ):
        """`call`: `ffi`, `callback` or `auto` (default $MJX_RACE_C_CALL, else `auto`: `mjx_race.ffi`)."""
        unknown = set(fields) - set(DERIVED)
        if unknown:
            raise ValueError(f"unknown derived fields {sorted(unknown)}; allowed: {list(DERIVED)}")
        if nthread is not None and nthread < 1:
            raise ValueError(f"nthread={nthread}: a physics call needs at least 1 thread")
        self.task, self.num_racers = task, num_racers
        self.fields = tuple(f for f in DERIVED if f in fields)  # computed each step, as float32
        needs_cfrc = "cfrc_ext" in self.fields
        self.mj_model = c_model(task, needs_cfrc)
        m = self.mj_model
        self.nq, self.nv, self.nu, self.nbody = m.nq, m.nv, m.nu, m.nbody
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        self._shape = {
            "qpos": (m.nq,),
            "qvel": (m.nv,),
            "xpos": (m.nbody, 3),
            "xipos": (m.nbody, 3),
            "cinert": (m.nbody, 10),
            "cvel": (m.nbody, 6),
            "cfrc_ext": (m.nbody, 6),
            "qfrc_actuator": (m.nv,),
        }
        post = exact_contact_forces and needs_cfrc and m.opt.integrator == RK4
        self.exact = post  # whether steps end in mj_rnePostConstraint (it changes only RK4's cfrc_ext)
        self._batches = c_host.Batches(m, nthread or c_host.cpu_count(), post, self.fields)
        self._offset = self._batches.offsets
        self.call = ffi.resolve_call(call)
        self._step_target = ffi.EXACT_STEP_TARGET if post else ffi.STEP_TARGET
        if self.call == "ffi":
            key = ffi.register(m)
            weakref.finalize(self, ffi.unregister, key)  # the last user of a model frees its batches
            self._attrs = dict(model=np.int64(key), threads=np.int64(self._batches.nthread))
        # the integration state after mj_resetData (zeros but for model defaults such as eq_active)
        data = mujoco.MjData(m)
        template = np.zeros(self.nstate)
        mujoco.mj_getState(m, data, template, STATE_SPEC)
        self._template = jnp.asarray(template.view(np.uint32))

    def _packed(self, names: tuple[str, ...], lead: tuple = ()) -> jax.ShapeDtypeStruct:
        """The float32 [*lead, K] that packs the fields `names` (the host's `c_host._pack`)."""
        return jax.ShapeDtypeStruct(lead + (sum(int(np.prod(self._shape[f])) for f in names),), jnp.float32)

    def _unpack(self, floats: jax.Array, names: tuple[str, ...]) -> dict:
        """{name: [..., *shape]} of the packed floats [..., K]."""
        out, start = {}, 0
        for name in names:
            shape = self._shape[name]
            size = int(np.prod(shape))
            out[name] = floats[..., start : start + size].reshape(floats.shape[:-1] + shape)
            start += size
        return out

    def _write(self, state: jax.Array, component, values: jax.Array, current: jax.Array | None = None):
        """state [.., 2 * nstate] with `component`'s entries set to float32 values [.., k]; an entry
        equal to `current` (the float32 rounding of the state's) keeps its exact float64."""
        start, k = WORDS * self._offset[component], values.shape[-1]
        bits = f64_bits(values)
        if current is not None:
            old = state[..., start : start + WORDS * k].reshape(values.shape + (WORDS,))
            bits = jnp.where((values == current)[..., None], old, bits)
        return state.at[..., start : start + WORDS * k].set(bits.reshape(values.shape[:-1] + (-1,)))

    def _mask(self, names: tuple[str, ...]) -> np.int64:
        """The FFI handlers' bit mask of derived fields."""
        return np.int64(sum(1 << DERIVED.index(f) for f in names))

    def _step_one(self, state: jax.Array, ctrl: jax.Array) -> CData:
        names = ("qpos", "qvel") + self.fields
        shapes = (
            jax.ShapeDtypeStruct((WORDS * self.nstate,), jnp.uint32),
            self._packed(names),
            jax.ShapeDtypeStruct((), jnp.bool_),
        )
        ctrl = ctrl.astype(jnp.float32)
        if self.call == "ffi":
            call = jax.ffi.ffi_call(self._step_target, shapes, vmap_method="broadcast_all")
            state, floats, fault = call(
                state, ctrl, fields=self._mask(self.fields), frame_skip=np.int64(self.task.frame_skip), **self._attrs
            )
        else:
            host = functools.partial(c_host.host_step, self._batches, self.task.frame_skip)
            state, floats, fault = jax.pure_callback(host, shapes, state, ctrl, vmap_method="broadcast_all")
        return CData(state=state, fault=fault, **self._unpack(floats, names))

    def _kinematics(self, state: jax.Array, names: tuple[str, ...]) -> dict:
        """{name: [n, ...]} of the derived fields `names` at the states [n, 2 * nstate]."""
        shape = self._packed(names, state.shape[:1])
        if self.call == "ffi":
            call = jax.ffi.ffi_call(ffi.FORWARD_TARGET, shape, vmap_method="broadcast_all")
            floats = call(state, fields=self._mask(names), **self._attrs)
        else:
            floats = jax.pure_callback(
                functools.partial(c_host.host_kinematics, self._batches, names), shape, state, vmap_method="broadcast_all"
            )
        return self._unpack(floats, names)

    def step(self, data: CData, ctrl: jax.Array) -> CData:
        """One environment step (frame_skip substeps) of every racer under ctrl [N, nu]."""
        return jax.vmap(self._step_one)(data.state, ctrl)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> CData:
        """Racers at qpos [N, nq], qvel [N, nv], as Gymnasium's reset leaves them (no warm start;
        of the fields the task reads, contact and actuator forces zero, body poses and velocities
        computed; the others None)."""
        state = jnp.broadcast_to(self._template, (qpos.shape[0],) + self._template.shape)
        state = self._write(self._write(state, mujoco.mjtState.mjSTATE_QPOS, qpos), mujoco.mjtState.mjSTATE_QVEL, qvel)
        n = qpos.shape[0]
        kinematic = tuple(f for f in self.fields if f in KINEMATIC)
        fields = {f: jnp.zeros((n,) + self._shape[f], jnp.float32) for f in self.fields}
        if kinematic:
            fields.update(self._kinematics(state, kinematic))
        return CData(
            state=state, qpos=qpos.astype(jnp.float32), qvel=qvel.astype(jnp.float32), fault=jnp.zeros(n, bool), **fields
        )

    def set_state(self, data: CData, qpos: jax.Array, qvel: jax.Array, clear_warmstart: jax.Array | None = None) -> CData:
        """Every racer to the float32 qpos [N, nq], qvel [N, nv] (as float64); entries left at the
        data's own values keep their exact float64, so `set_state(d, view.qpos, view.qvel)` is d."""
        state = self._write(data.state, mujoco.mjtState.mjSTATE_QPOS, qpos, data.qpos)
        state = self._write(state, mujoco.mjtState.mjSTATE_QVEL, qvel, data.qvel)
        data = dataclasses.replace(data, state=state, qpos=qpos, qvel=qvel)
        return self._clear(data, clear_warmstart)

    def hold(self, data: CData, out: jax.Array, qpos: jax.Array, clear_warmstart: jax.Array) -> CData:
        """Racers where `out` [N] to qpos [N, nq] at rest; the others keep their exact state."""
        rest = jnp.zeros_like(data.qvel)
        state = self._write(data.state, mujoco.mjtState.mjSTATE_QPOS, qpos, data.qpos)
        state = self._write(state, mujoco.mjtState.mjSTATE_QVEL, rest)  # exact zeros, every entry
        held = dataclasses.replace(data, state=state, qpos=qpos, qvel=rest)
        data = jax.tree.map(lambda h, d: jnp.where(out.reshape(out.shape + (1,) * (d.ndim - 1)), h, d), held, data)
        return self._clear(data, clear_warmstart)

    def _clear(self, data: CData, clear: jax.Array | None) -> CData:
        if clear is None:
            return data
        zero = self._write(data.state, mujoco.mjtState.mjSTATE_WARMSTART, jnp.zeros((clear.shape[0], self.nv)))
        return dataclasses.replace(data, state=jnp.where(clear[:, None], zero, data.state))

    def fault(self, data: CData) -> jax.Array:
        return data.fault

    def view(self, data: CData) -> RacerView:
        return RacerView(
            qpos=data.qpos,
            qvel=data.qvel,
            xpos=data.xpos,
            xipos=data.xipos,
            cinert=data.cinert,
            cvel=data.cvel,
            cfrc_ext=data.cfrc_ext,
            qfrc_actuator=data.qfrc_actuator,
        )
