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
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import ctypes.util
import dataclasses
import functools
import os
import threading
import weakref
from collections.abc import Collection

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

from mjx_race import ffi
from mjx_race.physics import RacerView, apply_profile, compile_spec, load_spec, single_model
from mjx_race.tasks import TaskConfig

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
WORDS = 2  # uint32 words per float64
WARNING_COUNT = 1  # mjWarningStat's second entry: how many times the warning fired
DERIVED = ("xpos", "xipos", "cinert", "cvel", "cfrc_ext", "qfrc_actuator")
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


def state_offsets(model: mujoco.MjModel) -> dict:
    """{component: offset} in an integration-state row of qpos, qvel and the warm start (the row
    holds the components of STATE_SPEC in the order of their bits)."""
    return {
        c: mujoco.mj_stateSize(model, int(STATE_SPEC) & (int(c) - 1))
        for c in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL, mujoco.mjtState.mjSTATE_WARMSTART)
    }


CPUS_ENV = "MJX_RACE_CPUS"  # a cap on cpu_count: a scheduler's share of a node (a Ray task's CPUs)


def cpu_count() -> int:
    """CPUs this process may run on: its CPU affinity, capped at $MJX_RACE_CPUS where that is set
    (a scheduler such as Ray leaves the affinity at every CPU of the node)."""
    cap = os.environ.get(CPUS_ENV)
    return min(len(os.sched_getaffinity(0)), int(cap)) if cap else len(os.sched_getaffinity(0))


_OVERRIDES: list[list[int]] = []  # the thread counts of the open `threads` blocks, newest last
_OVERRIDES_LOCK = threading.Lock()


@contextlib.contextmanager
def threads(n: int):
    """Within the block, every `c` physics call of this process runs on n MuJoCo threads (a
    Batch's count, the caller's included; the exact-contact-forces loop's workers; default: one
    per CPU). For K programs stepping physics side by side (`ppo.DeviceGroups`), n = CPUs / K:
    a batch's threads spin for about a millisecond after each call, so K batches of one thread
    per CPU spent the CPUs on spinning that the other programs' physics needed (2 programs on 2
    CPUs, one thread each, trained 1.06x faster than two each: docs/physics.md, "MuJoCo's threads per
    device"). Blocks may overlap; the newest open one counts."""
    if n < 1:
        raise ValueError(f"threads({n}): a physics call needs at least 1 thread")
    token = [n]  # its own object, so that its exit removes this block's entry, whatever the order
    with _OVERRIDES_LOCK:
        _OVERRIDES.append(token)
        ffi.set_threads(n)
    try:
        yield
    finally:
        with _OVERRIDES_LOCK:
            _OVERRIDES.remove(token)
            ffi.set_threads(_OVERRIDES[-1][0] if _OVERRIDES else 0)


def _thread_count(default: int) -> int:
    with _OVERRIDES_LOCK:
        return _OVERRIDES[-1][0] if _OVERRIDES else default


class _Batches:
    """Steppers per (simulation count, thread count, kind), made on first use: a `mujoco.batch.Batch`
    and its bound derived `fields`, or with `post_constraint` a `_Loop` (see RNE_SITE). A stepper
    serves one call at a time and XLA may run several callbacks at once, so a call takes a free
    one or makes one. Only the fields read are bound: a Batch copies out every bound field after
    each call, and Hopper's batch stepped 6 % slower with all six bound."""

    def __init__(self, model: mujoco.MjModel, nthread: int, post_constraint: bool, fields: tuple[str, ...] = DERIVED):
        self.model, self.nthread, self.post_constraint = model, nthread, post_constraint
        self.fields, self.offsets = fields, state_offsets(model)
        self._free: dict[tuple[int, int, bool], list] = {}  # (nsim, nthread, loop) -> free steppers
        self._lock = threading.Lock()

    def _make(self, nsim: int, nthread: int, loop: bool):
        if loop:
            return _Loop(self.model, nthread, self.fields)
        batch = mj_batch.Batch(self.model, nsim, nthread)
        return batch, {f: batch.bind(f) for f in self.fields}

    @contextlib.contextmanager
    def use(self, nsim: int, loop: bool | None = None):
        """A stepper of nsim simulations on `threads`' count (default `nthread`), for this call
        alone: a `_Loop` if `loop` (default: post_constraint), else a Batch and its bound fields."""
        loop = self.post_constraint if loop is None else loop
        key = (nsim, _thread_count(self.nthread), loop)
        with self._lock:
            free = self._free.setdefault(key, [])
            entry = free.pop() if free else None
        entry = entry or self._make(*key)
        try:
            yield entry
        finally:
            with self._lock:
                self._free[key].append(entry)


