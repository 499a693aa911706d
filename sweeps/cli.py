"""`python -m sweep [COMMAND] ...`: a grid's cells trained, planned or reported, and the commands
that read a finished cell back (reproduce, eval, render, export, tensorboard, tuning).

A bare grid name, or no command at all, means `run`: `python -m sweep table --budget cpu` is
`python -m sweep run table --budget cpu`, and `python -m sweep` alone trains the quick grid.
`python -m sweep COMMAND --help` gives each command's arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fnmatch
import functools
import importlib
import os
import sys

import jax
from tqdm.auto import tqdm

import mjx_race
import ppo

from ppo import checkpoint
from ppo.compile_cache import use_compile_cache
from sweeps import claim, gap, gym_eval, longrun, plan, race_eval, racer_eval, report, watchdog
from sweeps.grids import FINDINGS_GRIDS, GRIDS
from sweeps.records import CellResult, gym_file
from sweeps.runner import SettingsDiffer, finished_final, make_cell, reuse_cell, run_cell
from sweeps.variants import parse

DISTRIBUTED_TIMEOUT_S = 120  # for every process of a multi-host run to reach the coordinator
DISTRIBUTED_EXIT_CODE = 2
XLA_TIMEOUT_MARGIN_S = 30


def parse_overrides(pairs: list[str] | None, option: str = "--set") -> dict:
    """`["gamma=0.99", "distribution=gaussian"]` -> PPOConfig overrides (`--physics`: PhysicsProfile
    ones), each value parsed as its field's type (`hidden_sizes=64,64`; booleans true/false); a
    bad field or value is an error naming the allowed ones."""
    # a value of each field gives its type, as PAPER's does for PPOConfig's
    example = next(iter(mjx_race.tasks.TASKS.values())).physics if option == "--physics" else ppo.config.PAPER
    fields = {f.name: getattr(example, f.name) for f in dataclasses.fields(example)}
    out = {}
    for pair in pairs or ():
        name, sep, text = pair.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"{option} {pair!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
        out[name] = _parse_value(name, text, fields[name], option)
    return out


def _parse_value(name: str, text: str, default, option: str = "--set"):
    booleans = {"true": True, "false": False}
    try:
        if isinstance(default, bool):
            return booleans[text.lower()]
        if isinstance(default, tuple):
            return tuple(int(x) for x in text.split(",") if x)
        return type(default)(text)
    except (KeyError, ValueError):
        kind = "true or false" if isinstance(default, bool) else type(default).__name__
        raise SystemExit(f"{option} {name}={text!r}: expected {kind}") from None


def grid_physics(grid, task: str, backend: str, physics: dict | None, gymnasium: bool = False) -> dict:
    """The physics overrides of `grid`'s cell of `task`: `--physics` over, where the grid or
    `--gymnasium-physics` asks for them on the `c` backend, Gymnasium's exact options."""
    on_c = mjx_race.env.resolve_backend(backend) == "c"
    if gymnasium and not on_c:
        raise SystemExit(
            f"--gymnasium-physics runs MuJoCo's C engine: it needs --backend c, not {backend!r} "
            f"(MJX has no PGS solver, Humanoid's)"
        )
    pinned = (grid.gymnasium_physics or gymnasium) and on_c
    return {**(mjx_race.gymnasium_options(task) if pinned else {}), **(physics or {})}


