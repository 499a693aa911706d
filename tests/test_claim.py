"""One writer per output folder (sweeps/claim.py): refusal, stale take-over, release."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from sweeps import claim, cli


def _write_claim(folder, holder: claim.Holder) -> None:
    with open(os.path.join(folder, claim.CLAIM_FILE), "w") as f:
        json.dump(dataclasses.asdict(holder), f)


def _last_pid() -> int:
    """The pid of a process that has ended."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture
def sleeper():
    """A live process of this host that is not the test's own."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield child
    child.kill()
    child.wait()


def test_a_claim_refuses_a_second_writer_and_is_released(tmp_path):
    with claim.claimed(str(tmp_path)) as mine:
        assert claim.holder_of(str(tmp_path)) == mine and mine.pid == os.getpid()
        with pytest.raises(claim.FolderClaimed, match=f"{tmp_path} is being written by process {os.getpid()}"):
            claim.acquire(str(tmp_path))
    assert claim.holder_of(str(tmp_path)) is None
    assert os.listdir(tmp_path) == []  # no temporary file left behind


def test_a_stale_claim_is_taken_over_with_a_line(tmp_path):
    gone = dataclasses.replace(claim.me(), pid=_last_pid())
    _write_claim(tmp_path, gone)
    said = []
    mine = claim.acquire(str(tmp_path), said.append)
    assert claim.holder_of(str(tmp_path)) == mine
    assert len(said) == 1 and f"process {gone.pid}" in said[0] and "gone" in said[0]


def test_a_reused_pid_is_stale_and_another_hosts_claim_is_held(tmp_path, sleeper):
    reused = dataclasses.replace(claim.me(), pid=sleeper.pid, started="0")  # alive, started at another time
    _write_claim(tmp_path, reused)
    claim.acquire(str(tmp_path), lambda line: None)
    elsewhere = dataclasses.replace(claim.me(), host="another-node", pid=sleeper.pid)
    _write_claim(tmp_path, elsewhere)
    with pytest.raises(claim.FolderClaimed, match="another-node.*delete .*claim.json"):
        claim.acquire(str(tmp_path))


def test_release_leaves_a_claim_taken_over_by_another_run(tmp_path, sleeper):
    mine = claim.acquire(str(tmp_path))
    theirs = dataclasses.replace(claim.me(), pid=sleeper.pid, started=claim._start_ticks(sleeper.pid))
    _write_claim(tmp_path, theirs)
    claim.release(str(tmp_path), mine)
    assert claim.holder_of(str(tmp_path)) == theirs


def test_a_sweep_on_a_claimed_folder_exits_with_one_line_and_report_only_reads(tmp_path, sleeper):
    out = tmp_path / "smoke"
    out.mkdir()
    _write_claim(out, dataclasses.replace(claim.me(), pid=sleeper.pid, started=claim._start_ticks(sleeper.pid)))
    with pytest.raises(SystemExit) as refused:
        cli.main(["smoke", "--out", str(tmp_path), "--no-progress"])
    line = str(refused.value)
    assert "\n" not in line and str(out) in line and f"process {sleeper.pid}" in line
    with pytest.raises(SystemExit, match="--report-only: no finished cell"):  # reading takes no claim
        cli.main(["smoke", "--out", str(tmp_path), "--report-only", "--no-progress"])
