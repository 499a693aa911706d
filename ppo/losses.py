"""The PPO losses on a weighted batch (weight 0 for inactive racers' transitions)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked(x: jax.Array, weight: jax.Array) -> jax.Array:
    """x * weight where weight > 0, else 0: a row of weight 0 never injects NaN (NaN * 0 is NaN)."""
    return jnp.where(weight > 0, x * weight, 0.0)


def weighted_mean(x: jax.Array, weight: jax.Array) -> jax.Array:
    return jnp.sum(masked(x, weight)) / jnp.maximum(jnp.sum(weight), 1.0)


def policy_loss(
    log_prob: jax.Array, old_log_prob: jax.Array, advantage: jax.Array, weight: jax.Array, clip_eps
) -> tuple[jax.Array, jax.Array]:
    """Clipped surrogate loss -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] and the clip fraction."""
    ratio = jnp.exp(log_prob - old_log_prob)
    surrogate = jnp.minimum(ratio * advantage, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantage)
    clipped = (jnp.abs(ratio - 1) > clip_eps).astype(jnp.float32)
    return -weighted_mean(surrogate, weight), weighted_mean(clipped, weight)


def value_loss(value: jax.Array, target: jax.Array, weight: jax.Array) -> jax.Array:
    """0.5 E[(V - target)^2]."""
    return 0.5 * weighted_mean(jnp.square(value - target), weight)


def normalize(advantage: jax.Array, weight: jax.Array) -> jax.Array:
    mean = weighted_mean(advantage, weight)
    std = jnp.sqrt(weighted_mean(jnp.square(advantage - mean), weight))
    return (advantage - mean) / (std + 1e-8)