def cells_of(
    grid_name: str,
    budget: str,
    seeds: int | None,
    only: str | None,
    backend: str = "auto",
    overrides: dict | None = None,
    physics: dict | None = None,
    gymnasium: bool = False,
):
    if grid_name not in GRIDS:
        raise SystemExit(f"unknown grid {grid_name!r}; known grids: {sorted(GRIDS)}")
    grid = GRIDS[grid_name]
    if budget not in grid.budgets:
        raise SystemExit(f"unknown budget {budget!r}; allowed: {sorted(grid.budgets)}")
    if seeds is not None and seeds < 1:
        raise SystemExit(f"--seeds must be >= 1, got {seeds}")
    if backend not in mjx_race.BACKENDS:
        raise SystemExit(f"unknown backend {backend!r}; allowed: {list(mjx_race.BACKENDS)}")
    cells = [
        make_cell(
            t,
            parse(v),
            seeds or grid.seeds,
            grid.budgets[budget],
            backend,
            overrides,
            grid_physics(grid, t, backend, physics, gymnasium),
        )
        for t, v in grid.run_order()
    ]  # by default variant by variant: comparisons complete early
    try:
        for cell in cells:
            cell.physics_record()
    except ValueError as err:
        raise SystemExit(f"--physics: {err}") from None
    if only:
        cells = [c for c in cells if fnmatch.fnmatch(c.name, only)]
        if not cells:
            raise SystemExit(f"--only {only!r} matches no cell of grid {grid_name!r}")
    return cells


def with_policy_evals(final: dict, folder: str) -> CellResult:
    """The cell in `folder`, of final record `final`, with its policies' return in Gymnasium's own
    env (`sweeps.gym_eval`), for N > 1 in their own race (`sweeps.race_eval`) and, with one policy
    per racer, each racer's alone (`sweeps.racer_eval`); all cached in the cell's folder. A cell
    read back without its checkpoints (a clone: they are not committed) and without a cached
    result is reported without that result (its fields None), and says so, rather than failing
    the grid's report."""
    gym, race, each = (_evaluation(m.evaluate_cell, m.RESULT_FILE, folder) for m in (gym_eval, race_eval, racer_eval))
    return CellResult.from_final(final, folder).with_evaluations(gym, race, each)


def _evaluation(evaluate_cell, result_file: str, folder: str) -> dict | None:
    """`evaluate_cell(folder)`, or None (with a warning naming its cache, `result_file`) where it
    needs a checkpoint and the cell has none; any other failure (a record missing, a damaged
    checkpoint) is raised."""
    try:
        return evaluate_cell(folder)
    except checkpoint.NoCheckpoint as err:
        sys.stderr.write(
            f"{folder}: no up-to-date {result_file} and no checkpoint to compute it from ({err}); the report leaves it out\n"
        )
        return None


def _under_trained_integrator(finals: list[CellResult]) -> None:
    """Each finite cell's policies in Gymnasium's env under the integrator it trained under, where
    that is not Gymnasium's own (`gym_eval --integrator`; cached, read by `longrun`)."""
    for cell in finals:
        if cell.finite and (integrator := longrun.trained_integrator(cell)):
            evaluate = functools.partial(gym_eval.evaluate_cell, integrator=integrator)
            _evaluation(evaluate, gym_file(integrator), cell.folder)


PROG = "python -m sweep"
RUN_DESCRIPTION = """Runs every cell of GRID (finished cells are read back, an interrupted one resumes
from its checkpoint), evaluates each cell's policies (`eval`), then writes the grid's summary,
table, curves and report and prints the table. `python -m sweep GRID ...` is this command."""


def _add_cell_options(parser: argparse.ArgumentParser) -> None:
    """The grid and its cells' settings: what run, plan and report share (a cell never mixes settings)."""
    parser.add_argument("grid", nargs="?", default="quick", metavar="GRID", help=f"one of {sorted(GRIDS)} (default: quick)")
    parser.add_argument("--budget", default="cpu", help="cpu (minutes-hours here) or paper (30M/50M steps)")
    parser.add_argument("--seeds", type=int, default=None, metavar="K", help="seeds per cell (default: the grid's)")
    parser.add_argument("--out", default="results", help="results root; the grid writes to OUT/GRID")
    parser.add_argument("--only", default=None, help="glob on cell names, e.g. 'MultiHopper__SA'")
    parser.add_argument("--backend", default="auto", help="physics: auto (c on a CPU, mjx on an accelerator), mjx or c")
    parser.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override a PPOConfig field of every cell (repeatable), e.g. --set gamma=0.99; "
        "use with its own --out: a cell never mixes settings",
    )
    parser.add_argument(
        "--physics",
        action="append",
        metavar="FIELD=VALUE",
        help="override a physics option of the backend's default profile (repeatable), "
        "e.g. --physics integrator=rk4; recorded and checked like --set",
    )
    parser.add_argument(
        "--gymnasium-physics",
        action="store_true",
        help="run Gymnasium's exact physics options (c backend; the sa grid's default), "
        "not the backend's cheaper default; --physics applies on top",
    )


