"""`python -m sweep GRID --executor ray`: the grid's cells as Ray tasks on a cluster of CPU nodes.

The unit of work is a cell: its seeds are one vmapped program (`ppo.fit_seeds`; on the `c` backend
one program per device over its share of the seeds, `ppo.DeviceGroups`), so a cell on K CPUs
trains as it would on a K-core machine. Splitting a cell's seeds over tasks would give each group
its own checkpoints and records to merge, and buys nothing on nodes of 2 or more cores: a grid has
tens of cells, more than a modest cluster has nodes. Each task holds `cpus_per_cell` CPUs (by
default the largest divisor of the cell's seeds that the largest node has: one host device, and on
`c` one physics program, per CPU) and calls `runner.run_cell` in its worker, which sees that many
host devices: the numbers equal a local run's with `--devices K` bit for bit on the same machine
(two device counts are two programs, equal to float32 rounding only).

The output folder must be one filesystem every node sees at the same path: a worker writes its
cell's records, checkpoints and final record there, under a claim of the cell's folder
(`sweeps.claim`), and the driver reads them back, shows progress from them and runs the cells'
policy evaluations and the grid's report as the local executor does. A worker process or node that
dies mid-cell makes Ray run the task again (MAX_RETRIES), and the cell resumes from its newest
checkpoint (`run_cell`'s resume path): the grid ends with an uninterrupted run's numbers.

Ray is an optional extra (`pip install -e ".[ray]"`); docs/multi_host.md says how to start a
cluster (Slurm included) and when to use `--distributed` instead.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import socket
import uuid
import warnings
from typing import TYPE_CHECKING

from sweeps import watchdog  # plain Python: a worker imports JAX only after its devices are set

if TYPE_CHECKING:
    from tqdm.auto import tqdm

    from sweeps.records import CellResult

CONNECT_TIMEOUT_S = 15  # for the head of --ray-address to accept a TCP connection
INIT_TIMEOUT_S = 120  # for ray.init to connect (or start a local instance) once the head answers
CHECK_TIMEOUT_S = 180  # for every node to start a worker and read the driver's token file
EXIT_CODE = 2
MAX_RETRIES = 3  # runs of a task after its worker process or node died (each resumes the cell)
POLL_S = 2.0  # how often the driver reads the running cells' records for their progress bars
TOKEN_FILE = ".ray_shared_folder_check"
ATTEMPT_FILE = ".ray_task.json"  # beside a running cell's claim: the Ray task (and attempt) holding it


def _ray():
    try:
        import ray
    except ImportError:
        raise SystemExit('--executor ray needs Ray: pip install -e ".[ray]"') from None
    return ray


# ---------------------------------------------------------------- connecting to the cluster


def _check_reachable(address: str) -> None:
    """One line naming `address` if nothing accepts a TCP connection there within CONNECT_TIMEOUT_S
    (ray.init itself would keep retrying for a long time)."""
    if address == "auto" or ":" not in address:
        return  # `auto` reads the address of a cluster started on this node; ray.init says if none
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except ValueError:
        return  # not host:port: left to ray.init's own message
    except OSError as err:
        raise SystemExit(
            f"--ray-address {address}: no Ray cluster answers there within {CONNECT_TIMEOUT_S} s "
            f"({err.strerror or err}); start one (ray start --head) or pass its head's address "
            f"(docs/multi_host.md)"
        ) from None


@contextlib.contextmanager
def connected(address: str | None):
    """This process as a Ray driver for the block: connected to `address` (host:port of the head,
    `auto` for a cluster started on this node), or with none to a cluster started on this node if
    there is one, else a local instance of this machine's CPUs (shut down after the block). A
    process already connected (`ray.init` before, as the tests do) stays so. A cluster that cannot
    be reached is one line naming the address, within CONNECT_TIMEOUT_S + INIT_TIMEOUT_S."""
    ray = _ray()
    if ray.is_initialized():
        yield ray
        return
    where = address or "(a cluster of this node, else a local instance)"
    if address:
        _check_reachable(address)

    # ray.init blocks in C++ (nothing Python can interrupt): the watchdog exits with the one line
    message = (
        f"--ray-address {where}: ray.init did not connect within {INIT_TIMEOUT_S} s; "
        f"check that a Ray head of this Ray version runs there"
    )
    with watchdog.exit_after(INIT_TIMEOUT_S, message, EXIT_CODE):
        try:
            with warnings.catch_warnings():  # Ray starts its daemons by fork and exec: JAX's fork warning is moot
                warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
                ray.init(address=address, log_to_driver=True)
        except Exception as err:  # ConnectionError, AuthenticationError, ...: their first line says why
            reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise SystemExit(f"--ray-address {where}: could not connect ({reason})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def nodes(ray) -> list[dict]:
    """The cluster's alive nodes that have CPUs: {id, ip, cpus}."""
    return [
        {"id": n["NodeID"], "ip": n["NodeManagerAddress"], "cpus": int(n["Resources"].get("CPU", 0))}
        for n in ray.nodes()
        if n["Alive"] and n["Resources"].get("CPU", 0) >= 1
    ]


