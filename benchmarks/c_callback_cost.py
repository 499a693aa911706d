"""Where a `c` physics step's time goes inside jit through `jax.pure_callback` (the fallback where
the FFI handlers cannot be built), beside raw `mujoco.batch` in the same run.

    python benchmarks/c_callback_cost.py [--tasks MultiHopper MultiWalker2d] [--robots 512]
                                         [--steps 100] [--repeats 9] [--spin]

For each task: B simulations from rest under the same random controls (the same trajectories),
stepped `--steps` times by raw `mujoco.batch` (controls in, `step`) and by the backend's physics
step in a jitted `lax.scan`. The jitted run's wall time is split by timers wrapped around the
host function (`c_host.host_step`) and around `Batch.step` inside it: outside the host
function (XLA, the callback's way into Python and back), in it around the step (state rows in
and out, faults, packing), and the step itself. Medians of `--repeats` rounds, ms per step.
`--spin` instead: the CPUs a batch's threads keep busy while the caller sleeps right after a
step (process CPU time / wall time of the sleep), for 1 thread and for one per CPU.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import batch as mj_batch
from tabulate import tabulate

import mjx_race
from mjx_race import c_host, ffi

SPENT = {"host": 0.0, "step": 0.0}  # seconds in the host function and in Batch.step, this round


class _TimedBatch(mj_batch.Batch):
    def step(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return super().step(*args, **kwargs)
        finally:
            SPENT["step"] += time.perf_counter() - start


def _timed_host_step(*args):
    start = time.perf_counter()
    try:
        return _HOST_STEP(*args)
    finally:
        SPENT["host"] += time.perf_counter() - start


_HOST_STEP = c_host.host_step


def _instrument() -> None:
    """Timers around the backend's host function and its batch's step (its own module's names)."""
    c_host.host_step = _timed_host_step
    c_host.mj_batch = type("TimedBatchModule", (), {"Batch": _TimedBatch, "SimulationError": mj_batch.SimulationError})


def measure(task: str, robots: int, steps: int, repeats: int) -> list[float]:
    """[raw, jit wall, outside the host fn, in it around the step, the step] in ms per step."""
    physics = mjx_race.make(task, robots, backend="c").physics
    model, frame_skip = physics.mj_model, physics.task.frame_skip
    low, high = model.actuator_ctrlrange.T
    ctrl = np.random.default_rng(0).uniform(low, high, (steps, robots, model.nu))
    ctrl = ctrl.astype(np.float32)
    qpos = jnp.broadcast_to(jnp.asarray(model.qpos0, jnp.float32), (robots, physics.nq))
    start_data = physics.init(qpos, jnp.zeros((robots, physics.nv)))
    rows = np.asarray(start_data.state).view(np.float64)
    raw_batch = mj_batch.Batch(model, robots, mjx_race.cpu_count())

    def raw() -> float:
        raw_batch.state[:] = rows
        start = time.perf_counter()
        for u in ctrl:
            raw_batch.ctrl[:] = u
            raw_batch.step(nstep=frame_skip)
        return time.perf_counter() - start

    run = jax.jit(lambda d, u: jax.lax.scan(lambda d, a: (physics.step(d, a), None), d, u)[0])
    controls = jnp.asarray(ctrl)
    jax.block_until_ready(run(start_data, controls))
    raw()
    rounds = []
    for _ in range(repeats):
        before = raw()
        SPENT.update(host=0.0, step=0.0)
        start = time.perf_counter()
        jax.block_until_ready(run(start_data, controls))
        wall = time.perf_counter() - start
        host, step = SPENT["host"], SPENT["step"]
        rounds.append([(before + raw()) / 2, wall, wall - host, host - step, step])
    return list(np.median(np.array(rounds), axis=0) * 1e3 / steps)


SLEEPS_MS = (1, 5, 20)


def spin(task: str, robots: int, repeats: int) -> None:
    """Prints CPUs busy during a sleep of each SLEEPS_MS right after a step, per thread count."""
    model = mjx_race.make(task, 1, backend="c").physics.mj_model

    def cpu_seconds() -> float:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime

    rows = []
    for nthread in sorted({1, mjx_race.cpu_count()}):
        batch = mj_batch.Batch(model, robots, nthread)
        busy = []
        for ms in SLEEPS_MS:
            spent = 0.0
            for _ in range(repeats):
                batch.step(nstep=4)
                start = cpu_seconds()
                time.sleep(ms / 1e3)
                spent += cpu_seconds() - start
            busy.append(f"{spent / repeats / (ms / 1e3):.2f}")
        rows.append([task, robots, nthread, *busy])
    headers = ["task", "B", "MuJoCo threads", *(f"CPUs busy in the {ms} ms after a step" for ms in SLEEPS_MS)]
    print(tabulate(rows, headers, tablefmt="github"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["MultiHopper", "MultiWalker2d"])
    parser.add_argument("--robots", type=int, default=512)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--spin", action="store_true", help="the batch threads' spinning after a step")
    args = parser.parse_args()
    os.environ[ffi.CALL_ENV] = "callback"  # the pure_callback path's costs are what this splits
    if args.spin:
        spin(args.tasks[0], args.robots, 4 * args.repeats)
        return
    _instrument()
    rows = []
    for task in args.tasks:
        raw, wall, outside, around, step = measure(task, args.robots, args.steps, args.repeats)
        rows.append(
            [
                task,
                args.robots,
                f"{raw:.2f}",
                f"{wall:.2f}",
                f"{outside:.2f}",
                f"{around:.2f}",
                f"{step:.2f}",
                f"{raw / wall:.2f}",
            ]
        )
        print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    headers = [
        "task",
        "B",
        "raw mujoco.batch",
        "c backend in jit",
        "outside the host fn",
        "host fn around the step",
        "Batch.step in the host fn",
        "jit / raw",
    ]
    print(
        f"\nms per step, medians of {args.repeats} rounds of {args.steps} steps, the c default's options, "
        f"{mjx_race.cpu_count()} MuJoCo threads, {os.environ.get('JAX_PLATFORMS') or 'default'} JAX platform\n"
    )
    print(tabulate(rows, headers, tablefmt="github"))


if __name__ == "__main__":
    main()