def _add_distributed_options(parser: argparse.ArgumentParser) -> None:
    """One MJX program over several hosts (--distributed), and the devices of this one."""
    parser.add_argument(
        "--devices", type=int, default=None, metavar="K", help="shard over the first K devices (default: all of them)"
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: jax.distributed.initialize() first (auto-detected on Slurm, "
        "Open MPI and TPU pods; else give the three options below; see docs/multi_host.md)",
    )
    parser.add_argument("--coordinator", default=None, help="host:port of process 0 (with --distributed)")
    parser.add_argument("--num-processes", type=int, default=None, help="with --distributed")
    parser.add_argument("--process-id", type=int, default=None, help="with --distributed")


def _add_ray_options(parser: argparse.ArgumentParser) -> None:
    """The cells as Ray tasks on a cluster (sweeps/ray_executor.py, docs/multi_host.md)."""
    parser.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the cells one after another in this process; ray: each cell a Ray task "
        "on a cluster (pip install -e '.[ray]'; --out on a filesystem every node sees)",
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        metavar="HOST:PORT",
        help="with --executor ray: the Ray head to connect to, or auto (default: a cluster "
        "started on this node, else a local one of this machine's CPUs)",
    )
    parser.add_argument(
        "--ray-cpus-per-cell",
        type=int,
        default=None,
        metavar="K",
        help="with --executor ray: CPUs (= host devices) of each cell's task (default: the "
        "largest divisor of the seeds that the largest node has)",
    )


def _add_report_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-video", action="store_true", help="no race GIF in the report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    _add_cell_options(parser)
    _add_distributed_options(parser)
    _add_ray_options(parser)
    modes = parser.add_mutually_exclusive_group()
    modes.add_argument("--plan", action="store_true", help="the same as `python -m sweep plan GRID`: run nothing")
    modes.add_argument("--report-only", action="store_true", help="the same as `python -m sweep report GRID`: train nothing")
    parser.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        help="copy every cell finished in DIR (e.g. results/sa) with this grid's settings and seeds instead of training it again",
    )
    _add_report_options(parser)


def _add_plan_arguments(parser: argparse.ArgumentParser) -> None:
    _add_cell_options(parser)
    parser.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        help="count every cell finished in DIR with this grid's settings and seeds as done "
        "(reused), as `run --reuse DIR` would copy it",
    )
    _add_ray_options(parser)  # --executor ray: priced for the cluster's CPUs, its cells side by side


def _add_report_arguments(parser: argparse.ArgumentParser) -> None:
    _add_cell_options(parser)
    _add_distributed_options(parser)  # reading a checkpoint back is collective in a multi-host run
    _add_report_options(parser)


def _add_evaluations(parser: argparse.ArgumentParser) -> None:
    kinds = parser.add_subparsers(
        dest="kind", metavar="KIND", required=True, help="`python -m sweep eval KIND --help` gives its arguments"
    )
    for kind, summary in EVALUATIONS.items():
        kinds.add_parser(kind, help=summary, add_help=False)  # its module's parser reads the rest


