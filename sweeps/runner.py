"""Running one cell of a grid: its seeds vmapped in one compiled program, resumable.

A cell's folder holds `metrics.jsonl` (one record per update and seed; once done, the same
records as `metrics.parquet`: `sweeps.records.read_metrics` reads either), `evals.jsonl` (one per
evaluation and seed), `ckpt/` (orbax, the seed-batched TrainState after the latest chunks) and,
once done, `final.json`. Files are written to a temporary name and renamed, so a crash leaves the
last complete version; records are written before the checkpoint they lead to, and a resume
drops those past it, so a rerun after a crash repeats the lost chunk and loses nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import json
import os
import shutil
import subprocess
import time

import jax
import numpy as np

import mjx_race
import ppo
from ppo import checkpoint
from mjx_race.atomic import temporary_path, write_atomic
from ppo.loop import program_devices
from sweeps import export
from sweeps import machine
from sweeps.grids import Budget, distribution_for
from sweeps.records import METRICS_PARQUET, compact_metrics, has_metrics, read_metrics
from sweeps.variants import MECHANISMS, Mechanism, Variant


GIT_TIMEOUT_S = 10
SEED_ROOT = 0  # seed s of every cell trains from ppo.seed_keys(SEED_ROOT, S)[s]: cells share seeds


@dataclasses.dataclass(frozen=True)
class Cell:
    task: str
    variant: Variant
    seeds: int
    cfg: ppo.PPOConfig
    chunk: int
    backend: str = "auto"
    """Physics backend (`mjx_race.BACKENDS`): `auto` is `c` on a CPU-only JAX, else `mjx`."""
    physics: tuple = ()
    """(field, value) overrides of the backend's default physics profile (`--physics`)."""
    env_options: tuple = ()
    """(field, value) TaskConfig overrides of the race (`mjx_race.make`): the variant's mechanism's."""

    @property
    def name(self) -> str:
        return f"{self.task}__{self.variant.name}"  # a mechanism's suffix keeps its folder apart

    def physics_record(self) -> dict:
        """The physics options the cell runs: the backend's default profile with its overrides."""
        backend = mjx_race.env.resolve_backend(self.backend)
        default = mjx_race.env.default_physics(mjx_race.tasks.TASKS[self.task], backend)
        profile = dataclasses.replace(default, **dict(self.physics))
        profile.validate()
        return dataclasses.asdict(profile)


def make_cell(
    task: str,
    variant: Variant,
    seeds: int,
    budget: Budget,
    backend: str = "auto",
    overrides: dict | None = None,
    physics: dict | None = None,
) -> Cell:
    """A grid's cell: the budget's PPO preset with the variant's fields and then `overrides`
    (`python -m sweep --set field=value`: tuning and checks, e.g. a Gaussian policy on HalfCheetah),
    on the backend's default physics with `physics` overrides (`--physics`); the variant's
    mechanism (`sweeps.variants.MECHANISMS`) sets its PPO fields before `overrides` and its race
    options."""
    mechanism = MECHANISMS[variant.mechanism] if variant.mechanism else Mechanism()
    if mechanism.needs_falls and mjx_race.tasks.TASKS[task].health_check == "none":
        raise ValueError(
            f"{task}__{variant.name}: {variant.mechanism} needs racers that fall, and {task}'s never do (no health check)"
        )
    if mechanism.by_task and task not in dict(mechanism.by_task):
        raise ValueError(f"{task}__{variant.name}: {variant.mechanism} is set for {sorted(dict(mechanism.by_task))} only")
    cfg = budget.config_for(
        task,
        policy_sharing=variant.policy_sharing,
        critic_input=variant.critic_input,
        distribution=distribution_for(task),
        **dict(mechanism.config_for(task)),
    )
    return Cell(
        task,
        variant,
        seeds,
        cfg.replace(**(overrides or {})),
        budget.chunk,
        backend,
        tuple(sorted((physics or {}).items())),
        tuple(sorted(mechanism.env)),
    )


@functools.cache
def trainer_for(
    task: str, num_racers: int, cfg: ppo.PPOConfig, backend: str = "auto", physics: tuple = (), env_options: tuple = ()
) -> ppo.Trainer:
    """One Trainer per (task, N, config, physics, race options) in this process. The competition
    mode is data (see `ppo.fit_seeds`), so cells that differ only in it, and reruns, reuse
    compiled programs."""
    return ppo.make_train(mjx_race.make(task, num_racers, backend=backend, **dict(physics), **dict(env_options)), cfg)