class _Loop:
    """Steps simulations as Gymnasium does (mj_step, then mj_rnePostConstraint), one MjData per
    thread; a MuJoCo warning during a simulation's step is its fault."""

    def __init__(self, model: mujoco.MjModel, nthread: int, fields: tuple[str, ...] = DERIVED):
        self.model, self.nthread, self.fields = model, nthread, fields  # the derived fields copied out
        self._pool = concurrent.futures.ThreadPoolExecutor(nthread)
        self._datas = [mujoco.MjData(model) for _ in range(nthread)]

    def _run(self, data, rows, ctrl, frame_skip, lo, hi, out):
        m = self.model
        for i in range(lo, hi):
            mujoco.mj_setState(m, data, rows[i], STATE_SPEC)
            data.ctrl[:] = ctrl[i]
            data.warning.number[:] = 0  # the MjData serves many simulations: count this step's only
            raised = False
            try:
                mujoco.mj_step(m, data, frame_skip)
                mujoco.mj_rnePostConstraint(m, data)
            except mujoco.FatalError:  # as mujoco.batch does: the simulation keeps its state
                mujoco.mj_setState(m, data, rows[i], STATE_SPEC)
                raised = True
            mujoco.mj_getState(m, data, out["state"][i], STATE_SPEC)
            for f in self.fields:
                out[f][i] = getattr(data, f)
            out["fault"][i] = raised or data.warning.number.sum() > 0

    def step(self, rows: np.ndarray, ctrl: np.ndarray, frame_skip: int) -> dict:
        n, d0 = rows.shape[0], self._datas[0]
        out = {
            "state": np.empty_like(rows),
            "fault": np.zeros(n, bool),
            **{f: np.empty((n,) + getattr(d0, f).shape) for f in self.fields},
        }
        size = -(-n // self.nthread)
        jobs = [
            self._pool.submit(self._run, self._datas[k], rows, ctrl, frame_skip, k * size, min(n, (k + 1) * size), out)
            for k in range(self.nthread)
        ]
        for job in jobs:
            job.result()
        return out


_LIBM = ctypes.CDLL(ctypes.util.find_library("m"))
_FENV_BYTES = 64  # >= sizeof(fenv_t): 32 on x86-64, 8 on aarch64
_FE_DFL_ENV = ctypes.c_void_p(-1)  # glibc's FE_DFL_ENV


@contextlib.contextmanager
def default_float_mode():
    """Within the block, this thread computes under the default floating-point environment. XLA
    runs a program, its callbacks included, with denormals flushed to zero (FTZ and DAZ on x86;
    seen in a callback), which MuJoCo and Gymnasium do not; threads started within the block (a
    Batch's, the exact loop's) keep the default for their lives. The FFI handlers do the same."""
    saved = ctypes.create_string_buffer(_FENV_BYTES)
    _LIBM.fegetenv(saved)
    _LIBM.fesetenv(_FE_DFL_ENV)
    try:
        yield
    finally:
        _LIBM.fesetenv(saved)


def _host_step(batches: _Batches, frame_skip: int, state: np.ndarray, ctrl: np.ndarray):
    with default_float_mode():
        return _host_step_default(batches, frame_skip, state, ctrl)


def _host_step_default(batches: _Batches, frame_skip: int, state: np.ndarray, ctrl: np.ndarray):
    """numpy [..., 2 * nstate] uint32 and [..., nu] float32 -> the next state [..., 2 * nstate]
    uint32, the packed float32 fields [..., nq + nv + ...] (qpos, qvel, then `batches.fields`) and
    the fault [...] (three outputs: each output of a callback cost ~15 us here)."""
    lead, fields = state.shape[:-1], batches.fields
    n = int(np.prod(lead))
    rows_in = np.ascontiguousarray(state.reshape(n, -1)).view(np.float64)
    if batches.post_constraint:
        with batches.use(n) as loop:
            out = loop.step(rows_in, ctrl.reshape(n, -1), frame_skip)
        rows, fault, floats = out["state"], out["fault"], _pack(batches, out["state"], out, fields)
    else:
        rows, fault, floats = _batch_step(batches, rows_in, ctrl.reshape(n, -1), frame_skip, fields)
    return tuple(x.reshape(lead + x.shape[1:]) for x in (rows.view(np.uint32), floats, fault))


def _pack(batches: _Batches, rows: np.ndarray | None, derived: dict, fields: tuple[str, ...]) -> np.ndarray:
    """[n, nq + nv + sizes of fields] float32: qpos and qvel of the state rows [n, nstate] (none
    without rows), then the derived fields [n, ...]."""
    m, parts = batches.model, []
    if rows is not None:
        qpos, qvel = (batches.offsets[c] for c in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL))
        parts = [rows[:, qpos : qpos + m.nq], rows[:, qvel : qvel + m.nv]]
    parts += [derived[f].reshape(derived[f].shape[0], -1) for f in fields]
    out = np.empty((parts[0].shape[0], sum(p.shape[1] for p in parts)), np.float32)
    start = 0
    for p in parts:
        out[:, start : start + p.shape[1]] = p
        start += p.shape[1]
    return out


