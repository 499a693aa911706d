"""Fault injection for the tests: a race whose chosen racer acts NaN at a chosen step."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ppo.train import WORLD_AXIS


class NaNAction:
    """Wraps a race env: racer `racer` of world `world` (of every seed) acts NaN at episode step
    `at`; everything else is the wrapped env's (which must put that racer out, unharmed)."""

    def __init__(self, env, world: int, racer: int, at: int):
        self.env, self.world, self.racer, self.at = env, world, racer, at

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, state, action):
        hit = (jax.lax.axis_index(WORLD_AXIS) == self.world) & (state.step_count == self.at)
        bad = jnp.where(hit, jnp.nan, action[self.racer])
        return self.env.step(state, action.at[self.racer].set(bad))
