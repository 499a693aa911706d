"""Generalised advantage estimation over race rollouts."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    episode_end: jax.Array,
    active: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Advantages and value targets, each [T, ...] like every input.

    Args:
      reward: r_t of each transition.
      value: V(s_t).
      next_value: V(s'_t), the critic on the observation that transition t led to (the state's
        `final_obs`, taken before any auto-reset), so that a truncated episode bootstraps on its
        true last state.
      terminated: the racer fell at t: no bootstrap.
      episode_end: the racer's episode ended at t (terminated, truncated, or its world reset):
        the recursion does not carry the next step's advantage across it.
      active: the transition counts; an inactive one gets advantage 0 and never leaks into
        another.
    """
    delta = reward + gamma * jnp.where(terminated, 0.0, next_value) - value
    carry_on = ~episode_end

    def backward(next_adv, xs):
        delta_t, carry_t, active_t = xs
        adv = delta_t + gamma * lam * jnp.where(carry_t, next_adv, 0.0)
        adv = jnp.where(active_t, adv, 0.0)
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(reward[0]), (delta, carry_on, active), reverse=True)
    return adv, jnp.where(active, adv + value, 0.0)
