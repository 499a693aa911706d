"""`python -m sweep --executor ray` (sweeps/ray_executor.py) on Ray clusters started here: the smoke
grid equals a local run of the same device count bit for bit, on one node and on two (`ray start`
twice on localhost); a worker killed mid-cell is retried and resumes to the same numbers; an
unreachable address is one line; a cell's claim keeps a second writer out."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import pytest

ray = pytest.importorskip("ray", reason="Ray is the optional extra [ray] (CI installs it with [test])")

from ppo import checkpoint  # noqa: E402
from sweeps import claim, cli, plan, ray_executor  # noqa: E402
from sweeps.records import read_metrics  # noqa: E402

pytestmark = pytest.mark.xdist_group("ray")  # one Ray cluster at a time on 2 cores

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VOLATILE = ("wall_s", "compile_s", "steps_per_second")  # timings: differ between any two runs (tests/test_sweep.py)
SMOKE = ["smoke", "--no-progress", "--no-video"]
KILLED = "MultiHopper__2A-Sh-Decent"
LONGER = ["--only", KILLED, "--set", "total_env_steps=1536"]  # 12 updates of one checkpoint each
PROCESS_TIMEOUT_S = 420
KILL_TIMEOUT_S = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stable(record):
    if isinstance(record, dict):
        return {k: _stable(v) for k, v in record.items() if k not in VOLATILE}
    if isinstance(record, list):
        return [_stable(r) for r in record]
    return record


def _json(path) -> dict:
    with open(path) as f:
        return json.load(f)


def _jsonl(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f]


def _assert_same_grid(ours, theirs, cells) -> None:
    """Every record of every cell, its evaluations and the summary equal, timings aside."""
    for cell in cells:
        a, b = (read_metrics(os.path.join(d, cell)) for d in (ours, theirs))
        assert len(a) == len(b) and _stable(a) == _stable(b), (cell, "metrics")
        a, b = (_jsonl(os.path.join(d, cell, "evals.jsonl")) for d in (ours, theirs))
        assert len(a) == len(b) and _stable(a) == _stable(b), (cell, "evals.jsonl")
        for name in ("final.json", "settings.json", "gym_eval.json", "race_eval.json"):
            if os.path.exists(os.path.join(theirs, cell, name)):
                a, b = (_json(os.path.join(d, cell, name)) for d in (ours, theirs))
                assert _stable(a) == _stable(b), (cell, name)
        assert not os.path.exists(os.path.join(ours, cell, claim.CLAIM_FILE))
        assert not os.path.exists(os.path.join(ours, cell, ray_executor.ATTEMPT_FILE))
    if os.path.exists(os.path.join(theirs, "summary.csv")):
        a, b = (_summary(os.path.join(d, "summary.csv")) for d in (ours, theirs))
        assert a == b


def _summary(path) -> list[dict]:
    with open(path) as f:
        return [_stable(row) for row in csv.DictReader(f)]


def _smoke_cells() -> list[str]:
    return [c.name for c in cli.cells_of("smoke", "cpu", None, None)]


@pytest.fixture(scope="module")
def local_smoke(tmp_path_factory):
    """The smoke grid run locally, its 2 seeds over the suite's 2 host devices (conftest)."""
    out = tmp_path_factory.mktemp("local")
    cli.main([*SMOKE, "--out", str(out)])
    return out / "smoke"


