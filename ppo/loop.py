"""The thin host loop: jitted chunks of updates, then evaluation, logging, checkpoints, progress.

Seeds are a leading axis S of every state leaf (`jax.vmap` over `Trainer.init`/`run`), sharded
over devices with `jax.sharding`: over seeds when S divides evenly among the devices, else over
worlds, else replicated. A host-physics env (the `c` backend) runs one program per device over
its share of the seeds instead (`DeviceGroups`). Numbers do not depend on the chunk size
(`Trainer.run(state, k)` scans the same update), so a run cut off and resumed from its latest
checkpoint ends where an uninterrupted one would.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

import mjx_race
from mjx_race import competition_index
from ppo import checkpoint
from ppo.evaluate import evaluate
from ppo.train import Trainer, TrainState

AXIS = "devices"


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """[S] keys; seed s's key does not depend on S, so 3 seeds are the first 3 of 10."""
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(seed), s))(np.arange(num_seeds))


def state_sharding(abstract: TrainState, mesh: Mesh, num_seeds: int, num_worlds: int):
    """Per-leaf NamedShardings of a seed-batched state: seeds [S, ...] split over the mesh when
    S divides evenly, else the worlds axis of the environment state [S, W, ...], else none."""
    d = mesh.size
    spec = lambda *axes: NamedSharding(mesh, PartitionSpec(*axes))  # noqa: E731
    if num_seeds % d == 0:
        return jax.tree.map(lambda _: spec(AXIS), abstract)
    if num_worlds % d == 0:
        replicated = jax.tree.map(lambda _: spec(), abstract)
        return dataclasses.replace(replicated, env_state=jax.tree.map(lambda _: spec(None, AXIS), abstract.env_state))
    return jax.tree.map(lambda _: spec(), abstract)


class SeedPrograms:
    """`trainer`'s init, run (k updates) and evaluation over S seeds, sharded over `devices`, each
    compiled ahead of time on first use; `compile_seconds` adds up the compilation done so far."""

    def __init__(self, trainer: Trainer, num_seeds: int, devices: Sequence[jax.Device]):
        self.trainer, self.num_seeds = trainer, num_seeds
        self.mesh = Mesh(np.asarray(devices), (AXIS,))
        self._init_fn = jax.vmap(trainer.init, in_axes=(0, None))
        abstract = jax.eval_shape(self._init_fn, jax.ShapeDtypeStruct((num_seeds, 2), np.uint32), 0)
        self.sharding = state_sharding(abstract, self.mesh, num_seeds, trainer.cfg.num_worlds)
        self.replicated = NamedSharding(self.mesh, PartitionSpec())  # small outputs, readable anywhere
        self.keys_spec = jax.ShapeDtypeStruct((num_seeds, 2), np.uint32, sharding=self.replicated)
        self.state_spec = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, self.sharding)
        self.compile_seconds = 0.0
        self._compiled: dict[str | tuple[str, int], jax.stages.Compiled] = {}  # a name of `jobs` -> its program

    def jobs(self, num_updates: int) -> dict:
        """{name: (jitted function, abstract arguments)} of the programs this compiles on first use:
        `init`, `("run", num_updates)`, `evaluate` and, where the run's last evaluation has more
        episodes (`cfg.final_eval_episodes`), `evaluate_final` (benchmarks/compile_time.py stages
        them)."""
        index = jax.ShapeDtypeStruct((), np.int32, sharding=self.replicated)
        run = jax.vmap(self.trainer.run, in_axes=(0, None))
        cfg = self.trainer.cfg
        evaluations = {"evaluate": cfg.eval_episodes}
        if cfg.last_eval_episodes != cfg.eval_episodes:  # else the last evaluation is any other's
            evaluations["evaluate_final"] = cfg.last_eval_episodes
        jobs = {
            "init": (jax.jit(self._init_fn, out_shardings=self.sharding), (self.keys_spec, index)),
            ("run", num_updates): (
                jax.jit(run, static_argnums=1, out_shardings=(self.sharding, self.replicated)),
                (self.state_spec, num_updates),
            ),
        }
        for name, episodes in evaluations.items():
            evaluate_all = jax.vmap(functools.partial(evaluate, self.trainer, episodes=episodes))
            jobs[name] = (jax.jit(evaluate_all, out_shardings=self.replicated), (self.state_spec, self.keys_spec))
        return jobs

    def set_compiled(self, name, program) -> None:
        """Uses `program` (compiled elsewhere from `jobs()[name]`) for `name` from now on."""
        self._compiled[name] = program

    def _program(self, name, num_updates: int = 1):
        """The compiled program `name` (a key of `jobs`), compiled on first use."""
        if name not in self._compiled:
            start = time.perf_counter()
            jitted, args = self.jobs(num_updates)[name]
            self._compiled[name] = jitted.lower(*args).compile()
            self.compile_seconds += time.perf_counter() - start
        return self._compiled[name]

    def _put(self, x):
        return jax.device_put(x, self.replicated)

    def init(self, keys: jax.Array, competition: int) -> TrainState:
        """[S] fresh states; `competition` indexes `mjx_race.COMPETITION_MODES` (data, not shape)."""
        return self._program("init")(self._put(keys), self._put(np.int32(competition)))

    def prepare(self, num_updates: int):
        """The compiled program of `num_updates` updates (compiled now unless done already)."""
        return self._program(("run", num_updates), num_updates)

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, dict]:
        """(state, metrics [S, num_updates]) after `num_updates` more updates."""
        return self.prepare(num_updates)(state)  # a compiled program takes no static argument

    def evaluate(self, state: TrainState, keys: jax.Array, final: bool = False) -> dict:
        """{eval_return, eval_length, eval_distance: [S]} (`ppo.evaluate` of each seed); `final`:
        the run's last evaluation, of `cfg.last_eval_episodes` episodes."""
        last = final and self.trainer.cfg.last_eval_episodes != self.trainer.cfg.eval_episodes
        return self._program("evaluate_final" if last else "evaluate")(state, self._put(keys))


