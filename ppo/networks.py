"""Actor and critic MLPs, the policy distributions, and the running observation normaliser."""

from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

BETA_OFFSET = 1.0  # alpha, beta = 1 + softplus(.) keeps the Beta unimodal (Chou et al., 2017)
OBS_CLIP = 10.0  # normalised observations are clipped to +-10 (as in most PPO baselines)
VAR_EPS = 1e-8


class MLP(nn.Module):
    """tanh MLP with orthogonal initialisation; the last layer has no activation."""

    sizes: Sequence[int]
    out: int
    out_scale: float

    @nn.compact
    def __call__(self, x):
        for size in self.sizes:
            x = nn.tanh(nn.Dense(size, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class Actor(nn.Module):
    """Gaussian: (mean [.., A], log_std [A]); Beta: (alpha, beta), each [.., A]."""

    sizes: Sequence[int]
    action_size: int
    distribution: str
    init_log_std: float

    @nn.compact
    def __call__(self, obs):
        if self.distribution == "beta":
            raw = MLP(self.sizes, 2 * self.action_size, 0.01)(obs)
            alpha, beta = jnp.split(BETA_OFFSET + nn.softplus(raw), 2, axis=-1)
            return alpha, beta
        mean = MLP(self.sizes, self.action_size, 0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class Critic(nn.Module):
    sizes: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.sizes, 1, 1.0)(obs)[..., 0]


def distribution(kind: str, head, low: jax.Array, high: jax.Array) -> distrax.Distribution:
    """The policy's action distribution from the actor head; a Beta lives on [low, high]."""
    if kind == "beta":
        alpha, beta = head
        box = distrax.Block(distrax.ScalarAffine(shift=low, scale=high - low), ndims=1)
        return distrax.Transformed(distrax.Independent(distrax.Beta(alpha, beta), 1), box)
    mean, log_std = head
    return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))


def mode(kind: str, head, low: jax.Array, high: jax.Array) -> jax.Array:
    """The deterministic action of evaluation: the Gaussian's mean, the Beta's mean in the box."""
    if kind == "beta":
        alpha, beta = head
        return low + (high - low) * alpha / (alpha + beta)
    return head[0]


def entropy(kind: str, head, low: jax.Array, high: jax.Array) -> jax.Array:
    if kind == "beta":
        alpha, beta = head
        base = distrax.Independent(distrax.Beta(alpha, beta), 1).entropy()
        return base + jnp.sum(jnp.log(high - low))
    return distribution(kind, head, low, high).entropy()


@struct.dataclass
class Normalizer:
    """Running mean and variance of observations [obs_size] (Chan et al.'s parallel update)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> "Normalizer":
        return cls(jnp.zeros(size), jnp.ones(size), jnp.array(VAR_EPS))

    def update(self, obs: jax.Array, weight: jax.Array) -> "Normalizer":
        """Adds the rows of obs [B, obs_size] with weights [B] (0 for inactive racers)."""
        n = jnp.sum(weight)
        safe = jnp.maximum(n, 1.0)
        batch_mean = jnp.sum(obs * weight[:, None], 0) / safe
        batch_var = jnp.sum(jnp.square(obs - batch_mean) * weight[:, None], 0) / safe
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * self.count * n / total
        return Normalizer(mean, m2 / total, total)

    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + VAR_EPS), -OBS_CLIP, OBS_CLIP)