@pytest.fixture(scope="module")
def one_node():
    """A local Ray instance of 2 CPUs, this process its driver."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.mark.slow
def test_the_smoke_grid_through_ray_equals_a_local_run(one_node, local_smoke, tmp_path):
    """Each cell a task of 2 CPUs (the default: the largest divisor of 2 seeds a node has), so
    its worker shows 2 host devices, as the local run did: the same programs, the same bits."""
    started = time.perf_counter()
    cli.main([*SMOKE, "--out", str(tmp_path), "--executor", "ray"])
    print(f"smoke grid through Ray: {time.perf_counter() - started:.1f} s")
    _assert_same_grid(str(tmp_path / "smoke"), str(local_smoke), _smoke_cells())
    finals = [_json(tmp_path / "smoke" / c / "final.json") for c in _smoke_cells()]
    assert all(f["platform"]["devices"] == 2 for f in finals)
    assert not os.path.exists(tmp_path / "smoke" / ray_executor.TOKEN_FILE)


@pytest.mark.slow
def test_plan_prices_the_grid_for_the_clusters_cpus(one_node, local_smoke, capsys):
    text = cli.main(["smoke", "--out", str(local_smoke.parent), "--plan", "--executor", "ray"])["plan"]
    assert "on the Ray cluster (1 node, 2 CPUs: 1 cell at once, 2 CPUs each): about 0.0 h left" in text
    assert plan.parallel_hours([3.0, 1.0, 1.0, 1.0], 2) == 3.0  # 3 | 1+1+1
    assert plan.parallel_hours([1.0] * 5, 2) == 3.0 and plan.parallel_hours([1.0] * 5, 5) == 1.0
    assert plan.parallel_hours([1.0, None], 2) is None


@pytest.mark.slow
def test_a_worker_killed_mid_cell_is_retried_and_resumes_to_the_same_numbers(one_node, tmp_path):
    """SIGKILL to the worker process training a cell (the pid its claim names) once it has a
    checkpoint: Ray runs the task again, which resumes from the newest checkpoint (the records
    before it are kept, timings included) and ends with the uninterrupted run's numbers."""
    cli.main([*SMOKE, *LONGER, "--out", str(tmp_path / "local")])
    folder = tmp_path / "ray" / "smoke" / KILLED
    failed = []

    def drive():
        try:
            cli.main([*SMOKE, *LONGER, "--out", str(tmp_path / "ray"), "--executor", "ray"])
        except BaseException as err:  # noqa: BLE001 - reported by the test's thread
            failed.append(err)

    driver = threading.Thread(target=drive)
    driver.start()
    deadline, latest = time.monotonic() + KILL_TIMEOUT_S, None
    while time.monotonic() < deadline and driver.is_alive():
        latest = checkpoint.latest(str(folder / "ckpt")) if folder.exists() else None
        holder = claim.holder_of(str(folder))
        if latest and holder:
            break
        time.sleep(0.02)
    assert latest and holder and not (folder / "final.json").exists(), f"no checkpoint to kill at ({failed})"
    kept = [r for r in _jsonl(folder / "evals.jsonl") if r["update"] <= checkpoint.update_of(latest)]
    assert holder.pid != os.getpid()
    os.kill(holder.pid, signal.SIGKILL)
    driver.join(KILL_TIMEOUT_S)
    assert not driver.is_alive() and not failed, failed
    _assert_same_grid(str(tmp_path / "ray" / "smoke"), str(tmp_path / "local" / "smoke"), [KILLED])
    assert kept and _jsonl(folder / "evals.jsonl")[: len(kept)] == kept, "the retry did not resume"
    assert 0 < len(kept) < len(_jsonl(folder / "evals.jsonl"))


@pytest.mark.slow
def test_a_cell_another_live_process_writes_stops_the_grid_with_one_line(one_node, tmp_path):
    """The worker's claim of its cell meets a live holder (a process of this host): the task is not
    retried, and the driver exits with the claim's one line naming the folder and the holder."""
    cell = tmp_path / "smoke" / KILLED
    cell.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        with open(cell / claim.CLAIM_FILE, "w") as f:
            json.dump(dataclasses.asdict(dataclasses.replace(claim.me(), pid=holder.pid, started=None)), f)
        with pytest.raises(SystemExit) as err:
            cli.main([*SMOKE, "--only", KILLED, "--out", str(tmp_path), "--executor", "ray"])
    finally:
        holder.kill()
        holder.wait()
    message = str(err.value)
    assert message.startswith(f"python -m sweep smoke: {cell} is being written by process {holder.pid}"), message
    assert "\n" not in message and not (cell / "final.json").exists()


@pytest.fixture
def two_nodes():
    """A head and a second node on localhost (`ray start` each, 1 CPU and its own temporary
    folder: a short path, as its sockets' must be under 108 bytes), each in its own process
    group, killed at the end."""
    if ray.is_initialized():
        ray.shutdown()  # this process drives the one-node cluster: the command below drives this one
    port, groups, short = _free_port(), [], tempfile.mkdtemp(prefix="ray-")
    env = dict(os.environ, RAY_AUTH_MODE="disabled")  # this test's cluster only: no token file needed
    binary = os.path.join(os.path.dirname(sys.executable), "ray")
    common = ["--num-cpus=1", "--disable-usage-stats", "--dashboard-agent-listen-port=0"]
    nodes = [
        ["--head", f"--port={port}", "--include-dashboard=false", f"--ray-client-server-port={_free_port()}"],
        [f"--address=127.0.0.1:{port}"],
    ]
    try:
        for i, args in enumerate(nodes):
            temp = os.path.join(short, f"node{i}")
            os.mkdir(temp)
            start = subprocess.Popen(
                [binary, "start", *args, *common, f"--temp-dir={temp}"],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )
            groups.append(start.pid)
            text = start.communicate(timeout=PROCESS_TIMEOUT_S)[0]
            assert start.returncode == 0, text[-3000:]
        yield f"127.0.0.1:{port}", env
    finally:
        for group in reversed(groups):
            _kill_group(group)
        shutil.rmtree(short, ignore_errors=True)