def _read_records(path: str, upto: int) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [r for r in map(json.loads, f) if r["update"] <= upto]


def _write_records(path: str, records: list[dict]) -> None:
    write_atomic(path, "".join(json.dumps(r) + "\n" for r in records))


def run_cell(cell: Cell, folder: str, progress: bool = True, devices: tuple | None = None) -> dict:
    """Trains (or resumes) `cell` into `folder`; returns its final record.

    `metrics.jsonl`: every update's training metrics per seed, `metrics.parquet` once the cell is
    done; `evals.jsonl`: every evaluation per seed, with env steps, robot samples, wall time and
    steps per second (compilation excluded).
    """
    final = finished_final(cell, folder)
    if final is not None:
        if jax.process_index() == 0:
            compact_metrics(folder)  # a crash cut short its compaction: done now (else nothing to do)
        return final
    code_version()  # now, before any later commit: the final record names the code that ran
    _claim(cell, folder)
    ckpt_dir = os.path.join(folder, "ckpt")
    paths, records = _records_so_far(folder, ckpt_dir)
    wall0 = None  # wall time at the update resumed from: known at the first chunk (see on_chunk)
    start = time.perf_counter()
    compile_s = []

    def on_chunk(chunk: dict) -> None:
        nonlocal wall0
        if wall0 is None:  # fit_seeds may have resumed before `latest` (it was damaged): drop the
            resumed = _resumed_from(chunk)  # records past the update it restored
            for name in records:
                records[name] = [r for r in records[name] if r["update"] <= resumed]
            wall0 = records["evals"][-1]["wall_s"] if records["evals"] else 0.0
        records["metrics"] += update_records(chunk)
        records["evals"] += _eval_records(chunk, cell, wall0 + time.perf_counter() - start)
        compile_s.append(chunk["compile_seconds"])
        if jax.process_index() == 0:
            for name, path in paths.items():
                _write_records(path, records[name])

    trainer = trainer_for(cell.task, cell.variant.num_racers, cell.cfg, cell.backend, cell.physics, cell.env_options)
    keys = ppo.seed_keys(SEED_ROOT, cell.seeds)
    state, _ = ppo.fit_seeds(
        trainer, keys, cell.chunk, ckpt_dir, on_chunk, progress, devices, desc=cell.name, competition=cell.variant.competition
    )
    final = _final_record(cell, records, compile_s[-1] if compile_s else 0.0, trainer, devices)
    _write_final(folder, final, trainer, state, cell)
    return final


def _write_final(folder: str, final: dict, trainer, state, cell: Cell) -> None:
    """The cell's policy file, then its final record (the two make it done), then its metrics compacted."""
    export.write_policies(folder, trainer, state, cell.variant, code_version())
    if jax.process_index() == 0:
        write_atomic(os.path.join(folder, "final.json"), json.dumps(final, indent=1))
        compact_metrics(folder)  # done: no chunk rewrites its metrics again


def _records_so_far(folder: str, ckpt_dir: str) -> tuple[dict, dict]:
    """({name: path}, {name: its records up to the newest checkpoint}) of `metrics` and `evals`."""
    latest = checkpoint.latest(ckpt_dir)
    done = checkpoint.update_of(latest) if latest else 0
    paths = {name: os.path.join(folder, f"{name}.jsonl") for name in ("metrics", "evals")}
    return paths, {"metrics": _metrics_so_far(folder, paths["metrics"], done), "evals": _read_records(paths["evals"], done)}


def _metrics_so_far(folder: str, path: str, upto: int) -> list[dict]:
    """The cell's metrics records up to update `upto`. A finished cell trained on again (its
    final.json deleted) has them as `metrics.parquet`, which its chunks' rewrites of `path` would
    leave stale: they go back to `path` whole, written before the parquet file is removed."""
    if not has_metrics(folder):
        return []
    metrics = read_metrics(folder)
    parquet = os.path.join(folder, METRICS_PARQUET)
    if jax.process_index() == 0 and os.path.exists(parquet):
        _write_records(path, metrics)
        os.remove(parquet)
    return [r for r in metrics if r["update"] <= upto]