def _batch_step(batches: _Batches, rows: np.ndarray, ctrl: np.ndarray, frame_skip: int, fields: tuple[str, ...]):
    """(next rows [n, nstate], fault [n], packed floats) of one `mujoco.batch` call."""
    with batches.use(rows.shape[0], loop=False) as (batch, derived):
        batch.state[:] = rows
        batch.ctrl[:] = ctrl
        # the counters persist per simulation slot and MuJoCo's auto-reset sets them to 1, so a
        # before/after comparison would miss a slot's second fault: count this call's only
        batch.warning[...] = 0
        raised = np.zeros(rows.shape[0], bool)
        try:
            batch.step(nstep=frame_skip)
        except mj_batch.SimulationError as err:  # those simulations kept their state
            raised[err.ids] = True
        fault = raised | (batch.warning[..., WARNING_COUNT].sum(-1) > 0)
        fault |= batch.state[:, 0] <= rows[:, 0]  # time ran back: MuJoCo reset the simulation
        rows_out = batch.state.copy()
        return rows_out, fault, _pack(batches, rows_out, derived, fields)


def _host_kinematics(batches: _Batches, fields: tuple[str, ...], state: np.ndarray):
    """The packed float32 fields [..., sizes] (body poses, com inertias and velocities) at the
    given states: a reset's observation."""
    lead = state.shape[:-1]
    n = int(np.prod(lead))
    with default_float_mode(), batches.use(n, loop=False) as (batch, derived):
        batch.state[:] = np.ascontiguousarray(state.reshape(n, -1)).view(np.float64)
        batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        floats = _pack(batches, None, derived, fields)
    return floats.reshape(lead + floats.shape[1:])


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
        self._batches = _Batches(m, nthread or cpu_count(), post, self.fields)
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
        """The float32 [*lead, K] that packs the fields `names` (the host's `_pack`)."""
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
            host = functools.partial(_host_step, self._batches, self.task.frame_skip)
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
                functools.partial(_host_kinematics, self._batches, names), shape, state, vmap_method="broadcast_all"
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
