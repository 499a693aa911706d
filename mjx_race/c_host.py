"""The `c` backend's host side: MuJoCo's batch API stepped in numpy, for `jax.pure_callback`.

`mjx_race.cphysics` (the JAX side) calls `host_step` and `host_kinematics` where the FFI handlers
(`mjx_race.ffi`) cannot be built; both ways share what is here: the integration state's layout
(STATE_SPEC, `state_offsets`), the derived fields in the handlers' bit order (DERIVED), and how
many MuJoCo threads a call gets (`cpu_count`, `threads`). Apart from the JAX side because this is
plain numpy over MuJoCo objects, run outside any trace: its steppers are pooled per thread count
and reused across calls, and `benchmarks/c_callback_cost.py` times it by replacing `host_step`
and `mj_batch` here.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import os
import pathlib
import threading

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from mjx_race import ffi
from mjx_race.fenv import default_float_mode

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
WARNING_COUNT = 1  # mjWarningStat's second entry: how many times the warning fired
# the derived fields a host stepper can copy out, in the FFI handlers' order (bit k of their mask)
DERIVED = ("xpos", "xipos", "cinert", "cvel", "cfrc_ext", "qfrc_actuator")


def state_offsets(model: mujoco.MjModel) -> dict:
    """{component: offset} in an integration-state row of qpos, qvel and the warm start (the row
    holds the components of STATE_SPEC in the order of their bits)."""
    return {
        c: mujoco.mj_stateSize(model, int(STATE_SPEC) & (int(c) - 1))
        for c in (mujoco.mjtState.mjSTATE_QPOS, mujoco.mjtState.mjSTATE_QVEL, mujoco.mjtState.mjSTATE_WARMSTART)
    }


CPUS_ENV = "MJX_RACE_CPUS"  # a cap on cpu_count: a scheduler's share of a node (a Ray task's CPUs)


TIMERS_ENV = "MJX_RACE_MUJOCO_TIMERS"  # "1": leave MuJoCo's stage timers (MjData.timer) running


def stop_stage_timers() -> bool:
    """Clears MuJoCo's clock callback (`mjcb_time`, one per process) unless $MJX_RACE_MUJOCO_TIMERS
    is 1; returns whether it is clear. The Python bindings install a clock, so every stage of every
    step reads it twice to fill `MjData.timer`, which the c backend never reads; no physics quantity
    reads the clock, so the steps are the same. `mujoco.set_mjcb_time(None)` puts the bindings'
    clock back (a profile of MuJoCo's stages)."""
    if os.environ.get(TIMERS_ENV) == "1":
        return False
    libraries = sorted(pathlib.Path(mujoco.__file__).parent.glob("libmujoco*"))
    if not libraries:  # a wheel laid out otherwise: the timers stay on
        return False
    ctypes.c_void_p.in_dll(ctypes.CDLL(str(libraries[-1])), "mjcb_time").value = None
    return True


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


class Batches:
    """Steppers per (simulation count, thread count, kind), made on first use: a `mujoco.batch.Batch`
    and its bound derived `fields`, or with `post_constraint` a `_Loop` (see `cphysics.RNE_SITE`).
    A stepper serves one call at a time and XLA may run several callbacks at once, so a call takes
    a free one or makes one. Only the fields read are bound: a Batch copies out every bound field
    after each call, and Hopper's batch stepped 6 % slower with all six bound."""

    def __init__(self, model: mujoco.MjModel, nthread: int, post_constraint: bool, fields: tuple[str, ...] = DERIVED):
        self.model, self.nthread, self.post_constraint = model, nthread, post_constraint
        self.fields, self.offsets = fields, state_offsets(model)
        stop_stage_timers()  # for the FFI handlers' steps too: they share the wheel's libmujoco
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


def host_step(batches: Batches, frame_skip: int, state: np.ndarray, ctrl: np.ndarray):
    """The step's pure_callback host function: `_host_step_default` under the default
    floating-point environment."""
    with default_float_mode():
        return _host_step_default(batches, frame_skip, state, ctrl)


def _host_step_default(batches: Batches, frame_skip: int, state: np.ndarray, ctrl: np.ndarray):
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


def _pack(batches: Batches, rows: np.ndarray | None, derived: dict, fields: tuple[str, ...]) -> np.ndarray:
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


def _batch_step(batches: Batches, rows: np.ndarray, ctrl: np.ndarray, frame_skip: int, fields: tuple[str, ...]):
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


def host_kinematics(batches: Batches, fields: tuple[str, ...], state: np.ndarray):
    """The packed float32 fields [..., sizes] (body poses, com inertias and velocities) at the
    given states: a reset's observation."""
    lead = state.shape[:-1]
    n = int(np.prod(lead))
    with default_float_mode(), batches.use(n, loop=False) as (batch, derived):
        batch.state[:] = np.ascontiguousarray(state.reshape(n, -1)).view(np.float64)
        batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        floats = _pack(batches, None, derived, fields)
    return floats.reshape(lead + floats.shape[1:])
