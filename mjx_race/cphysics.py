"""The `c` physics backend: MuJoCo's C engine (`mujoco.batch`) stepped from inside jitted JAX.

Each racer is one simulation of the single-robot model. Its whole integration state
(`mjSTATE_INTEGRATION`: time, qpos, qvel, warm start, ctrl, ...) lives in the race state as the
float64 row's bits (uint32 pairs, since JAX runs float32), so a step is stateless and exact: the
same state and control give bit for bit what MuJoCo (and Gymnasium) compute (the engine's
objects only hold scratch memory and this step's warning counts). A step is one
`jax.pure_callback` whose `vmap_method` turns every vmapped seed, world and racer into ONE call on
`mujoco.batch`'s thread pool; it returns the next state and, as float32, the derived fields that
observations and rewards read. A simulation that raises, or that MuJoCo warns about during the
step (a blow-up, after which MuJoCo resets it), is reported in `fault`: the race puts that racer out.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import batch as mj_batch

from mjx_race.physics import RacerView, apply_profile, single_model
from mjx_race.tasks import TaskConfig

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
WORDS = 2  # uint32 words per float64
WARNING_COUNT = 1  # mjWarningStat's second entry: how many times the warning fired
DERIVED = ("xpos", "xipos", "cinert", "cvel", "cfrc_ext", "qfrc_actuator")
# Gymnasium calls mj_rnePostConstraint after its steps for cfrc_ext; mujoco.batch has no such
# call, so a sensor that needs it makes MuJoCo compute cfrc_ext within the last substep: the same
# numbers under Euler (and the implicit integrators), but those of the substep's first stage
# under RK4, whose later stages skip sensors. With `exact_contact_forces`, RK4 tasks that read
# cfrc_ext (Ant, Humanoid) are stepped instead by a pool of threads over one MjData each, calling
# mj_rnePostConstraint as Gymnasium does: exact, but several times slower (benchmarks/c_backend.py).
RNE_SITE = "mjx_race_rne_probe"
RK4 = mujoco.mjtIntegrator.mjINT_RK4


@struct.dataclass
class CData:
    """One racer's C simulation (a leading racer axis N in the race state)."""

    state: jax.Array  # [2 * nstate] uint32: the float64 integration state's bits
    qpos: jax.Array  # [nq] float32, as every field below
    qvel: jax.Array  # [nv]
    xpos: jax.Array  # [nbody, 3]
    xipos: jax.Array  # [nbody, 3]
    cinert: jax.Array  # [nbody, 10]
    cvel: jax.Array  # [nbody, 6]
    cfrc_ext: jax.Array  # [nbody, 6]
    qfrc_actuator: jax.Array  # [nv]
    fault: jax.Array  # [] bool: MuJoCo raised or warned in the last step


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
    spec = mujoco.MjSpec.from_file(task.xml_path)
    spec.worldbody.first_body().add_site(name=RNE_SITE)
    spec.add_sensor(type=mujoco.mjtSensor.mjSENS_ACCELEROMETER, objtype=mujoco.mjtObj.mjOBJ_SITE,
                    objname=RNE_SITE)
    return apply_profile(spec.compile(), task.physics)


def state_offsets(model: mujoco.MjModel) -> dict:
    """{component: offset} in an integration-state row of qpos, qvel and the warm start (the row
    holds the components of STATE_SPEC in the order of their bits)."""
    return {c: mujoco.mj_stateSize(model, int(STATE_SPEC) & (int(c) - 1))
            for c in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL,
                      mujoco.mjtState.mjSTATE_WARMSTART)}


class _Batches:
    """`mujoco.batch.Batch`es per simulation count, made on first use: a Batch serves one call at
    a time and XLA may run several callbacks at once, so a call takes a free Batch or makes one.
    With `post_constraint`, steps go through `_Loop` instead (see RNE_SITE)."""

    def __init__(self, model: mujoco.MjModel, nthread: int, post_constraint: bool):
        self.model, self.nthread, self.post_constraint = model, nthread, post_constraint
        self.offsets = state_offsets(model)
        self._free, self._lock = {}, threading.Lock()

    @contextlib.contextmanager
    def use(self, nsim: int):
        """(Batch, its bound derived fields), for this call alone."""
        with self._lock:
            free = self._free.setdefault(nsim, [])
            entry = free.pop() if free else None
        if entry is None:
            batch = mj_batch.Batch(self.model, nsim, self.nthread)
            entry = (batch, {f: batch.bind(f) for f in DERIVED})
        try:
            yield entry
        finally:
            with self._lock:
                self._free[nsim].append(entry)

    @functools.cached_property
    def loop(self) -> "_Loop":
        return _Loop(self.model, self.nthread)


