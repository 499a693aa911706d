"""The `c` physics step as an XLA FFI call into MuJoCo's C batch API, beside the backend's
`pure_callback` step and raw `mujoco.batch`, in one run (a prototype: README, "C backend").

    python benchmarks/ffi_step.py [--tasks MultiHopper MultiWalker2d] [--robots 512] [--steps 100]
                                  [--repeats 9]

Builds `ffi_step/mjb_step.cc` with g++ against jaxlib's FFI headers and the wheel's libmujoco
into a temporary folder, checks that its final states after `--steps` steps from rest under
random controls equal raw stepping's bit for bit, and prints jit / raw for both ways (medians of
paired rounds: raw, FFI, callback, raw).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import batch as mj_batch
from tabulate import tabulate

import mjx_race

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "ffi_step", "mjb_step.cc")
TARGET = "mjx_race_mjb_step"


def build(folder: str) -> None:
    """Compiles SOURCE into folder and registers its handler as TARGET on the CPU."""
    wheel = os.path.dirname(mujoco.__file__)
    library = os.path.join(folder, "libmjb_step.so")
    subprocess.run(["g++", "-O2", "-shared", "-fPIC", "-std=c++17", f"-I{jax.ffi.include_dir()}",
                    f"-I{os.path.join(wheel, 'include')}", SOURCE, f"-L{wheel}",
                    f"-l:libmujoco.so.{mujoco.__version__}", f"-Wl,-rpath,{wheel}", "-o", library],
                   check=True, capture_output=True)
    handler = ctypes.cdll.LoadLibrary(library).MjbStep
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handler), platform="cpu")


def measure(task: str, robots: int, steps: int, repeats: int) -> tuple[bool, float, float]:
    """(FFI final states == raw's, FFI jit / raw, callback jit / raw)."""
    physics = mjx_race.make(task, robots, backend="c").physics
    model, frame_skip = physics.mj_model, physics.task.frame_skip
    ctrl = np.random.default_rng(0).uniform(*model.actuator_ctrlrange.T, (steps, robots, model.nu))
    controls = jnp.asarray(ctrl, jnp.float32)
    qpos = jnp.broadcast_to(jnp.asarray(model.qpos0, jnp.float32), (robots, physics.nq))
    start = physics.init(qpos, jnp.zeros((robots, physics.nv)))
    raw_batch = mj_batch.Batch(model, robots, mjx_race.cpu_count())

    def raw() -> float:
        raw_batch.state[:] = np.asarray(start.state).view(np.float64)
        begin = time.perf_counter()
        for u in np.asarray(controls):
            raw_batch.ctrl[:] = u
            raw_batch.step(nstep=frame_skip)
        return time.perf_counter() - begin

    shapes = (jax.ShapeDtypeStruct((2 * physics.nstate,), jnp.uint32),
              jax.ShapeDtypeStruct((physics.nq + physics.nv,), jnp.float32), jax.ShapeDtypeStruct((), jnp.bool_))
    call = jax.ffi.ffi_call(TARGET, shapes, vmap_method="broadcast_all")
    attrs = dict(model=np.int64(model._address), frame_skip=np.int64(frame_skip),
                 threads=np.int64(mjx_race.cpu_count()))
    ffi = jax.jit(lambda s, u: jax.lax.scan(lambda s, a: (jax.vmap(lambda x, y: call(x, y, **attrs))(s, a)[0],
                                                          None), s, u)[0])
    callback = jax.jit(lambda d, u: jax.lax.scan(lambda d, a: (physics.step(d, a), None), d, u)[0])
    final = np.asarray(jax.block_until_ready(ffi(start.state, controls))).view(np.float64)
    raw()
    same = bool(np.array_equal(final, raw_batch.state))
    jax.block_until_ready(callback(start, controls))
    ratios = []
    for _ in range(repeats):
        before = raw()
        begin = time.perf_counter()
        jax.block_until_ready(ffi(start.state, controls))
        mid = time.perf_counter()
        jax.block_until_ready(callback(start, controls))
        end = time.perf_counter()
        base = (before + raw()) / 2
        ratios.append((base / (mid - begin), base / (end - mid)))
    ffi_ratio, callback_ratio = np.median(np.array(ratios), axis=0)
    return same, float(ffi_ratio), float(callback_ratio)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["MultiHopper", "MultiWalker2d"])
    parser.add_argument("--robots", type=int, default=512)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        build(folder)
        rows = []
        for task in args.tasks:
            same, ffi_ratio, callback_ratio = measure(task, args.robots, args.steps, args.repeats)
            rows.append([task, args.robots, same, f"{ffi_ratio:.3f}", f"{callback_ratio:.3f}"])
            print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    print(f"\njit / raw mujoco.batch, medians of {args.repeats} paired rounds of {args.steps} steps, the c "
          f"default's options, {mjx_race.cpu_count()} MuJoCo threads\n")
    print(tabulate(rows, ["task", "B", "FFI final states == raw", "FFI step in jit / raw",
                          "pure_callback step in jit / raw"], tablefmt="github"))


if __name__ == "__main__":
    main()