def _kill_group(group: int) -> None:
    """Ends the processes of one node (its `ray start`'s process group): SIGTERM, then SIGKILL."""
    for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(group, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                os.killpg(group, 0)
            except ProcessLookupError:
                return
            time.sleep(0.2)


@pytest.mark.slow
def test_the_smoke_grid_on_two_nodes_equals_a_local_run_of_one_device(two_nodes, tmp_path):
    """`python -m sweep smoke --executor ray --ray-address HEAD`: one cell on each 1-CPU node,
    each worker with one host device (and one MuJoCo thread), equal to a local run with
    `--devices 1` (its 2 seeds in one program: another program than 2 devices' one seed each,
    which agrees to float32 rounding only)."""
    address, env = two_nodes
    cli.main([*SMOKE, "--out", str(tmp_path / "local"), "--devices", "1"])
    started = time.perf_counter()
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "sweep",
            "smoke",
            "--no-video",
            "--out",
            str(tmp_path / "ray"),
            "--executor",
            "ray",
            "--ray-address",
            address,
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=PROCESS_TIMEOUT_S,
    )
    print(f"smoke grid on two nodes: {time.perf_counter() - started:.1f} s")
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]
    nodes = re.findall(r"trained on node \S+ \((\w+)\)", run.stdout + run.stderr)
    assert len(nodes) == 2 and len(set(nodes)) == 2, "one cell on each node"
    _assert_same_grid(str(tmp_path / "ray" / "smoke"), str(tmp_path / "local" / "smoke"), _smoke_cells())


def test_an_unreachable_address_is_one_line_naming_it(tmp_path):
    """A port nothing listens on: refused at once (an address no packet reaches: after
    CONNECT_TIMEOUT_S)."""
    if ray.is_initialized():
        ray.shutdown()  # a connected driver would use its cluster
    address = f"127.0.0.1:{_free_port()}"
    started = time.perf_counter()
    with pytest.raises(SystemExit) as err:
        cli.main([*SMOKE, "--out", str(tmp_path), "--executor", "ray", "--ray-address", address])
    assert time.perf_counter() - started < ray_executor.CONNECT_TIMEOUT_S
    message = str(err.value)
    assert message.startswith(f"--ray-address {address}: no Ray cluster answers there") and "\n" not in message
    assert claim.holder_of(str(tmp_path / "smoke")) is None  # the grid's claim released


HANG = """
import sys
import tempfile
from sweeps import cli, ray_executor
ray_executor.INIT_TIMEOUT_S = 5
cli.main(["smoke", "--no-progress", "--out", sys.argv[1], "--executor", "ray", "--ray-address", sys.argv[2]])
"""


@pytest.mark.slow
def test_an_address_that_answers_but_is_no_ray_head_is_one_line_in_bounded_time(tmp_path):
    """A port that accepts connections and says nothing: ray.init would wait on (in C++, beyond
    Python's reach); the watchdog exits after INIT_TIMEOUT_S (5 s here) with one line naming it."""
    with socket.socket() as server:
        server.bind(("0.0.0.0", 0))  # Ray dials the node's own address for 127.0.0.1
        server.listen(64)
        address = f"127.0.0.1:{server.getsockname()[1]}"
        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        run = subprocess.run(
            [sys.executable, "-c", HANG, str(tmp_path), address],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=PROCESS_TIMEOUT_S,
        )
    assert run.returncode == ray_executor.EXIT_CODE, run.stderr[-3000:]
    ours = [line for line in run.stderr.splitlines() if line.startswith("--ray-address")]
    assert ours == [
        f"--ray-address {address}: ray.init did not connect within 5 s; check that a Ray head of this Ray version runs there"
    ], run.stderr[-3000:]


# ---------------------------------------------------------------- the cell's claim (no cluster)


def test_a_cells_claim_keeps_a_second_writer_out_and_an_earlier_attempt_is_taken_over(tmp_path, capsys):
    folder = str(tmp_path / "cell")
    with ray_executor._cell_claimed(folder, "task-a", "node-a"):
        attempt = _json(os.path.join(folder, ray_executor.ATTEMPT_FILE))
        assert attempt["task"] == "task-a" and attempt["pid"] == os.getpid()
        with pytest.raises(claim.FolderClaimed, match=f"{folder} is being written by process {os.getpid()}"):
            with ray_executor._cell_claimed(folder, "task-b", "node-a"):
                pass
    assert os.listdir(folder) == []
    # a node that died: its claim and attempt file stay, naming another host
    gone = dataclasses.replace(claim.me(), host="dead-node", pid=12345)
    with open(os.path.join(folder, claim.CLAIM_FILE), "w") as f:
        json.dump(dataclasses.asdict(gone), f)
    with open(os.path.join(folder, ray_executor.ATTEMPT_FILE), "w") as f:
        json.dump({"task": "task-a", "node": "node-b", "host": "dead-node", "pid": 12345}, f)
    with pytest.raises(claim.FolderClaimed, match="dead-node"):  # another task: it may still run there
        with ray_executor._cell_claimed(folder, "task-c", "node-a"):
            pass
    with ray_executor._cell_claimed(folder, "task-a", "node-a"):  # Ray's retry of that very task
        assert claim.holder_of(folder).pid == os.getpid()
    assert "an earlier attempt of this Ray task" in capsys.readouterr().out
    assert os.listdir(folder) == []