COMMANDS = {  # `python -m sweep COMMAND`: its line in `python -m sweep --help`
    "run": "train a grid's cells, then write its report (the default)",
    "plan": "a grid's cells in run order, what is done and the time left",
    "report": "rewrite a grid's report from its finished cells; train nothing",
    "reproduce": "rerun finished cells' first updates; compare their records",
    "eval": "finished cells' policies in Gymnasium, their race, each alone",
    "render": "a trained cell's race on video",
    "export": "a finished cell's policy file, and ONNX models",
    "tensorboard": "a sweep's records as TensorBoard event files",
    "tuning": "the cpu preset's tuning runs tabulated (ROOT/tuning.md)",
    "compact": "finished cells' metrics.jsonl stored as metrics.parquet",
}
EVALUATIONS = {  # `python -m sweep eval KIND`
    "gym": "each seed's policy in Gymnasium's own env (CELL/gym_eval.json)",
    "race": "each seed's policy in its training race (CELL/race_eval.json)",
    "racers": "each racer's own policy alone, one per racer (CELL/racer_eval.json)",
}
FORWARDS = {  # commands that are another module's main(argv), its own --help included
    ("reproduce",): "sweeps.reproduce",
    ("eval", "gym"): "sweeps.gym_eval",
    ("eval", "race"): "sweeps.race_eval",
    ("eval", "racers"): "sweeps.racer_eval",
    ("render",): "sweeps.render",
    ("export",): "sweeps.export",
    ("tensorboard",): "sweeps.tensorboard",
    ("tuning",): "sweeps.tuning",
    ("compact",): "sweeps.records",
}
OWN_COMMANDS = {"run": _add_run_arguments, "plan": _add_plan_arguments, "report": _add_report_arguments, "eval": _add_evaluations}
HELP = ("-h", "--help")


def _parser() -> argparse.ArgumentParser:
    """The command line of `python -m sweep run` (and so of `python -m sweep GRID ...`)."""
    parser = argparse.ArgumentParser(prog=f"{PROG} run", description=RUN_DESCRIPTION)
    _add_run_arguments(parser)
    return parser