class DeviceGroups:
    """S seeds of a host-physics trainer as one single-device `SeedPrograms` per device, each over
    S / K of the seeds and called from its own thread: a program with host callbacks (the `c`
    backend's fallback) runs synchronously on a CPU (its call returns when it is done), so threads
    are how K run at once, whichever way the physics is called.
    SeedPrograms' interface; states and metrics come back as host arrays [S, ...]."""

    def __init__(self, trainer: Trainer, num_seeds: int, devices: Sequence[jax.Device]):
        self.trainer, self.num_seeds = trainer, num_seeds
        self.groups = [SeedPrograms(trainer, num_seeds // len(devices), (d,)) for d in devices]
        self._pool = concurrent.futures.ThreadPoolExecutor(len(devices), thread_name_prefix="device")
        # the CPUs split among the groups' physics, which run side by side
        self.physics_threads = max(1, mjx_race.cpu_count() // len(devices))

    @property
    def compile_seconds(self) -> float:
        """Seconds spent compiling: the groups compile side by side, so the longest one's."""
        return max(g.compile_seconds for g in self.groups)

    def _each(self, call, *trees):
        """call(group, *its seeds' slices of trees) in every group at once, joined on the seed axis."""
        host, n = jax.tree.map(np.asarray, trees), self.num_seeds // len(self.groups)
        parts = [jax.tree.map(lambda x: x[i * n : (i + 1) * n], host) for i in range(len(self.groups))]
        with mjx_race.threads(self.physics_threads):  # evaluation's env too: every physics call
            outs = list(self._pool.map(lambda job: jax.block_until_ready(call(*job)), zip(self.groups, *zip(*parts))))
        return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)

    def init(self, keys: jax.Array, competition: int) -> TrainState:
        return self._each(lambda g, k: g.init(k, competition), keys)

    def prepare(self, num_updates: int) -> None:
        list(self._pool.map(lambda g: g.prepare(num_updates), self.groups))  # compiled side by side

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, dict]:
        return self._each(lambda g, s: g.run(jax.device_put(s, g.sharding), num_updates), state)

    def evaluate(self, state: TrainState, keys: jax.Array, final: bool = False) -> dict:
        return self._each(lambda g, s, k: g.evaluate(jax.device_put(s, g.sharding), k, final), state, keys)


def seed_programs(trainer: Trainer, num_seeds: int, devices: tuple | None = None):
    """One SeedPrograms (or DeviceGroups) per (trainer, S, devices) in this process: a rerun
    compiles nothing.

    An env whose physics runs on the host (the `c` backend: one FFI call, or `pure_callback`, per
    step; XLA cannot partition either) runs
    as DeviceGroups, one program per device over its share of the seeds, when the devices divide
    S, else on the first device. Sharded in one program instead, XLA gathers every callback's
    inputs onto device 0 and, at the table grid's shape, device 1's all-reduce timed out waiting
    for it (a fatal rendezvous error); under `jax.shard_map`, at the cpu preset's shape with 5
    seeds per device (2 host devices on 2 cores), both devices' first callbacks hung while reading
    their operands. DeviceGroups on 2 host devices, one MuJoCo thread each, trained the cpu
    preset 1.49x (Hopper) and 1.16x (Ant) faster than one device (benchmarks/c_backend.py train
    --devices 1 2; docs/benchmarks.md).
    """
    devices = program_devices(trainer, devices, num_seeds)
    if _host_physics(trainer) and len(devices) > 1:
        return _device_groups(trainer, num_seeds, devices)
    return _seed_programs(trainer, num_seeds, devices)


def program_devices(trainer: Trainer, devices: tuple | None, num_seeds: int) -> tuple:
    """The devices `trainer`'s programs over `num_seeds` seeds run on, of `devices` (default
    all): see `seed_programs`."""
    devices = tuple(devices or jax.devices())
    if not _host_physics(trainer):
        return devices
    if jax.process_count() > 1:  # its callbacks would gather every process's worlds onto one
        raise ValueError(
            "the c physics backend runs in one process: run a multi-host sweep with "
            "--backend mjx (or one process per host, each its own sweep)"
        )
    return devices if num_seeds % len(devices) == 0 else devices[:1]


def _host_physics(trainer: Trainer) -> bool:
    """Whether `trainer`'s env steps its physics on the host (the `c` backend's callbacks)."""
    return getattr(trainer.env, "backend", "mjx") == "c"


@functools.cache
def _seed_programs(trainer: Trainer, num_seeds: int, devices: tuple) -> SeedPrograms:
    return SeedPrograms(trainer, num_seeds, devices)


@functools.cache
def _device_groups(trainer: Trainer, num_seeds: int, devices: tuple) -> DeviceGroups:
    return DeviceGroups(trainer, num_seeds, devices)


def fit_seeds(
    trainer: Trainer,
    keys: jax.Array,
    chunk: int = 10,
    ckpt_dir: str | None = None,
    on_chunk: Callable[[dict], None] | None = None,
    progress: bool = True,
    devices: tuple | None = None,
    desc: str | None = None,
    competition: str | None = None,
    until: int | None = None,
) -> tuple[TrainState, list[dict]]:
    """Trains S = len(keys) seeds to `cfg.num_updates` (or to update `until`, the schedules still
    spanning cfg.num_updates: a run's beginning), evaluating after every chunk of updates;
    resumes from the newest checkpoint in `ckpt_dir` (if any) and saves one after every chunk.

    A chunk's record: `update` (updates done), `metrics` {name: [S, k]}, `evaluation` {name: [S]},
    `steps_per_second` (env steps of all seeds per second of running, compilation excluded) and
    `compile_seconds` (this call's so far). `on_chunk(record)` sees it before its checkpoint is
    written: what it logs is never ahead of what a resume finds. `competition` (default the env's)
    is data: one env's trainers serve every mode with the same programs. Returns (state [S], records).
    """
    cfg = trainer.cfg
    until = _last_update(cfg, until)
    programs = seed_programs(trainer, len(keys), devices)
    compiled_before = programs.compile_seconds
    competition = competition or trainer.env.competition
    state, done, eval_keys = _start(programs, keys, competition, ckpt_dir)
    meta = {"env": trainer.env.spec(competition), "seeds": len(keys)}
    records = []
    with tqdm(total=until, initial=done, unit="update", desc=desc, leave=desc is None, disable=not progress) as bar:
        while done < until:
            k = min(chunk, until - done)
            state, record = _chunk(programs, state, done, k, _fold_keys(eval_keys, done + k))
            done += k
            record["compile_seconds"] = programs.compile_seconds - compiled_before
            records.append(record)
            if on_chunk:  # before the checkpoint: a crash between them recomputes, never loses, a record
                on_chunk(record)
            if ckpt_dir:
                checkpoint.save(ckpt_dir, state, cfg, step=done, extra=meta)
            _advance(bar, k, record)
    return state, records


def _last_update(cfg, until: int | None) -> int:
    """The update a `fit_seeds` call trains to: `until`, checked, or the config's last."""
    if until is not None and not 1 <= until <= cfg.num_updates:
        raise ValueError(f"until={until}: must be in 1..{cfg.num_updates} (the config's updates)")
    return cfg.num_updates if until is None else until


# each evaluation's keys [S]: the seeds' evaluation keys folded with the update it follows
_fold_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))


