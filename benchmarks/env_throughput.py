"""Robot-steps per second of every race task, MJX (both layouts) next to C MuJoCo on the same model.

    python benchmarks/env_throughput.py [--tasks MultiHopper ...] [--racers 1 3 5] [--worlds 256]

MJX runs `--worlds` race worlds (full `env.step`: physics, observation, reward, auto-reset) on all
host devices, the world axis sharded with `jax.sharding`; C MuJoCo runs `mujoco.rollout` on all
threads over the same MjModel (the single robot for `vmap`, the N-robot scene for `shared`) with
random controls. A robot-step is one environment step (frame_skip physics steps) of one robot.
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices  # noqa: E402

request_host_devices()  # before JAX's first use; XLA_FLAGS that set a count win

import argparse  # noqa: E402
import functools  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402
from mujoco import rollout  # noqa: E402
from tabulate import tabulate  # noqa: E402

import mjx_race  # noqa: E402
from mjx_race.env import SHARED_MIN_ITERATIONS  # noqa: E402


def mjx_rate(env, worlds: int, steps: int) -> tuple[float, float]:
    """(robot-steps per second, compile seconds) of `worlds` vmapped worlds over all devices."""
    mesh = Mesh(np.array(jax.devices()), ("worlds",))
    sharding = NamedSharding(mesh, PartitionSpec("worlds"))

    def body(state, key):
        shape = (worlds, env.num_racers, env.action_size)
        action = jax.random.uniform(key, shape, minval=env.action_low, maxval=env.action_high)
        return jax.vmap(env.step)(state, action), None

    @functools.partial(jax.jit, out_shardings=sharding)
    def run(state, key):
        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    state = jax.device_put(jax.jit(jax.vmap(env.reset))(keys), sharding)  # every leaf is [W, ...]
    start = time.perf_counter()
    compiled = run.lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - start
    state = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2)))  # warm up
    start = time.perf_counter()
    jax.block_until_ready(compiled(state, jax.random.PRNGKey(3)))
    return worlds * steps * env.num_racers / (time.perf_counter() - start), compile_s


def c_rate(model: mujoco.MjModel, robots: int, frame_skip: int, batch: int, steps: int) -> float:
    """Robot-steps per second of C MuJoCo rolling out `batch` copies of `model` on all threads."""
    nthread = mjx_race.cpu_count()
    data = [mujoco.MjData(model) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros((batch, mujoco.mj_stateSize(model, spec)))
    mujoco.mj_getState(model, data[0], state0[0], spec)
    state0[:] = state0[0]
    lo, hi = model.actuator_ctrlrange.T
    control = np.random.default_rng(0).uniform(lo, hi, (batch, steps * frame_skip, model.nu))
    with rollout.Rollout(nthread=nthread) as pool:
        pool.rollout(model, data, state0, control[:, :10])
        start = time.perf_counter()
        pool.rollout(model, data, state0, control)
        seconds = time.perf_counter() - start
    return batch * steps * robots / seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tasks", nargs="+", default=list(mjx_race.TASKS))
    parser.add_argument("--racers", nargs="+", type=int, default=[1, 3, 5])
    parser.add_argument("--layouts", nargs="+", default=list(mjx_race.LAYOUTS))
    parser.add_argument("--worlds", type=int, default=256, help="MJX worlds (a multiple of devices)")
    parser.add_argument("--steps", type=int, default=100, help="environment steps per timing")
    args = parser.parse_args()
    rows = []
    for task in args.tasks:
        for n in args.racers:
            for layout in args.layouts:
                # `shared` needs a converged solver (mjx_race.make says why)
                converged = dict(iterations=SHARED_MIN_ITERATIONS, ls_iterations=SHARED_MIN_ITERATIONS)
                options: dict[str, Any] = converged if layout == "shared" else {}
                env = mjx_race.make(task, n, layout=layout, backend="mjx", **options)
                rate, compile_s = mjx_rate(env, args.worlds, args.steps)
                robots = 1 if layout == "vmap" else n
                c = c_rate(env.physics.mj_model, robots, env.task.frame_skip, args.worlds * n // robots, args.steps)
                rows.append([task, n, layout, f"{rate:,.0f}", f"{c:,.0f}", f"{rate / c:.2f}", f"{compile_s:.1f}"])
                print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    headers = ["task", "N", "layout", "MJX robot-steps/s", "C MuJoCo robot-steps/s", "MJX / C", "compile s"]
    print(
        f"\n{len(jax.devices())} host devices, {mjx_race.cpu_count()} threads for C MuJoCo, "
        f"{args.worlds} worlds x {args.steps} steps\n"
    )
    print(tabulate(rows, headers, tablefmt="github"))


if __name__ == "__main__":
    main()