def cpus_for(cells: list, found: list[dict], asked: int | None) -> int:
    """CPUs each cell's task holds: `asked`, or the largest divisor of the cells' seeds that the
    largest node has (one device per CPU, and the devices divide the seeds: `ppo.DeviceGroups`)."""
    largest = max((n["cpus"] for n in found), default=0)
    if largest < 1:
        raise SystemExit("--executor ray: the Ray cluster has no node with a CPU")
    if asked is not None:
        if not 1 <= asked <= largest:
            raise SystemExit(f"--ray-cpus-per-cell must be in 1..{largest} (the CPUs of the cluster's largest node), got {asked}")
        return asked
    seeds = min(c.seeds for c in cells) if cells else 1
    return max(k for k in range(1, min(seeds, largest) + 1) if all(c.seeds % k == 0 for c in cells))


def slots(found: list[dict], cpus: int) -> int:
    """Cells that train at once on the cluster, `cpus` CPUs each."""
    return sum(n["cpus"] // cpus for n in found)


def cluster_for_plan(cells: list, address: str | None, asked: int | None) -> dict:
    """The cluster's resources as `plan.plan_text` prices a grid for: {nodes, cpus, cpus_per_cell, slots}."""
    with connected(address) as ray:
        found = nodes(ray)
    k = cpus_for(cells, found, asked)
    return {"nodes": len(found), "cpus": sum(n["cpus"] for n in found), "cpus_per_cell": k, "slots": slots(found, k)}


# ---------------------------------------------------------------- the shared folder


def _read_token(path: str) -> tuple[str, str | None]:
    """In a task on one node: (host, the token file's text, or None if this node cannot read it)."""
    try:
        with open(path) as f:
            return socket.gethostname(), f.read()
    except OSError:
        return socket.gethostname(), None


def check_shared_folder(ray, out: str, found: list[dict]) -> None:
    """Writes a token file into `out`; one task on each node must read it back (else one line
    naming the node: the output folder must be on a filesystem every node sees)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token, path = uuid.uuid4().hex, os.path.join(out, TOKEN_FILE)
    with open(path, "w") as f:
        f.write(token)
    reader = ray.remote(num_cpus=0, max_retries=0)(_read_token)
    try:
        refs = {
            reader.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["id"], soft=False)).remote(path): n for n in found
        }
        ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=CHECK_TIMEOUT_S)
        if late:
            node = refs[late[0]]
            raise SystemExit(
                f"--executor ray: node {node['ip']} ({node['id'][:8]}) did not start a worker within "
                f"{CHECK_TIMEOUT_S} s to check it sees {out}"
            )
        for ref in ready:
            node = refs[ref]
            try:
                host, seen = ray.get(ref)
            except Exception as err:  # its worker could not import this code, say
                reason = (str(err).strip().splitlines() or [type(err).__name__])[-1]
                raise SystemExit(
                    f"--executor ray: node {node['ip']} could not run the check of {out}: {reason} "
                    f"(every node needs this checkout installed at the same path)"
                ) from None
            if seen != token:
                raise SystemExit(
                    f"--executor ray: node {node['ip']} (host {host}) cannot read {path}, which the driver "
                    f"wrote: --out must be on a filesystem every node sees at the same path"
                )
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


# ---------------------------------------------------------------- in the worker


def _worker_devices(cpus: int) -> tuple:
    """This worker process's JAX as `python -m sweep` sets it up (sweep.py, cli._setup), with one
    host device per CPU of its task; before JAX's first use in the process (a worker reused by
    the next task of the same shape already has that count)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from mjx_race.host_devices import request_host_devices

    request_host_devices(cpus, override=True)
    import jax

    from mjx_race import xla_log
    from ppo.compile_cache import use_compile_cache

    xla_log.drop_cache_false_alarms()
    use_compile_cache()
    devices = jax.devices()
    if devices[0].platform == "cpu" and len(devices) != cpus:
        raise RuntimeError(
            f"this Ray worker's JAX shows {len(devices)} CPU devices, not the task's {cpus}: "
            f"its XLA started before the task set XLA_FLAGS"
        )
    _hold_cpus(cpus)
    return tuple(devices[:cpus])


