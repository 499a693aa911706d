"""Does the code here reproduce a finished cell? `python -m sweep reproduce CELL [CELL ...]`.

A campaign runs for days, and its cells are trained by the code of the day: `results/README.md`
names several code versions. A cell's records are only comparable with the others' if the code
that trained them computed the same thing. This retrains the cell's seeds from their keys, with the
settings its `final.json` records (env and physics, PPO config, seeds, devices), up to its first
evaluation (or `--updates K`, a multiple of it). It then compares every training metric and
evaluation recorded up to there with the committed ones, bit for bit. It writes
CELL/reproduce.json: the code version that reran it, the updates compared, and each field that
differs, with the first update where it does.

Bits are promised only where XLA compiles the same CPU code: the same CPU model, ISA and ISA cap
as the cell's record names (`sweeps.machine`). On another machine the first line says so, and the
rerun is checked for what holds there instead (CELL/reproduce_elsewhere.json): the first update's
rollout metrics equal to ROLLOUT_RTOL (float32 rounding, amplified over one rollout), and the
evaluations at the last update compared agree in distribution over seeds (Welch's two-sided
t-test on each seed's `eval_return`, p >= ALPHA). Verdict: `consistent` or `inconsistent`.
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import numpy as np
from scipy import stats as sps

import mjx_race
import ppo
from mjx_race.atomic import write_atomic
from mjx_race.host_devices import request_host_devices
from ppo.compile_cache import use_compile_cache
from sweeps import machine
from sweeps.records import cached, evaluations, final_record, read_metrics, short_version
from sweeps.runner import SEED_ROOT, code_version, update_records
from sweeps.variants import parse

RESULT_FILE = "reproduce.json"
ELSEWHERE_FILE = "reproduce_elsewhere.json"  # a rerun on a machine whose CPU code differs
ROLLOUT_RTOL = 1e-4  # first update, other ISA: two ISAs' rounding gives about 1e-7 there
ALPHA = 0.05
DISTRIBUTION_FIELD = "eval_return"
SKIPPED = ("wall_s", "steps_per_second", "code_version")  # the machine's speed, and the code's name
LEARNING = ("approx_kl", "clip_fraction", "entropy", "policy_loss", "value_loss")
"""The metrics of an update's epochs (`ppo.train`'s loss info); the others describe its rollout,
or the evaluation after it."""
KEYS = ("update", "seed")  # which record: a record missing counts as each of its values differing


def trained_by(folder: str, evals: list[dict], updates: int) -> str:
    """The code version that trained the cell's first `updates`: its evaluation records `evals`
    there say (records since they name it), else the one that started the cell (`settings.json`;
    a cell resumed by later code names the finishing one in final.json)."""
    named = {r["code_version"] for r in evals if r["update"] <= updates and "code_version" in r}
    if named:
        return ", ".join(sorted(named))
    with open(os.path.join(folder, "settings.json")) as f:
        return json.load(f)["code_version"]


def rerun(final: dict, every: int, updates: int) -> tuple[list[dict], list[dict]]:
    """(metrics, evaluations) of the first `updates` updates of the cell that `final` (its
    final.json) records, evaluated every `every` as it was, trained again here, as records of the
    cell's files hold them (one per update or evaluation, and seed)."""
    env = mjx_race.from_spec({**final["env"], **final["physics"]})
    trainer = ppo.make_train(env, ppo.PPOConfig.from_dict(final["config"]))
    devices = jax.devices()
    if len(devices) < final["platform"]["devices"]:
        raise SystemExit(
            f"{final['task']}__{final['variant']} ran on {final['platform']['devices']} devices; JAX sees {len(devices)} here"
        )
    _, chunks = ppo.fit_seeds(
        trainer,
        ppo.seed_keys(SEED_ROOT, final["seeds"]),
        every,
        progress=False,
        devices=tuple(devices[: final["platform"]["devices"]]),
        until=updates,
        competition=parse(final["variant"]).competition,
    )
    metrics = [r for chunk in chunks for r in update_records(chunk)]
    evals = [
        {"update": chunk["update"], "seed": s, **{n: float(v[s]) for n, v in chunk["evaluation"].items()}}
        for chunk in chunks
        for s in range(final["seeds"])
    ]
    return metrics, evals