def finished_final(cell: Cell, folder: str) -> dict | None:
    """The final record of `cell` finished in `folder` (None if it has not finished), checked to
    have run `cell`'s settings (else SettingsDiffer naming what differs)."""
    path = os.path.join(folder, "final.json")
    if not os.path.exists(path):
        return None
    final = _read_json(path)
    check_settings(final, cell, folder)
    return final


def reuse_cell(cell: Cell, source: str, folder: str) -> bool:
    """Copies `cell`, finished in `source` (the same cell of another grid, say `sa`'s SA cells for
    `table`), into `folder` instead of training it again; True if it did. `source` must have run
    this cell's settings and seeds (else SettingsDiffer naming what differs); a `folder` that exists
    (started or done) is left as it is. The copy appears whole or not at all."""
    final_path = os.path.join(source, "final.json")
    if os.path.exists(folder) or not os.path.exists(final_path):
        return False
    final = _read_json(final_path)
    check_settings(final, cell, source)
    if final.get("seeds") != cell.seeds:
        raise SettingsDiffer(
            f"{source} ran {final.get('seeds')} seeds, {cell.name} asks {cell.seeds}: "
            f"pass --seeds {final.get('seeds')} or leave --reuse out"
        )
    if jax.process_index() == 0:
        tmp = temporary_path(folder)
        shutil.rmtree(tmp, ignore_errors=True)  # a copy a crash cut short
        shutil.copytree(source, tmp)
        os.replace(tmp, folder)
    return True


