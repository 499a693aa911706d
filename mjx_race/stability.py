"""Is a task's physics profile stable? Many worlds of one robot under extreme controls, no resets.

`check(task, backend, law, worlds, steps)` steps `worlds` single-robot worlds from Gymnasium-like
reset states for `steps` environment steps under `bang` controls (each control at one end of its
range, redrawn every step: what a wide Gaussian or a Beta near its bounds gives) or `uniform`
ones, with no health check and no reset (a fallen walker keeps flailing: the harshest case), and
reports the worlds that went non-finite or were reset by MuJoCo's instability check, and the
largest |qvel| seen. Backends: `mjx` (the profile as the race steps it, float32) and `c` (MuJoCo's
C engine, float64, `mujoco.rollout` on all threads, same model and options).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from mjx_race import physics as physics_lib
from mjx_race.tasks import TaskConfig

Law = Literal["bang", "uniform"]
LAWS: tuple[Law, ...] = ("bang", "uniform")
BACKENDS = ("mjx", "c")
C_CHUNK = 100  # environment steps per `mujoco.rollout` call (bounds the state buffer's memory)


@dataclasses.dataclass(frozen=True)
class Stability:
    """The outcome of one check."""

    diverged: int
    """Worlds that went non-finite (MJX) or that MuJoCo's instability check reset (C)."""
    max_abs_qvel: float
    """Largest |qvel| over all finite states of all worlds and steps."""
    worlds: int
    steps: int


def controls(law: Law, rng: np.random.Generator, shape: tuple, low: np.ndarray, high: np.ndarray):
    """[..., nu] controls of `law` over the range [low, high]."""
    if law == "bang":
        return np.where(rng.random(shape) < 0.5, low, high)
    return rng.uniform(low, high, shape)


def _initial(task: TaskConfig, model: mujoco.MjModel, worlds: int, rng: np.random.Generator):
    """[W, nq], [W, nv]: Gymnasium-like reset states (uniform noise on qpos0, on qvel zero)."""
    scale = task.reset_noise_scale
    qpos = model.qpos0 + rng.uniform(-scale, scale, (worlds, model.nq))
    return qpos, rng.uniform(-scale, scale, (worlds, model.nv))


def check_c(task: TaskConfig, law: Law, worlds: int, steps: int, seed: int = 0) -> Stability:
    """The check in C MuJoCo (float64) with the task's model and physics profile."""
    model = physics_lib.single_model(task)
    rng = np.random.default_rng(seed)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS  # [time, qpos, qvel, act, ...]
    state = np.zeros((worlds, mujoco.mj_stateSize(model, spec)))
    qpos, qvel = _initial(task, model, worlds, rng)
    state[:, 1 : 1 + model.nq], state[:, 1 + model.nq : 1 + model.nq + model.nv] = qpos, qvel
    low, high = model.actuator_ctrlrange.T
    nthread = os.cpu_count() or 1
    data = [mujoco.MjData(model) for _ in range(nthread)]
    diverged, max_qvel = np.zeros(worlds, bool), 0.0
    with rollout.Rollout(nthread=nthread) as pool:
        for _ in range(0, steps, C_CHUNK):
            u = controls(law, rng, (worlds, C_CHUNK, model.nu), low, high)
            out, _ = pool.rollout(model, data, state, np.repeat(u, task.frame_skip, axis=1))
            time = np.concatenate([state[:, None, 0], out[..., 0]], axis=1)
            # MuJoCo resets a simulation whose qpos, qvel or qacc blows up: time runs back
            diverged |= np.any(np.diff(time, axis=1) <= 0, axis=1) | ~np.all(np.isfinite(out), (1, 2))
            vel = np.abs(out[..., 1 + model.nq : 1 + model.nq + model.nv])
            max_qvel = max(max_qvel, float(np.max(vel, where=np.isfinite(vel), initial=0.0)))
            state = out[:, -1]
    return Stability(int(diverged.sum()), max_qvel, worlds, steps)


def check_mjx(task: TaskConfig, law: Law, worlds: int, steps: int, seed: int = 0) -> Stability:
    """The check in MJX: the worlds are the racers of one `vmap` layout (independent copies)."""
    physics = physics_lib.VmapPhysics(task, worlds, needs_cfrc=False)
    model = physics.mj_model
    rng = np.random.default_rng(seed)
    qpos, qvel = _initial(task, model, worlds, rng)
    low, high = model.actuator_ctrlrange.T
    ctrl = controls(law, rng, (steps, worlds, model.nu), low, high).astype(np.float32)

    def body(carry, u):
        data, bad, top = carry
        data = physics.step(data, u)
        finite = jnp.all(jnp.isfinite(data.qpos), -1) & jnp.all(jnp.isfinite(data.qvel), -1)
        vel = jnp.where(jnp.isfinite(data.qvel), jnp.abs(data.qvel), 0.0)
        return (data, bad | ~finite, jnp.maximum(top, vel.max())), None

    @jax.jit
    def run(qpos, qvel, ctrl):
        start = (physics.init(qpos, qvel), jnp.zeros(worlds, bool), jnp.float32(0))
        return jax.lax.scan(body, start, ctrl)[0][1:]

    bad, top = run(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32), ctrl)
    return Stability(int(np.sum(bad)), float(top), worlds, steps)


def check(task: TaskConfig, backend: str, law: Law, worlds: int = 256, steps: int = 1000, seed: int = 0) -> Stability:
    """`check_mjx` or `check_c` by `backend` (one of BACKENDS)."""
    checks = {"mjx": check_mjx, "c": check_c}
    if backend not in checks:
        raise ValueError(f"unknown backend {backend!r}; allowed: {list(BACKENDS)}")
    if law not in LAWS:
        raise ValueError(f"unknown control law {law!r}; allowed: {list(LAWS)}")
    return checks[backend](task, law, worlds, steps, seed)