def _relative(old, new) -> float | None:
    """|old - new| / max(|old|, |new|) (0 where equal, NaNs included); None for a missing value."""
    if old is None:
        return None
    a, b = np.float64(old), np.float64(new)
    if np.array_equal(a, b, equal_nan=True):
        return 0.0
    scale = max(abs(a), abs(b))
    return float(abs(a - b) / scale) if np.isfinite(scale) and scale > 0 else float("inf")


def differences(committed: list[dict], rerun_records: list[dict]) -> dict[str, dict]:
    """{field: {"update": the first where it differs, "relative": the largest relative difference
    over seeds there (None: a record or field missing)}} between the committed records and the
    rerun's, of every (update, seed) the rerun has. The first difference tells float rounding
    (about 1e-7 in float32) from a change of what is computed; later ones grow by chaos."""
    have = {(r["update"], r["seed"]): r for r in committed}
    found: dict[str, dict] = {}
    for r in sorted(rerun_records, key=lambda r: r["update"]):
        old = have.get((r["update"], r["seed"]), {})
        for name, value in r.items():
            if name in SKIPPED or name in KEYS or found.get(name, {"update": r["update"]})["update"] != r["update"]:
                continue
            rel = _relative(old.get(name), value)
            if rel != 0.0:
                first = found.setdefault(name, {"update": r["update"], "relative": rel})
                if first["relative"] is not None:
                    first["relative"] = None if rel is None else max(first["relative"], rel)
    return found


def reproduce(folder: str, updates: int | None = None) -> dict:
    """Reruns the cell's first `updates` (default: to its first evaluation), compares, and writes
    folder/reproduce.json (its record is returned)."""
    final, evals = final_record(folder), evaluations(folder)
    done = sorted({r["update"] for r in evals})  # its first: the cell's evaluation interval
    updates = updates or done[0]
    if updates > done[-1]:
        raise SystemExit(f"--updates {updates}: the cell has {done[-1]} updates")
    if updates % done[0]:
        raise SystemExit(f"--updates {updates}: must be a multiple of {done[0]}, the cell's evaluation interval")
    metrics, rerun_evals = rerun(final, done[0], updates)
    committed = read_metrics(folder)
    differ = {**differences(committed, metrics), **differences(evals, rerun_evals)}
    here = machine.record()
    same = machine.same_code(final["platform"], here)
    result = {
        "code_version": code_version(),
        "trained_by": trained_by(folder, evals, updates),
        "finished_by": final["platform"]["code_version"],
        "updates": updates,
        "seeds": final["seeds"],
        "identical": not differ,
        "differs": differ,
        "trained_on": {k: final["platform"].get(k) for k in ("cpu", "isa", "xla_flags")},
        "rerun_on": here,
        "same_cpu_code": same,
    }
    if not same:
        result["elsewhere"] = elsewhere(committed, metrics, evals, rerun_evals, updates)
    if jax.process_index() == 0:
        write_atomic(os.path.join(folder, RESULT_FILE if same else ELSEWHERE_FILE), json.dumps(result, indent=1))
    return result