def _hold_cpus(cpus: int) -> None:
    """MuJoCo's threads (`c` physics) per CPU of the task, not of the node: `mjx_race.cpu_count()`
    is the process's CPU affinity, which Ray leaves at every CPU of the node, so K cells side by side
    would each start a thread per node CPU. The thread count changes the speed, not the numbers."""
    from mjx_race import c_host

    os.environ[c_host.CPUS_ENV] = str(cpus)


def _read_json(path: str) -> dict | None:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def _cell_claimed(folder: str, task: str, node: str):
    """The cell's folder claimed for this task (`claim.claimed`). A claim left by an earlier attempt
    of this very task on another host (Ray ran it again: that worker or node is gone) is released
    first; a claim of this host whose process is gone is taken over by `claim` itself."""
    from sweeps import claim

    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, ATTEMPT_FILE)
    held, earlier = claim.holder_of(folder), _read_json(path)
    if (
        held is not None
        and earlier is not None
        and earlier.get("task") == task
        and held.host != socket.gethostname()
        and [held.host, held.pid] == [earlier.get("host"), earlier.get("pid")]
    ):
        print(
            f"{folder}: taking over the claim of {held.describe()}, an earlier attempt of this Ray task "
            f"(Ray ran it again: that worker or node is gone)"
        )
        claim.release(folder, held)
    with claim.claimed(folder) as mine:
        with open(path, "w") as f:
            json.dump({"task": task, "node": node, "host": mine.host, "pid": mine.pid}, f)
        try:
            yield
        finally:
            if (_read_json(path) or {}).get("pid") == mine.pid:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)


def train_cell(cell_bytes: bytes, folder: str, cpus: int) -> tuple[dict, str, str]:
    """The Ray task: `runner.run_cell` of the pickled cell into `folder` on `cpus` host devices;
    returns (its final record, the node's id, the node's address). The cell comes pickled so
    that nothing of JAX is imported before `_worker_devices` sets the device count."""
    import ray

    devices = _worker_devices(cpus)
    from sweeps import runner

    cell = pickle.loads(cell_bytes)
    context = ray.get_runtime_context()
    task_id = context.get_task_id()
    if task_id is None:  # Ray gives every task an id; only a driver or an actor's process has none
        raise RuntimeError("train_cell runs as a Ray task (ray_executor's remote function)")
    with _cell_claimed(folder, task_id, context.get_node_id()):
        final = runner.run_cell(cell, folder, progress=False, devices=devices)
    return final, context.get_node_id(), ray.util.get_node_ip_address()


# ---------------------------------------------------------------- the driver


