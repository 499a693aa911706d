"""Shared fixtures: one jitted (reset, step) pair per (task, N, competition), built once per worker.

Compiling an MJX world dominates the suite's time (20-90 s per program on 2 cores), so every test
of an env goes through the same two compiled functions; tests of one env share an xdist group.
(A fused reset-and-scan program compiles slower than the two.)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import pytest

import mjx_race

STEPS = 50  # T of every compiled rollout


class Compiled:
    def __init__(self, env: mjx_race.RaceEnv):
        self.env = env
        self.reset = jax.jit(env.reset)
        self.step = jax.jit(env.step)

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


def compiled(task: str, num_racers: int, competition: str = "relative") -> Compiled:
    return _compiled(task, num_racers, competition)


@functools.cache
def _compiled(task: str, num_racers: int, competition: str) -> Compiled:
    # cached on normalised arguments: f(t, 1) and f(t, 1, "relative") are one entry
    return Compiled(mjx_race.make(task, num_racers, competition))


@pytest.fixture(scope="session")
def get_compiled():
    return compiled


def at(states, t):
    """The state at step t of stacked states [T]."""
    return jax.tree.map(lambda x: x[t], states)