def _advance(bar: tqdm, k: int, record: dict) -> None:
    bar.update(k)
    bar.set_postfix(sps=f"{record['steps_per_second']:,.0f}", eval=f"{np.mean(record['evaluation']['eval_return']):.1f}")


def _chunk(programs: SeedPrograms, state: TrainState, done: int, k: int, eval_keys: jax.Array):
    """k updates after `done`, then an evaluation: (state, the chunk's record without its
    compile time). Compilation happens before the timed run."""
    programs.prepare(k)
    start = time.perf_counter()
    state, metrics = jax.block_until_ready(programs.run(state, k))
    seconds = time.perf_counter() - start
    # the run's endpoint, after its last update (not a shorter run's `until`), may have more episodes
    evaluation = programs.evaluate(state, eval_keys, final=done + k == programs.trainer.cfg.num_updates)
    rate = programs.num_seeds * k * programs.trainer.cfg.env_steps_per_update / seconds
    return state, dict(
        update=done + k,
        metrics=jax.tree.map(np.asarray, metrics),
        evaluation=jax.tree.map(np.asarray, evaluation),
        steps_per_second=rate,
    )


def _start(programs: SeedPrograms, keys: jax.Array, competition: str, ckpt_dir: str | None):
    """(state [S], updates done, evaluation keys [S]): fresh, or the newest checkpoint's that reads
    back (`checkpoint.restore_latest`: a damaged one is reported in one line and the one before
    it used; the first record's `update - k` is then older than `checkpoint.latest`)."""
    init_keys, eval_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    state = programs.init(init_keys, competition_index(competition))
    found = checkpoint.restore_latest(ckpt_dir, state) if ckpt_dir else None
    if found is None:
        return state, 0, eval_keys
    restored, done = found
    return restored, done, eval_keys


def fit(
    trainer: Trainer,
    key: jax.Array,
    chunk: int = 10,
    ckpt_dir: str | None = None,
    log: Callable[[dict], None] | None = None,
    progress: bool = True,
) -> tuple[TrainState, list[dict]]:
    """One seed of `fit_seeds`: (final state, records), each record flat: the chunk's last-update
    metrics, the evaluation, `update` and `steps_per_second`; `log(record)` sees each."""
    flat_records = []

    def flatten(record):
        flat = {name: float(v[0, -1]) for name, v in record["metrics"].items()}
        flat.update({name: float(v[0]) for name, v in record["evaluation"].items()})
        flat.update(update=record["update"], steps_per_second=record["steps_per_second"])
        flat_records.append(flat)
        if log:
            log(flat)

    state, _ = fit_seeds(trainer, key[None], chunk, ckpt_dir, flatten, progress)
    return jax.tree.map(lambda x: x[0], state), flat_records