def elsewhere(committed: list[dict], metrics: list[dict], evals: list[dict], rerun_evals: list[dict], updates: int) -> dict:
    """What a rerun on another CPU code can show: {first_update_relative (the largest relative
    difference of a rollout metric at update 1, over seeds), committed and rerun `DISTRIBUTION_FIELD`
    at `updates` [S], Welch's p, verdict `consistent` or `inconsistent`}."""
    first = min(r["update"] for r in metrics)
    rollout = [r for r in metrics if r["update"] == first]
    found = differences(committed, [{k: v for k, v in r.items() if k not in LEARNING} for r in rollout])
    relative = [d["relative"] for d in found.values()]
    largest = None if None in relative else max(relative, default=0.0)  # None: a record missing
    old, new = (
        [r[DISTRIBUTION_FIELD] for r in sorted(rs, key=lambda r: r["seed"]) if r["update"] == updates]
        for rs in (evals, rerun_evals)
    )
    p = float(sps.ttest_ind(old, new, equal_var=False).pvalue) if len(old) > 1 and old != new else 1.0
    ok = largest is not None and largest <= ROLLOUT_RTOL and p >= ALPHA
    return {
        "first_update": first,
        "first_update_relative": largest,
        "field": DISTRIBUTION_FIELD,
        "committed": old,
        "rerun": new,
        "welch_p": p,
        "verdict": "consistent" if ok else "inconsistent",
    }


def verdict_line(folder: str, r: dict) -> str:
    """The lines `main` prints for one cell: on another CPU code, first what machine each ran on."""
    head = (
        f"{folder}: trained by {short_version(r['trained_by'])}, rerun by {short_version(r['code_version'])} "
        f"for {r['updates']} updates x {r['seeds']} seeds: "
    )
    if r["same_cpu_code"]:
        return head + "reproduced " + ("bit for bit" if r["identical"] else "NOT: " + _listed(r["differs"]))
    e = r["elsewhere"]
    where = (
        f"{folder}: trained on {machine.describe(r['trained_on'])}, rerun on {machine.describe(r['rerun_on'])}: "
        f"XLA compiles other CPU code here, so bits are not expected; comparing update {e['first_update']} "
        f"to relative {ROLLOUT_RTOL:.0e} and the evaluations in distribution over seeds"
    )
    first = "missing" if e["first_update_relative"] is None else f"{e['first_update_relative']:.1e}"
    return (
        f"{where}\n{head}{e['verdict']}: update {e['first_update']}'s rollout differs by at most "
        f"relative {first}; {e['field']} at update {r['updates']}: {np.mean(e['committed']):.1f} ± "
        f"{np.std(e['committed']):.1f} committed, {np.mean(e['rerun']):.1f} ± {np.std(e['rerun']):.1f} "
        f"rerun (Welch p {e['welch_p']:.2g}, {'>=' if e['welch_p'] >= ALPHA else '<'} {ALPHA})"
    )


def _listed(differs: dict) -> str:
    return ", ".join(
        f"{k} (update {d['update']}, " + ("missing" if d["relative"] is None else f"relative {d['relative']:.1e}") + ")"
        for k, d in differs.items()
    )


def checked(folder: str, updates: int | None) -> bool:
    """Whether the cell's reproduce.json checks its present run (the code version that finished it)
    over `updates` (None: any count)."""
    expected = dict(finished_by=final_record(folder)["platform"]["code_version"])
    return cached(folder, RESULT_FILE, **expected, **({} if updates is None else {"updates": updates})) is not None


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(
        prog="python -m sweep reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("cells", nargs="+", help="finished cell folders, e.g. results/table/MultiHopper__SA")
    parser.add_argument(
        "--updates", type=int, default=None, help="updates to rerun (a multiple of the cell's evaluation interval; default one)"
    )
    parser.add_argument(
        "--missing",
        action="store_true",
        help=f"only the cells whose {RESULT_FILE} is absent or of another run or --updates (what a campaign still has to check)",
    )
    args = parser.parse_args(argv)
    code_version()  # now: the record names the code this process imported, not a later commit's
    request_host_devices()  # as `python -m sweep` does: one CPU device per core (a no-op once JAX has started)
    use_compile_cache()  # the sweep's compiled programs, where it has them
    results = []
    for folder in args.cells:
        if not os.path.exists(os.path.join(folder, "final.json")):
            print(f"{folder}: not a finished cell (no final.json), skipped")
            continue
        if args.missing and checked(folder, args.updates):
            continue
        r = reproduce(folder, args.updates)
        results.append(r)
        print(verdict_line(folder, r), flush=True)
    return results


if __name__ == "__main__":
    main()