class _Loop:
    """Steps simulations as Gymnasium does (mj_step, then mj_rnePostConstraint), one MjData per
    thread; a MuJoCo warning during a simulation's step is its fault."""

    def __init__(self, model: mujoco.MjModel, nthread: int):
        self.model, self.nthread = model, nthread
        self._pool = concurrent.futures.ThreadPoolExecutor(nthread)
        self._datas = [mujoco.MjData(model) for _ in range(nthread)]
        self._lock = threading.Lock()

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
            for f in DERIVED:
                out[f][i] = getattr(data, f)
            out["fault"][i] = raised or data.warning.number.sum() > 0

    def step(self, rows: np.ndarray, ctrl: np.ndarray, frame_skip: int) -> dict:
        n, d0 = rows.shape[0], self._datas[0]
        out = {"state": np.empty_like(rows), "fault": np.zeros(n, bool),
               **{f: np.empty((n,) + getattr(d0, f).shape) for f in DERIVED}}
        size = -(-n // self.nthread)
        with self._lock:
            jobs = [self._pool.submit(self._run, self._datas[k], rows, ctrl, frame_skip,
                                      k * size, min(n, (k + 1) * size), out) for k in range(self.nthread)]
            for job in jobs:
                job.result()
        return out


def _host_step(batches: _Batches, frame_skip: int, state: np.ndarray, ctrl: np.ndarray):
    """numpy [..., 2 * nstate] uint32 and [..., nu] float32 -> the outputs of `CPhysics._step_one`."""
    lead = state.shape[:-1]
    n = int(np.prod(lead))
    rows_in = np.ascontiguousarray(state.reshape(n, -1)).view(np.float64)
    if batches.post_constraint:
        out = batches.loop.step(rows_in, ctrl.reshape(n, -1), frame_skip)
        rows, fault, fields = out["state"], out["fault"], [out[f].astype(np.float32) for f in DERIVED]
    else:
        rows, fault, fields = _batch_step(batches, rows_in, ctrl.reshape(n, -1), frame_skip)
    qpos, qvel = (batches.offsets[c] for c in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL))
    m = batches.model
    out = [rows.view(np.uint32), rows[:, qpos:qpos + m.nq].astype(np.float32),
           rows[:, qvel:qvel + m.nv].astype(np.float32), *fields, fault]
    return tuple(x.reshape(lead + x.shape[1:]) for x in out)


def _batch_step(batches: _Batches, rows: np.ndarray, ctrl: np.ndarray, frame_skip: int):
    """(next rows [n, nstate], fault [n], derived fields) of one `mujoco.batch` call."""
    with batches.use(rows.shape[0]) as (batch, derived):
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
        return batch.state.copy(), fault, [derived[f].astype(np.float32) for f in DERIVED]


def _host_kinematics(batches: _Batches, state: np.ndarray):
    """Body poses, com inertias and velocities at the given states (a reset's observation)."""
    lead = state.shape[:-1]
    n = int(np.prod(lead))
    with batches.use(n) as (batch, derived):
        batch.state[:] = np.ascontiguousarray(state.reshape(n, -1)).view(np.float64)
        batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        fields = [derived[f].astype(np.float32) for f in DERIVED[:4]]
    return tuple(x.reshape(lead + x.shape[1:]) for x in fields)


