"""Shared fixtures: one jitted (reset, step) pair per (task, N), built once per worker.

Compiling an MJX world dominates the suite's time (20-90 s per program on 2 cores), so every test
of an env goes through the same two compiled functions; tests of one env share an xdist group.
(A fused reset-and-scan program compiles slower than the two.)
"""

from __future__ import annotations

import functools
import os

# Two host devices, as `python -m sweep` shards over on a 2-core machine (set before JAX starts);
# programs not sharded on purpose run on the first.
from mjx_race.host_devices import HOST_DEVICES_FLAG, request_host_devices  # noqa: E402

TWO_DEVICES = f"{HOST_DEVICES_FLAG}=2"
request_host_devices(2, override=True)
# XLA's persistent cache: a second run of the suite on one machine skips XLA compilation (CI,
# from a clean clone, starts empty; keys include the program and the jax version).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "xla"))
# Loading from it, XLA logs a false "SIGILL" ERROR per program on an AVX-512 CPU (mjx_race/xla_log.py
# says why); pytest's capture of file descriptor 2 keeps those inside a failing test's report, and
# would undo at every test the filter that `python -m sweep` installs, so none is installed here.

import jax  # noqa: E402

# Two differently compiled programs of one float32 computation (another jit, wrapper or batch
# shape) are not promised the same bits: XLA compiles for the host's vector ISA, and FMA
# contraction there decides the last bit. Tests marked `cross_program` compare such programs to
# these tolerances; CI runs them again under a second target ISA (.ci/run).
F32_RTOL, F32_ATOL = 1e-6, 1e-6
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

import mjx_race  # noqa: E402

STEPS = 50  # T of every compiled rollout


class Compiled:
    """Jitted reset and step of one (task, N) world; the competition mode is data (env.reset's
    argument), so every mode runs the same two programs."""

    def __init__(self, env: mjx_race.Env, competition: str, programs=None):
        self.env, self.mode = env, mjx_race.COMPETITION_MODES.index(competition)
        self.reset_fn, self.step = programs or (jax.jit(env.reset), jax.jit(env.step))

    def reset(self, key):
        return self.reset_fn(key, self.mode)

    def rollout(self, key, actions=None, state=None):
        """(start state, states [T]) from a reset by `key`, or from `state` when given."""
        if actions is None:
            actions = jnp.zeros((STEPS, self.env.num_racers, self.env.action_size))
        start = self.reset(key) if state is None else state
        states, s = [], start
        for a in actions:
            s = self.step(s, a)
            states.append(s)
        return start, jax.tree.map(lambda *xs: jnp.stack(xs), *states)

    def step_from(self, state, actions=None):
        """States [T] after stepping `state` through actions (zeros by default)."""
        return self.rollout(None, actions, state)[1]


def compiled(task: str, num_racers: int, competition: str = "relative", backend: str = "mjx") -> Compiled:
    base = _compiled(task, num_racers, backend)
    return Compiled(base.env, competition, (base.reset_fn, base.step))


@functools.cache
def _compiled(task: str, num_racers: int, backend: str) -> Compiled:
    # the MJX world unless asked: `auto` would pick the C engine on this CPU
    return Compiled(mjx_race.make(task, num_racers, backend=backend), "relative")


@pytest.fixture(scope="session")
def get_compiled():
    return compiled


def at(states, t):
    """The state at step t of stacked states [T]."""
    return jax.tree.map(lambda x: x[t], states)


def pytest_collection_finish(session):
    """A test module that set XLA_FLAGS at import would change every later test's devices."""
    assert TWO_DEVICES in os.environ.get("XLA_FLAGS", ""), f"XLA_FLAGS changed at collection: {os.environ.get('XLA_FLAGS')!r}"


@pytest.fixture()
def few_resamples(monkeypatch):
    """Fewer resamples than the results pages draw, each from its fixed seed: the bootstrap CIs
    (rliable draws them one at a time) and the contrasts across tasks."""
    from sweeps import across, stats

    monkeypatch.setattr(stats, "BOOTSTRAP_RESAMPLES", 1_000)
    monkeypatch.setattr(across, "CONTRAST_RESAMPLES", 500)


@pytest.fixture()
def few_permutations(monkeypatch):
    """Permutation tests of two cells of 10 seeds by Monte Carlo (2,000 relabellings from the fixed
    seed) instead of exactly."""
    from sweeps import stats

    monkeypatch.setattr(stats, "PERMUTATION_RESAMPLES", 2_000)