def _command_parser() -> argparse.ArgumentParser:
    """`python -m sweep COMMAND ...`; a forwarded command's parser is its module's (`FORWARDS`)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"grids: {', '.join(sorted(GRIDS))}\n"
        "the environments' own commands: python -m mjx_race TASK (a race of\n"
        "random actions), python -m mjx_race.render (its video)",
    )
    commands = parser.add_subparsers(
        dest="command", metavar="COMMAND", title="commands", help="one of the below; a grid name or nothing means run"
    )
    for name, summary in COMMANDS.items():
        own = OWN_COMMANDS.get(name)
        sub = commands.add_parser(
            name, help=summary, add_help=own is not None, description=RUN_DESCRIPTION if name == "run" else summary
        )
        if own is not None:
            own(sub)
    return parser


def _command_line(argv: list[str]) -> list[str]:
    """`argv` with its command first: nothing, an option or a grid name first (the command line
    before there were commands) means `run`; a first word that is neither is an error naming both."""
    if not argv or (argv[0].startswith("-") and argv[0] not in HELP):
        return ["run", *argv]
    if argv[0] in COMMANDS or argv[0] in HELP:
        return argv
    if argv[0] in GRIDS:
        return ["run", *argv]
    raise SystemExit(f"{PROG}: {argv[0]!r} is neither a command nor a grid; commands: {list(COMMANDS)}; grids: {sorted(GRIDS)}")


def _initialize_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None):
    """`jax.distributed.initialize`, or, if this process and its peers have not all joined within
    DISTRIBUTED_TIMEOUT_S, an exit with one line naming the coordinator and this process.

    XLA's own timeout aborts the process from C++ with a stack trace (nothing Python can catch),
    so a watchdog exits first, with the message and status DISTRIBUTED_EXIT_CODE.
    """
    who = (
        f"process {process_id if process_id is not None else '(auto)'} of "
        f"{num_processes if num_processes is not None else '(auto)'}"
    )

    message = (
        f"--distributed: {who} did not join coordinator {coordinator or '(auto-detected)'} with all "
        f"its peers within {DISTRIBUTED_TIMEOUT_S} s: start every process with the same --coordinator "
        f"and --num-processes, each with its own --process-id, and check the address is reachable"
    )
    with watchdog.exit_after(DISTRIBUTED_TIMEOUT_S, message, DISTRIBUTED_EXIT_CODE):
        # XLA's deadline is later than ours: the watchdog speaks first
        jax.distributed.initialize(
            coordinator, num_processes, process_id, initialization_timeout=DISTRIBUTED_TIMEOUT_S + XLA_TIMEOUT_MARGIN_S
        )


def _reuse(cells: list, source: str, out: str, show: bool) -> None:
    """`--reuse DIR`: copies the cells DIR finished with the same settings (runner.reuse_cell)."""
    if not os.path.isdir(source):
        raise SystemExit(f"--reuse {source!r}: no such folder")
    if jax.process_count() > 1:  # the other processes would not wait for process 0's copy
        raise SystemExit("--reuse copies in one process: run it once without --distributed first")
    try:
        copied = [c.name for c in cells if reuse_cell(c, os.path.join(source, c.name), os.path.join(out, c.name))]
    except SettingsDiffer as err:
        raise SystemExit(f"--reuse: {err}") from None
    if show and copied:
        print(f"reused from {source}: {', '.join(copied)}")


def _setup(args) -> tuple:
    """Multi-host start, the persistent compilation cache, and the devices to shard over."""
    if args.distributed:
        _initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    use_compile_cache()
    devices = jax.devices()
    if args.devices is not None and not 1 <= args.devices <= len(devices):
        raise SystemExit(f"--devices must be in 1..{len(devices)} (the devices JAX sees), got {args.devices}")
    return tuple(devices[: args.devices or len(devices)])


def _cells(args, only: str | None, grid: str | None = None) -> list:
    """The cells of `grid` (default the command's) that the command line asks for (`only`: a glob
    on their names, or all), with its settings."""
    return cells_of(
        grid or args.grid,
        args.budget,
        args.seeds,
        only,
        args.backend,
        parse_overrides(args.set),
        parse_overrides(args.physics, "--physics"),
        args.gymnasium_physics,
    )


def _findings(args) -> str:
    """Rewrites OUT/README.md (`sweeps.findings`) from the cells of the `table` and `ablation`
    grids finished under this command's settings (a cell of other settings is an error)."""
    from sweeps import findings  # scipy, statsmodels: imported where a report is written

    cells: findings.Cells = {}
    done: dict[str, tuple[int, int]] = {}
    table_finals: list[CellResult] = []
    for name in FINDINGS_GRIDS:
        grid_cells = _cells(args, None, name)
        folders = [(c, os.path.join(args.out, name, c.name)) for c in grid_cells]
        finished = [(c, d, with_policy_evals(f, d)) for c, d in folders if (f := finished_final(c, d))]
        done[name] = (len(finished), len(grid_cells))
        table_finals += [f for _, _, f in finished if name == "table"]
        for cell, _, final in finished:
            if final.finite:  # a run that produced NaN failed: it tests nothing
                cells.setdefault((cell.task, cell.variant.name), final)
    return findings.write_findings(args.out, cells, done, table_finals)


def main(argv: list[str] | None = None) -> dict | list | str:
    """`python -m sweep [COMMAND] ...`: run, plan and report return what `_run` does (the plan's
    text, the report's paths); a forwarded command what its module's main returns."""
    argv = _command_line(sys.argv[1:] if argv is None else list(argv))
    for path, module in FORWARDS.items():
        if tuple(argv[: len(path)]) == path:
            return importlib.import_module(module).main(argv[len(path) :])
    parsed = _command_parser().parse_args(argv)  # only run, plan and report get here
    # plan's and report's own options, and run's defaults for the options they lack
    args = argparse.Namespace(**{**vars(_parser().parse_args([])), **vars(parsed)})
    args.plan = args.plan or args.command == "plan"
    args.report_only = args.report_only or args.command == "report"
    try:
        return _run(args)
    except (SettingsDiffer, claim.FolderClaimed) as err:  # its message names what is wrong and what to do
        raise SystemExit(f"{PROG} {args.grid}: {err}") from None