def _read_json(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def _claim(cell: Cell, folder: str) -> None:
    """Records the cell's settings in `settings.json` on a fresh start (and on a start again from
    update 0, with no checkpoint: this code trains it all); a resume checks them, so a checkpoint
    never continues under other settings."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "settings.json")
    if os.path.exists(path):
        check_settings(_read_json(path), cell, folder)
        if checkpoint.latest(os.path.join(folder, "ckpt")):
            return
    if jax.process_index() == 0:
        settings = {
            "config": cell.cfg.to_record(),
            "code_version": code_version(),
            "env": {"backend": mjx_race.env.resolve_backend(cell.backend)},
            "physics": cell.physics_record(),
        }
        write_atomic(path, json.dumps(settings, indent=1))


class SettingsDiffer(ValueError):
    """A cell's folder ran other settings (backend, PPO config, physics, seeds) than asked: it is
    never read back, resumed or reused under these (the message names what differs)."""


def check_settings(final: dict, cell: Cell, folder: str) -> None:
    """A finished (or started) cell is read back only if it ran on the backend, and with the PPO
    config, asked for now: a table never mixes runs of different settings."""
    done = final.get("env", {}).get("backend", "mjx")  # cells from before the `c` backend: MJX
    asked = mjx_race.env.resolve_backend(cell.backend)
    if done != asked:
        raise SettingsDiffer(
            f"{folder} finished on backend {done!r}, not {asked!r}: pass --backend "
            f"{done}, or another --out, or delete the folder to rerun it"
        )
    want = cell.cfg.to_record()
    # a field added since the record was written had its default's behaviour then
    had = {**ppo.PPOConfig().to_record(), **final.get("config", {})}
    differ = sorted(k for k in want if had.get(k) != want[k])
    if differ:
        pairs = ", ".join(f"{k}={had.get(k)!r} (asked {want[k]!r})" for k in differ)
        raise SettingsDiffer(
            f"{folder} ran with other PPO settings: {pairs}; use another --out, or delete the folder to rerun it"
        )
    _check_physics(final, cell, folder)


def _check_physics(final: dict, cell: Cell, folder: str) -> None:
    """The same for the physics options (recorded by cells since `--physics`; final.json has them)."""
    ran, want = final.get("physics"), cell.physics_record()
    if ran is None or ran == want:
        return
    pairs = ", ".join(f"{k}={ran.get(k)!r} (asked {want[k]!r})" for k in sorted(want) if ran.get(k) != want[k])
    raise SettingsDiffer(
        f"{folder} ran with other physics: {pairs}; pass --physics FIELD=VALUE, another --out, or delete the folder to rerun it"
    )


def _resumed_from(chunk: dict) -> int:
    """Updates done before `chunk`: for the first chunk of a `fit_seeds` call, the update of the
    checkpoint it restored (0 for a fresh start), whatever `checkpoint.latest` said."""
    return chunk["update"] - next(iter(chunk["metrics"].values())).shape[1]


def update_records(chunk: dict) -> list[dict]:
    """One record per update of the chunk and seed."""
    metrics = chunk["metrics"]
    seeds, k = next(iter(metrics.values())).shape
    first = chunk["update"] - k + 1
    return [
        {"update": first + i, "seed": s, **{n: float(v[s, i]) for n, v in metrics.items()}}
        for i in range(k)
        for s in range(seeds)
    ]


def _eval_records(chunk: dict, cell: Cell, wall: float) -> list[dict]:
    """One record per seed: this evaluation, where it happened, and the chunk's speed."""
    u = chunk["update"]
    out = []
    for s in range(cell.seeds):
        rec = {"update": u, "seed": s, **cell.cfg.samples_after(u, cell.variant.num_racers)}
        rec.update({n: float(v[s]) for n, v in chunk["evaluation"].items()})
        rec.update(wall_s=wall, steps_per_second=chunk["steps_per_second"], code_version=code_version())
        out.append(rec)
    return out


def _final_record(cell: Cell, records: dict, compile_s: float, trainer: ppo.Trainer, devices: tuple | None) -> dict:
    evals, metrics = records["evals"], records["metrics"]
    last = max(r["update"] for r in evals)
    finals = [r["eval_return"] for r in evals if r["update"] == last]
    rates = [r["steps_per_second"] for r in evals if r["seed"] == 0]
    finite = all(np.isfinite(v) for r in evals + metrics for v in r.values() if isinstance(v, float))
    race = trainer.env.unwrapped  # the cell's RaceEnv, inside its wrappers: its task, backend and physics
    if not isinstance(race, mjx_race.RaceEnv):
        raise TypeError(f"a sweep cell trains on a race (mjx_race.make); {trainer.env!r} wraps {race!r}")
    return {
        "task": cell.task,
        "variant": cell.variant.name,
        "num_racers": cell.variant.num_racers,
        "seeds": cell.seeds,
        "eval_return_mean": float(np.mean(finals)),
        "eval_return_std": float(np.std(finals)),
        **cell.cfg.samples_after(last, cell.variant.num_racers),
        "wall_s": max(r["wall_s"] for r in evals),
        "compile_s": compile_s,
        "steps_per_second": float(np.median(rates)),
        # a run with a non-finite record failed: the report shows it as such, never as a number
        "finite": bool(finite),
        "nonfinite": int(sum(r.get("nonfinite", 0.0) for r in metrics)),
        "eval_nonfinite": int(sum(r.get("eval_nonfinite", 0.0) for r in evals)),
        # the trainer's env is shared by the cell's competition modes (data to `fit_seeds`): its own
        # `competition` is a default no run used, so the record names the cell's
        "config": dataclasses.asdict(cell.cfg),
        "env": trainer.env.spec(cell.variant.competition),
        "physics": dataclasses.asdict(race.task.physics),
        "platform": platform_record(
            program_devices(trainer, devices, cell.seeds), race.backend, getattr(race.physics, "call", None)
        ),
    }


def platform_record(devices: tuple, backend: str, call: str | None = None) -> dict:
    """Where and with what a run ran: code version, library versions, backend (and on `c` how it
    called MuJoCo: `ffi` or `callback`, the same numbers at different speeds), devices, CPU.

    Runs are bitwise reproducible on one CPU model and ISA (`sweeps.machine`) with one device
    count; across those they agree in distribution over seeds, not in every digit (docs/reproducibility.md).
    """
    import mujoco

    return {
        "code_version": code_version(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "mujoco_mjx": importlib.metadata.version("mujoco-mjx"),
        "physics_backend": backend,
        "physics_call": call,
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "devices": len(devices),
        "processes": jax.process_count(),
        **machine.record(),
    }


@functools.cache
def code_version(here: str = os.path.dirname(os.path.abspath(__file__))) -> str:
    """The git commit of this checkout (`+dirty` with uncommitted changes outside `results/`, whose
    records a running sweep keeps changing), or the package's; read once per process, when its
    first cell starts (the code it imported)."""
    try:

        def git(*a):
            return subprocess.run(
                ["git", "-C", here, *a], capture_output=True, text=True, check=True, timeout=GIT_TIMEOUT_S
            ).stdout.strip()

        changed = git("status", "--porcelain", "--untracked-files=no", "--", ":/", ":!/results")
        return git("rev-parse", "HEAD") + ("+dirty" if changed else "")
    except (OSError, subprocess.SubprocessError):
        return importlib.metadata.version("mjx-race")
