"""What MuJoCo's stage timers cost the `c` backend, side by side in one run.

    python benchmarks/stage_timers.py [--tasks MultiHalfCheetah MultiWalker2d] [--variant 3A-Sh-Decent]
                                      [--updates 2] [--steps 200] [--repeats 3]

MuJoCo's Python bindings install a clock callback (`mjcb_time`) that every stage of every step
reads twice to fill `MjData.timer`; a `c` env clears it (`mjx_race.c_host.stop_stage_timers`), and
`mujoco.set_mjcb_time(None)` puts it back. Per task, each program is built once and timed with the
clock and without it, in `--repeats` interleaved rounds (medians): raw `mujoco.batch` stepping
the robots of one PPO rollout step (the task's c-default model, one world per robot, from rest
under fixed controls) for `--steps` env steps, and `Trainer.run` of the sweep's cell (the cpu
budget of `--grid`, as the sweep runs it). The steps are the same either way
(`tests/test_cbackend.py`): only the clock reads differ.
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices

request_host_devices()  # before JAX's first use; XLA_FLAGS that set a count win

import time  # noqa: E402

import jax  # noqa: E402
import mujoco  # noqa: E402
from mujoco import batch as mj_batch  # noqa: E402
from tabulate import tabulate  # noqa: E402

import mjx_race  # noqa: E402
from mjx_race import c_host  # noqa: E402
from sweeps.variants import parse  # noqa: E402
from timing import SEEDS, cell_parser, interleaved_medians, update_timer  # noqa: E402

CONTROL = 0.5  # every actuator's, in its control range's units for all the tasks here


def clocked(timed, clock: bool):
    """`timed` run with MuJoCo's stage clock on (the bindings') or off (as a `c` env leaves it)."""

    def run() -> float:
        if clock:
            mujoco.set_mjcb_time(None)
        else:
            assert c_host.stop_stage_timers(), f"${c_host.TIMERS_ENV} keeps the clock on"
        try:
            return timed()
        finally:
            c_host.stop_stage_timers()

    return run


def raw_steps(task: str, robots: int, steps: int):
    """A timer: each call returns env steps/s of `mujoco.batch` stepping `robots` simulations of
    the task's c-default model from rest."""
    env = mjx_race.make(task, 1, backend="c")
    model = env.physics.mj_model
    batch = mj_batch.Batch(model, robots, mjx_race.cpu_count())

    def timed() -> float:
        batch.state[:] = 0
        batch.state[:, 1 : 1 + model.nq] = model.qpos0
        batch.ctrl[:] = CONTROL
        start = time.perf_counter()
        for _ in range(steps):
            batch.step(nstep=env.task.frame_skip)
        return robots * steps / (time.perf_counter() - start)

    timed()  # warm: MuJoCo's threads and memory
    return timed


def main():
    parser = cell_parser(__doc__)
    parser.add_argument("--steps", type=int, default=200, help="env steps of each raw-stepping run")
    args = parser.parse_args()
    rows = []
    for task in args.tasks:
        update, compile_s, cfg = update_timer(task, args.variant, args.grid, args.updates)
        robots = SEEDS * cfg.num_worlds * parse(args.variant).num_racers
        raw = raw_steps(task, robots, args.steps)
        timers = [clocked(t, clock) for t in (raw, update) for clock in (True, False)]
        raw_on, raw_off, update_on, update_off = interleaved_medians(timers, args.repeats)
        rows.append(
            [task, robots, f"{raw_on:,.0f}", f"{raw_off:,.0f}", f"{raw_off / raw_on:.2f}"]
            + [f"{update_on:.2f}", f"{update_off:.2f}", f"{update_on / update_off:.2f}", f"{compile_s:.0f}"]
        )
        print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    print(
        f"\n{args.variant}, {SEEDS} seeds, the {args.grid} grid's cpu budget, {len(jax.devices())} host devices, "
        f"{mjx_race.cpu_count()} MuJoCo threads; medians of {args.repeats} interleaved rounds\n"
    )
    headers = ["task", "robots", "raw steps/s, clock", "no clock", "ratio"]
    headers += ["s/update, clock", "no clock", "ratio", "compile s"]
    print(tabulate(rows, headers, tablefmt="github"))


if __name__ == "__main__":
    main()
