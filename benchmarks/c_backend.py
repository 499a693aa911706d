"""The `c` physics backend against raw `mujoco.batch` and MJX, measured side by side in one run.

    python benchmarks/c_backend.py physics [--tasks MultiHopper ...] [--robots 512] [--steps 200] [--mjx]
                                           [--gymnasium] [--exact]
    python benchmarks/c_backend.py train [--tasks MultiHopper MultiAnt] [--racers 1 3] [--updates 1] [--mjx]
                                         [--gymnasium] [--euler] [--devices 1 2] [--preset table|cpu]
                                         [--group-threads 1 2] [--calls ffi callback] [--sb3 UPDATES]

`physics`: env steps per second of B single-robot simulations with the `c` backend's default
options (`--gymnasium`: Gymnasium's exact ones) under random controls: raw `mujoco.batch` (state rows in, `step`), the
backend's physics step inside a jitted `lax.scan` (`CPhysics.step`, what the race calls; through
the FFI handlers, the default, and through `jax.pure_callback`), the whole
race step (physics, observation, reward, auto-reset) on the `c` backend, with `--exact` the
physics step with `exact_contact_forces` (env steps/s) where it differs, and with `--mjx` the
MJX race step at the same options.
`train`: robot samples per second of `Trainer.run` at the table grid's shape (10 seeds vmapped x 16
worlds x 256 steps, 15 epochs on the whole batch; `--preset cpu`: the cpu budget's CPU_1M, 16 x
128 steps, 32 minibatches x 10 epochs), compilation excluded, beside raw
`mujoco.batch` stepping the same robots with the `c` default's options; with `--mjx` the MJX
backend (its own default profile) too; `--gymnasium` adds the `c` backend under Gymnasium's exact
options where they are not its default, `--euler` the `c` backend under Euler where its default
is RK4, `--devices 1 2` each row on 1 and on 2 JAX host devices (`mjx`: one sharded program;
`c`: `ppo.DeviceGroups`, one program per device over half the seeds; `--group-threads 1 2`: each
such row per MuJoCo thread count of a group, default CPUs / devices; `--calls ffi callback`: each
`c` row per way of calling MuJoCo), and `--sb3 K`
Stable-Baselines3's PPO on Gymnasium's env (K updates). The rows of a task and N are compiled
first, then timed in `--repeats` interleaved rounds (medians), so that a slow spell of a shared
machine falls on all of them alike.
"""

from __future__ import annotations

import os

from mjx_race.host_devices import request_host_devices  # noqa: E402

request_host_devices()  # one per core, before JAX's first use; XLA_FLAGS that set a count win

import argparse  # noqa: E402
import contextlib  # noqa: E402
import itertools  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import batch as mj_batch  # noqa: E402
from tabulate import tabulate  # noqa: E402

import mjx_race  # noqa: E402
import ppo  # noqa: E402
from mjx_race import ffi  # noqa: E402
from timing import interleaved_medians  # noqa: E402

SEEDS = 10
RAW_TRAIN_STEPS = 100  # env steps of the train table's raw-batch reference
# the paper's full-batch update at the table shape, and the cpu budget's preset (CPU_1M)
PRESETS = {"table": ppo.PPOConfig(rollout_length=256, num_worlds=16, num_epochs=15), "cpu": ppo.config.CPU_1M}


def raw_batch(env, robots: int, steps: int):
    """A timer: each call returns env steps/s of `mujoco.batch` stepping `robots` simulations of
    env's model and options from rest under the same random controls."""
    model = env.physics.mj_model
    batch = mj_batch.Batch(model, robots, mjx_race.cpu_count())
    ctrl = _controls(model, robots, steps)

    def timed() -> float:
        batch.state[:] = 0
        batch.state[:, 1 : 1 + model.nq] = model.qpos0
        start = time.perf_counter()
        for u in ctrl:
            batch.ctrl[:] = u
            batch.step(nstep=env.task.frame_skip)
        return robots * steps / (time.perf_counter() - start)

    timed()  # warm: MuJoCo's threads and memory
    return timed


def _controls(model: mujoco.MjModel, robots: int, steps: int) -> np.ndarray:
    """[steps, robots, nu] uniform random controls, the same for raw stepping and the backend (in
    float32, the backend's dtype, so that raw stepping reads the same values)."""
    low, high = model.actuator_ctrlrange.T
    return np.random.default_rng(0).uniform(low, high, (steps, robots, model.nu)).astype(np.float32)