def _updates_done(folder: str) -> int:
    """Updates a running cell has recorded: the `update` of the last line of its `evals.jsonl`
    (read from the file's end: a few KB however long the run)."""
    try:
        with open(os.path.join(folder, "evals.jsonl"), "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 8192))
            lines = f.read().splitlines()
        return int(json.loads(lines[-1])["update"]) if lines else 0
    except (OSError, ValueError, KeyError, IndexError):
        return 0


class _Progress:
    """The driver's bars: cells done, and one per running cell (claimed by its worker) with the
    updates its records show."""

    def __init__(self, cells: list, out: str, desc: str, show: bool):
        from tqdm.auto import tqdm

        self.tqdm, self.out, self.show = tqdm, out, show
        self.bar = tqdm(total=len(cells), desc=desc, unit="cell", disable=not show)
        self.running: dict[str, tqdm] = {}

    def poll(self, pending: list) -> None:
        if not self.show:
            return
        from sweeps import claim

        for cell in pending:
            folder = os.path.join(self.out, cell.name)
            bar = self.running.get(cell.name)
            if bar is None and claim.holder_of(folder) is not None:
                bar = self.running[cell.name] = self.tqdm(
                    total=cell.cfg.num_updates, desc=cell.name, unit="update", leave=False, position=len(self.running)
                )
            if bar is not None:
                bar.n = _updates_done(folder)
                bar.refresh()

    def done(self, cell, line: str) -> None:
        bar = self.running.pop(cell.name, None)
        if bar is not None:
            bar.close()
        if self.show:
            self.tqdm.write(line)
        self.bar.update(1)

    def close(self) -> None:
        for bar in self.running.values():
            bar.close()
        self.bar.close()


def _raise_from(err: Exception, cell) -> None:
    """A failed task's error as the local executor would raise it: the worker's own exception
    where `cli` has a one-line message for it, else one line naming the cell."""
    from ppo import checkpoint
    from sweeps import claim
    from sweeps.runner import SettingsDiffer

    cause = getattr(err, "cause", None)
    if isinstance(cause, (SettingsDiffer, claim.FolderClaimed, checkpoint.CheckpointUnreadable)):
        raise cause from None
    if cause is not None:
        raise err
    reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
    raise SystemExit(
        f"{cell.name}: its Ray task failed ({reason}) after {MAX_RETRIES} retries; run the command "
        f"again to resume it from its newest checkpoint"
    ) from None


def run_cells(
    cells: list,
    out: str,
    evaluate,
    address: str | None = None,
    cpus_per_cell: int | None = None,
    show: bool = True,
    desc: str = "grid",
) -> list[CellResult]:
    """`runner.run_cell` of each cell of `cells` into OUT/CELL as a Ray task, then on the driver
    `evaluate(final, folder)` (`cli.with_policy_evals`) of each as it ends; returns those finals in
    the order of `cells`. Finished cells are read back without a task."""
    from sweeps.runner import finished_final

    out = os.path.abspath(out)  # a worker's working directory is its own
    with connected(address) as ray:
        found = nodes(ray)
        cpus = cpus_for(cells, found, cpus_per_cell)
        check_shared_folder(ray, out, found)
        task = ray.remote(num_cpus=cpus, max_retries=MAX_RETRIES, retry_exceptions=False)(train_cell)
        folders = {c.name: os.path.join(out, c.name) for c in cells}
        finals, refs = {}, {}
        progress = _Progress(cells, out, desc, show)
        try:
            for cell in cells:
                final = finished_final(cell, folders[cell.name])
                if final is not None:
                    finals[cell.name] = evaluate(final, folders[cell.name])
                    progress.done(cell, f"{cell.name}: done already")
                else:
                    refs[task.remote(pickle.dumps(cell), folders[cell.name], cpus)] = cell
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
                for ref in ready:
                    cell = refs.pop(ref)
                    try:
                        final, node, ip = ray.get(ref)
                    except Exception as err:
                        _raise_from(err, cell)
                    finals[cell.name] = evaluate(final, folders[cell.name])
                    progress.done(cell, f"{cell.name}: trained on node {ip} ({node[:8]})")
                progress.poll(list(refs.values()))
        finally:
            for ref in refs:  # an error or Ctrl-C: the running tasks stop and release their claims
                ray.cancel(ref)
            progress.close()
    return [finals[c.name] for c in cells]
