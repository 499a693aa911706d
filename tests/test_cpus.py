"""`mjx_race.cpu_count`: the process's CPUs, capped by a scheduler's share ($MJX_RACE_CPUS)."""

import os

import mjx_race
from mjx_race import c_host


def test_the_cap_holds_below_the_affinity_and_never_raises_it(monkeypatch):
    mine = len(os.sched_getaffinity(0))
    monkeypatch.delenv(c_host.CPUS_ENV, raising=False)
    assert mjx_race.cpu_count() == mine
    monkeypatch.setenv(c_host.CPUS_ENV, "1")
    assert mjx_race.cpu_count() == 1
    monkeypatch.setenv(c_host.CPUS_ENV, str(mine + 7))
    assert mjx_race.cpu_count() == mine