def _timer(fn, samples: int, *args):
    """A timer: each call returns `samples` / seconds of one run of `fn(*args)`, compiled once."""
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))

    def timed() -> float:
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        return samples / (time.perf_counter() - start)

    return timed


@contextlib.contextmanager
def c_call(call: str | None):
    """Within the block, `c` envs made call MuJoCo through `call` (`ffi`, `callback`; None: the
    default), as $MJX_RACE_C_CALL chooses."""
    before = os.environ.get(ffi.CALL_ENV)
    if call is not None:
        os.environ[ffi.CALL_ENV] = call
    try:
        yield
    finally:
        os.environ.pop(ffi.CALL_ENV, None)
        if before is not None:
            os.environ[ffi.CALL_ENV] = before


def jitted_physics(env, robots: int, steps: int, call: str, **options):
    """A timer of env steps/s of the `c` backend's physics step in a jitted scan (robots as racers),
    from rest under raw_batch's controls, calling MuJoCo through `call`."""
    with c_call(call):
        physics = mjx_race.make(env.task_name, robots, backend="c", **options).physics
    assert physics.call == call
    qpos = jnp.broadcast_to(jnp.asarray(physics.mj_model.qpos0, jnp.float32), (robots, physics.nq))
    data = physics.init(qpos, jnp.zeros((robots, physics.nv)))
    ctrl = jnp.asarray(_controls(physics.mj_model, robots, steps), jnp.float32)
    run = lambda d, u: jax.lax.scan(lambda d, a: (physics.step(d, a), None), d, u)[0]  # noqa: E731
    return _timer(run, robots * steps, data, ctrl)


def race_step(task: str, robots: int, steps: int, backend: str, **options):
    """A timer of env steps/s of the whole race step, `robots` one-racer worlds vmapped."""
    env = mjx_race.make(task, 1, backend=backend, **options)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), robots))
    keys = jax.random.split(jax.random.PRNGKey(1), steps)

    def body(s, k):
        a = jax.random.uniform(k, (robots, 1, env.action_size), minval=env.action_low, maxval=env.action_high)
        return jax.vmap(env.step)(s, a), None

    return _timer(lambda s, k: jax.lax.scan(body, s, k)[0], robots * steps, states, keys)


def _exact_differs(task: str, options: dict) -> bool:
    """Whether `exact_contact_forces` steps the task otherwise (RK4 and cfrc_ext read)."""
    return mjx_race.make(task, 1, backend="c", exact_contact_forces=True, **options).physics.exact


PHYSICS_HEADERS = [
    "task",
    "B",
    "raw mujoco.batch",
    "c backend in jit (FFI)",
    "jit / raw",
    "jit / raw via pure_callback",
    "c race step",
    "race / raw",
    "exact contact forces, FFI",
    "exact contact forces, pure_callback",
    "MJX race step, same options",
]
TRAIN_HEADERS = [
    "task",
    "N",
    "backend",
    "JAX devices",
    "MuJoCo threads per device",
    "training robot samples/s",
    "raw mujoco.batch, same robots",
    "train / raw",
    "compile s",
]