class CPhysics:
    """N single-robot C simulations, one per racer (the `vmap` layout's semantics)."""

    layout = "vmap"
    backend = "c"

    def __init__(self, task: TaskConfig, num_racers: int, needs_cfrc: bool, nthread: int | None = None,
                 exact_contact_forces: bool = False):
        self.task, self.num_racers = task, num_racers
        self.mj_model = c_model(task, needs_cfrc)
        m = self.mj_model
        self.nq, self.nv, self.nu, self.nbody = m.nq, m.nv, m.nu, m.nbody
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        post = exact_contact_forces and needs_cfrc and m.opt.integrator == RK4
        self._batches = _Batches(m, nthread or len(os.sched_getaffinity(0)), post)
        self._offset = self._batches.offsets
        # the integration state after mj_resetData (zeros but for model defaults such as eq_active)
        data = mujoco.MjData(m)
        template = np.zeros(self.nstate)
        mujoco.mj_getState(m, data, template, STATE_SPEC)
        self._template = jnp.asarray(template.view(np.uint32))
        self._kinematics_at_reset = task.forward_measure != "root_x" or bool(task.obs_extras)

    def _shapes(self):
        f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
        return (jax.ShapeDtypeStruct((WORDS * self.nstate,), jnp.uint32), f32(self.nq), f32(self.nv),
                f32(self.nbody, 3), f32(self.nbody, 3), f32(self.nbody, 10), f32(self.nbody, 6),
                f32(self.nbody, 6), f32(self.nv), jax.ShapeDtypeStruct((), jnp.bool_))

    def _write(self, state: jax.Array, component, values: jax.Array, current: jax.Array | None = None):
        """state [.., 2 * nstate] with `component`'s entries set to float32 values [.., k]; an entry
        equal to `current` (the float32 rounding of the state's) keeps its exact float64."""
        start, k = WORDS * self._offset[component], values.shape[-1]
        bits = f64_bits(values)
        if current is not None:
            old = state[..., start:start + WORDS * k].reshape(values.shape + (WORDS,))
            bits = jnp.where((values == current)[..., None], old, bits)
        return state.at[..., start:start + WORDS * k].set(bits.reshape(values.shape[:-1] + (-1,)))

    def _step_one(self, state: jax.Array, ctrl: jax.Array) -> CData:
        host = functools.partial(_host_step, self._batches, self.task.frame_skip)
        out = jax.pure_callback(host, self._shapes(), state, ctrl, vmap_method="broadcast_all")
        return CData(*out)

    def step(self, data: CData, ctrl: jax.Array) -> CData:
        """One environment step (frame_skip substeps) of every racer under ctrl [N, nu]."""
        return jax.vmap(self._step_one)(data.state, ctrl)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> CData:
        """Racers at qpos [N, nq], qvel [N, nv], as Gymnasium's reset leaves them (no warm start,
        contact and actuator forces zero); body poses only where the task's reset obs reads them."""
        state = jnp.broadcast_to(self._template, (qpos.shape[0],) + self._template.shape)
        state = self._write(self._write(state, mujoco.mjtState.mjSTATE_QPOS, qpos),
                            mujoco.mjtState.mjSTATE_QVEL, qvel)
        n = qpos.shape[0]
        zeros = lambda *s: jnp.zeros((n,) + s, jnp.float32)  # noqa: E731
        if self._kinematics_at_reset:
            shapes = self._shapes()[3:7]
            kin = jax.pure_callback(functools.partial(_host_kinematics, self._batches),
                                    tuple(jax.ShapeDtypeStruct((n,) + s.shape, s.dtype) for s in shapes),
                                    state, vmap_method="broadcast_all")
        else:
            kin = (zeros(self.nbody, 3), zeros(self.nbody, 3), zeros(self.nbody, 10), zeros(self.nbody, 6))
        return CData(state, qpos.astype(jnp.float32), qvel.astype(jnp.float32), *kin,
                     zeros(self.nbody, 6), zeros(self.nv), jnp.zeros(n, bool))

    def set_state(self, data: CData, qpos: jax.Array, qvel: jax.Array,
                  clear_warmstart: jax.Array | None = None) -> CData:
        """Every racer to the float32 qpos [N, nq], qvel [N, nv] (as float64); entries left at the
        data's own values keep their exact float64, so `set_state(d, view.qpos, view.qvel)` is d."""
        state = self._write(data.state, mujoco.mjtState.mjSTATE_QPOS, qpos, data.qpos)
        state = self._write(state, mujoco.mjtState.mjSTATE_QVEL, qvel, data.qvel)
        data = data.replace(state=state, qpos=qpos, qvel=qvel)
        return self._clear(data, clear_warmstart)

    def hold(self, data: CData, out: jax.Array, qpos: jax.Array, clear_warmstart: jax.Array) -> CData:
        """Racers where `out` [N] to qpos [N, nq] at rest; the others keep their exact state."""
        rest = jnp.zeros_like(data.qvel)
        state = self._write(data.state, mujoco.mjtState.mjSTATE_QPOS, qpos, data.qpos)
        state = self._write(state, mujoco.mjtState.mjSTATE_QVEL, rest)  # exact zeros, every entry
        held = data.replace(state=state, qpos=qpos, qvel=rest)
        data = jax.tree.map(lambda h, d: jnp.where(out.reshape(out.shape + (1,) * (d.ndim - 1)), h, d),
                            held, data)
        return self._clear(data, clear_warmstart)

    def _clear(self, data: CData, clear: jax.Array | None) -> CData:
        if clear is None:
            return data
        zero = self._write(data.state, mujoco.mjtState.mjSTATE_WARMSTART, jnp.zeros((clear.shape[0], self.nv)))
        return data.replace(state=jnp.where(clear[:, None], zero, data.state))

    def fault(self, data: CData) -> jax.Array:
        return data.fault

    def view(self, data: CData) -> RacerView:
        return RacerView(qpos=data.qpos, qvel=data.qvel, xpos=data.xpos, xipos=data.xipos,
                         cinert=data.cinert, cvel=data.cvel, cfrc_ext=data.cfrc_ext,
                         qfrc_actuator=data.qfrc_actuator)