def _run(args) -> dict:
    cells = _cells(args, args.only)
    out = os.path.join(args.out, args.grid)
    if args.executor == "ray" and args.distributed:  # --executor ray
        raise SystemExit("--executor ray runs each cell in one Ray task: leave out --distributed (docs/multi_host.md)")
    if args.plan:
        cluster = None
        if args.executor == "ray":  # --executor ray: priced for the cluster's CPUs, its cells side by side
            from sweeps import ray_executor

            cluster = ray_executor.cluster_for_plan(cells, args.ray_address, args.ray_cpus_per_cell)
        text = plan.plan_text(args.grid, cells, out, args.reuse, cluster)
        print(text)
        return {"plan": text}
    if args.report_only:
        cells = [c for c in cells if plan.cell_status(os.path.join(out, c.name))[0] == "done"]
        if not cells:
            raise SystemExit(f"--report-only: no finished cell of grid {args.grid!r} under {out}")
    devices = _setup(args)
    if jax.process_count() > 1 and mjx_race.env.resolve_backend(args.backend) == "c":
        raise SystemExit(
            f"--backend {args.backend} runs MuJoCo's C engine here, in one process only: give a multi-host sweep --backend mjx"
        )
    os.makedirs(out, exist_ok=True)
    # one writer per grid folder (process 0 writes every file of a multi-process run); reading
    # finished cells back trains nothing and takes no claim
    writes = jax.process_index() == 0 and not args.report_only
    with claim.claimed(out) if writes else contextlib.nullcontext():
        return _train_and_report(args, cells, out, devices)


def _train_and_report(args, cells: list, out: str, devices) -> dict:
    show = not args.no_progress and jax.process_index() == 0
    if args.reuse:
        _reuse(cells, args.reuse, out, show)
    # each cell's policy evaluations right after it, while its checkpoint is surely there (a later
    # session's fresh machine has none); every process: reading a checkpoint back is collective in
    # a multi-host run (process 0 writes)
    try:
        if args.executor == "ray" and not args.report_only:  # --executor ray: run_cell in Ray tasks
            from sweeps import ray_executor

            finals = ray_executor.run_cells(
                cells, out, with_policy_evals, args.ray_address, args.ray_cpus_per_cell, show, desc=f"grid {args.grid}"
            )
        else:
            finals = [
                with_policy_evals(run_cell(cell, os.path.join(out, cell.name), show, devices), os.path.join(out, cell.name))
                for cell in tqdm(cells, desc=f"grid {args.grid}", unit="cell", disable=not show)
            ]
    except checkpoint.CheckpointUnreadable as err:  # its message says what to delete
        raise SystemExit(str(err)) from None
    return _report(args, out, finals) if jax.process_index() == 0 else {}


def _report(args, out: str, finals: list[CellResult]) -> dict:
    """Writes and prints the grid's report (and, for `table` and `ablation`, OUT/README.md)."""
    # a race video reads its checkpoint on process 0 alone: render it afterwards on one host
    videos = not args.no_video and jax.process_count() == 1
    whole = _cells(args, None)
    done = sum(plan.cell_status(os.path.join(out, c.name))[0] == "done" for c in whole)
    grid = GRIDS[args.grid]  # the report reads task by task, as the paper's table
    finals = sorted(finals, key=lambda f: (grid.tasks.index(f.task), grid.variants.index(f.variant)))
    paths = report.write_report(out, args.grid, finals, videos=videos, cells_done=(done, len(whole)))
    print(report.table_markdown(finals))
    print(f"\nreport: {paths['report']}\nplots: {', '.join(paths['plots'])}")
    if args.grid in FINDINGS_GRIDS:
        print(f"claims: {_findings(args)}")
    if any(parse(f.variant).mechanism for f in finals):  # against the plain cells of `table`
        paths["gap"] = gap.write_gap(out, os.path.join(args.out, "table"), finals)
        print(f"gap closed: {paths['gap']}")
    if args.grid == "long":  # against the plain cells of `table`, at their budget and at its end
        _under_trained_integrator(finals)
        paths["long"] = longrun.write_long(out, os.path.join(args.out, "table"), finals, len(whole))
        print(f"long run: {paths['long']}")
    if paths["videos"]:
        print(f"races: {', '.join(paths['videos'])}")
    return paths