def physics_table(args) -> None:
    rows = []
    for task in args.tasks:
        options = mjx_race.gymnasium_options(task) if args.gymnasium else {}
        env = mjx_race.make(task, 1, backend="c", **options)
        b = args.robots if task in ("MultiHopper", "MultiWalker2d") else args.robots // 2
        timers = [
            raw_batch(env, b, args.steps),
            jitted_physics(env, b, args.steps, "ffi", **options),
            jitted_physics(env, b, args.steps, "callback", **options),
            race_step(task, b, args.steps, "c", **options),
        ]
        same = {f: getattr(env.task.physics, f) for f in ("integrator", "solver", "iterations", "ls_iterations")}
        exact = args.exact and _exact_differs(task, options)
        if exact:
            timers += [
                jitted_physics(env, b, args.steps, call, exact_contact_forces=True, **options) for call in ("ffi", "callback")
            ]
        if args.mjx:
            timers.append(race_step(task, b, max(5, args.steps // 20), "mjx", **same))
        raw, jitted, callback, race, *rest = interleaved_medians(timers, args.repeats)
        exact_rates, mjx = (rest[:2], rest[2:]) if exact else ([], rest)
        rows.append(
            [
                task,
                b,
                f"{raw:,.0f}",
                f"{jitted:,.0f}",
                f"{jitted / raw:.2f}",
                f"{callback / raw:.2f}",
                f"{race:,.0f}",
                f"{race / raw:.2f}",
                *([f"{r:,.0f}" for r in exact_rates] if exact else ["-", "-"]),
                f"{mjx[0]:,.0f}" if mjx else "-",
            ]
        )
        print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    print(
        f"\nenv steps/s (medians of {args.repeats} interleaved rounds), 1 JAX device, {mjx_race.cpu_count()} "
        f"MuJoCo threads, {'Gymnasium' if args.gymnasium else 'the c default'}'s physics options\n"
    )
    print(tabulate(rows, PHYSICS_HEADERS, tablefmt="github"))


def train_timer(
    task: str,
    racers: int,
    updates: int,
    backend: str,
    devices: int,
    preset: str,
    group_threads: int | None = None,
    call: str | None = None,
    **physics,
):
    """(timer, compile s): each call of the timer returns robot samples/s of `updates` updates of
    `preset` x 10 seeds on `backend` (with `physics` overrides) from the same start, over the
    first `devices` JAX devices as the sweep runs them (`ppo.seed_programs`: on `mjx` one sharded
    program; on `c` one program per device over its share of the seeds, each group's physics on
    `group_threads` MuJoCo threads, default CPUs / devices; `call`: how `c` calls MuJoCo)."""
    if len(jax.devices()) < devices or SEEDS % devices:
        raise SystemExit(
            f"--devices {devices}: needs that many JAX devices (have {len(jax.devices())}) and to divide the {SEEDS} seeds"
        )
    cfg = PRESETS[preset]
    cfg = cfg.replace(total_env_steps=cfg.env_steps_per_update * updates)
    with c_call(call):
        env = mjx_race.make(task, racers, backend=backend, **physics)
        programs = ppo.seed_programs(ppo.make_train(env, cfg), SEEDS, tuple(jax.devices()[:devices]))
    if group_threads is not None:
        programs.physics_threads = group_threads
    state = programs.init(ppo.seed_keys(0, SEEDS), 0)
    start = time.perf_counter()
    programs.prepare(updates)
    compile_s = time.perf_counter() - start
    samples = SEEDS * cfg.env_steps_per_update * updates * racers

    def timed() -> float:
        start = time.perf_counter()
        jax.block_until_ready(programs.run(state, updates))
        return samples / (time.perf_counter() - start)

    return timed, compile_s


def sb3_rate(task: str, updates: int) -> float:
    """Env steps/s of Stable-Baselines3's PPO (its MuJoCo defaults: one env, 2048 steps per update,
    minibatches of 64, 10 epochs, torch on the CPU) learning Gymnasium's own v5 env of `task`."""
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    model = PPO("MlpPolicy", gymnasium.make(mjx_race.tasks.TASKS[task].name), device="cpu", seed=0)
    model.set_logger(Logger(None, []))  # SB3's default logger makes a folder under /tmp per run
    model.learn(total_timesteps=model.n_steps)  # warm-up: the first update allocates
    start = time.perf_counter()
    model.learn(total_timesteps=model.n_steps * updates, reset_num_timesteps=False)
    return model.n_steps * updates / (time.perf_counter() - start)


def _backends(args, task: str) -> list[tuple[str, str, dict]]:
    """(label, backend, physics overrides) of each training row."""
    task_config = mjx_race.tasks.TASKS[task]
    c = task_config.c_physics
    rows: list[tuple[str, str, dict]] = [(f"c (default, {c.integrator})", "c", {})]
    if args.gymnasium and task_config.gymnasium_physics != c:
        rows.append(("c (Gymnasium's)", "c", mjx_race.gymnasium_options(task)))
    if args.euler and c.integrator != "euler":
        rows.append(("c (Euler)", "c", {"integrator": "euler"}))
    return rows + ([("mjx", "mjx", {})] if args.mjx else [])


def _group_threads(args, backend: str, devices: int) -> list:
    """The MuJoCo thread counts per device group of a row: --group-threads on `c` with several
    devices (DeviceGroups), else the default (None)."""
    return (args.group_threads or [None]) if backend == "c" and devices > 1 else [None]


def train_table(args) -> None:
    rows = []
    for task in args.tasks:
        env = mjx_race.make(task, 1, backend="c")
        for racers in args.racers:
            robots = SEEDS * PRESETS[args.preset].num_worlds * racers
            labels: list[tuple[str, int, int | str, float]] = []  # (label, devices, threads, compile s) of each row
            timers = [raw_batch(env, robots, RAW_TRAIN_STEPS)]  # the raw batch's, then each row's
            for (label, backend, physics), devices in itertools.product(_backends(args, task), args.devices):
                for threads, call in itertools.product(
                    _group_threads(args, backend, devices), args.calls if backend == "c" else [None]
                ):
                    timed, compile_s = train_timer(
                        task, racers, args.updates, backend, devices, args.preset, threads, call, **physics
                    )
                    labels.append((label + (f", {call}" if call else ""), devices, threads or "-", compile_s))
                    timers.append(timed)
            raw, *rates = interleaved_medians(timers, args.repeats)
            for (label, devices, threads, compile_s), rate in zip(labels, rates):
                rows.append(
                    [
                        task,
                        racers,
                        label,
                        devices,
                        threads,
                        f"{rate:,.0f}",
                        f"{raw:,.0f}",
                        f"{rate / raw:.2f}",
                        f"{compile_s:.1f}",
                    ]
                )
                print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
        if args.sb3:
            rate = sb3_rate(task, args.sb3)
            rows.append([task, 1, "SB3 PPO (torch, Gymnasium's env)", "-", "-", f"{rate:,.0f}", "-", "-", "-"])
            print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    cfg = PRESETS[args.preset]
    print(
        f"\n{SEEDS} seeds x {cfg.num_worlds} worlds x {cfg.rollout_length} steps, {cfg.num_minibatches} "
        f"minibatches x {cfg.num_epochs} epochs ({args.preset}); medians of {args.repeats} interleaved "
        f"rounds; raw batch: the c default's options, {mjx_race.cpu_count()} threads\n"
    )
    print(tabulate(rows, TRAIN_HEADERS, tablefmt="github"))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("physics", "train"))
    parser.add_argument("--tasks", nargs="+", default=None)
    parser.add_argument("--robots", type=int, default=512, help="physics: B (Ant and Humanoid: B / 2)")
    parser.add_argument("--steps", type=int, default=200, help="physics: env steps of each timed run")
    parser.add_argument("--racers", type=int, nargs="+", default=[3], help="train: N of each row (e.g. 1 3)")
    parser.add_argument(
        "--gymnasium",
        action="store_true",
        help="physics: Gymnasium's exact options; train: add a c row under them where they differ from the c default",
    )
    parser.add_argument("--devices", type=int, nargs="+", default=[1], help="train: JAX host devices of each row (e.g. 1 2)")
    parser.add_argument(
        "--group-threads",
        type=int,
        nargs="+",
        default=None,
        help="train: with --devices > 1 on c, each row once per MuJoCo thread count per device (default: CPUs / devices)",
    )
    parser.add_argument(
        "--calls",
        nargs="+",
        choices=("ffi", "callback"),
        default=["ffi"],
        help="train: each c row per way of calling MuJoCo (the FFI handlers, the default; jax.pure_callback)",
    )
    parser.add_argument(
        "--sb3",
        type=int,
        default=0,
        metavar="UPDATES",
        help="train: add Stable-Baselines3 PPO's rate over this many of its updates",
    )
    return _train_arguments(parser)


def _train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of the `train` table, and those both tables read (timing rounds, --mjx, --exact)."""
    parser.add_argument("--updates", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds (each row once a round)")
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="table",
        help="train: the paper's full-batch update at the table shape, or the cpu preset",
    )
    parser.add_argument(
        "--mjx", action="store_true", help="physics: add the MJX column; train: an MJX row (minutes of compiling)"
    )
    parser.add_argument(
        "--exact",
        action="store_true",
        help="physics: add the exact-contact-forces step (RK4 tasks that read cfrc_ext), through FFI and through pure_callback",
    )
    parser.add_argument("--euler", action="store_true", help="train: add a c row with Euler where the c default is RK4 (Ant)")
    return parser


def main():
    args = _parser().parse_args()
    if args.what == "physics":
        args.tasks = args.tasks or ["MultiHopper", "MultiWalker2d", "MultiAnt", "MultiHumanoid"]
        physics_table(args)
    else:
        args.tasks = args.tasks or ["MultiHopper", "MultiAnt"]
        train_table(args)


if __name__ == "__main__":
    main()
