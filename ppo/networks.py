"""Actor and critic MLPs, the policy distributions, and the running observation normaliser."""

from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppo.losses import masked

BETA_OFFSET = 1.0  # alpha, beta = 1 + softplus(.) keeps the Beta unimodal (Chou et al., 2017)
# A float32 Beta sample can round to exactly 0 or 1, where the density of a Beta with alpha, beta > 1
# is 0 (log-density -inf, a NaN ratio): samples are kept this far inside the unit interval.
BETA_EPS = 1e-6
OBS_CLIP = 10.0  # normalised observations are clipped to +-10 (as in most PPO baselines)
VAR_EPS = 1e-8
# `rival_obs="fixed_scale"` divides a rival's gap (m) and speed difference (m/s) by a physical
# scale (`PPOConfig.rival_x_scale`, `rival_v_scale`): an early race's gaps (centimetres) stay
# small, where the running normaliser would blow them up to unit variance.


class MLP(nn.Module):
    """tanh MLP with orthogonal initialisation; the last layer has no activation."""

    sizes: Sequence[int]
    out: int
    out_scale: float
    input_norm: str = "none"

    @nn.compact
    def __call__(self, x):
        if self.input_norm == "layernorm":  # a parameter only where asked: older trees read back
            x = nn.LayerNorm()(x)
        for size in self.sizes:
            x = nn.tanh(nn.Dense(size, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class Actor(nn.Module):
    """Gaussian: (mean [.., A], log_std [A]); Beta: (alpha, beta), each [.., A]."""

    sizes: Sequence[int]
    action_size: int
    distribution: str
    init_log_std: float
    input_norm: str = "none"

    @nn.compact
    def __call__(self, obs):
        if self.distribution == "beta":
            raw = MLP(self.sizes, 2 * self.action_size, 0.01, self.input_norm)(obs)
            alpha, beta = jnp.split(BETA_OFFSET + nn.softplus(raw), 2, axis=-1)
            return alpha, beta
        mean = MLP(self.sizes, self.action_size, 0.01, self.input_norm)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class Critic(nn.Module):
    sizes: Sequence[int]
    input_norm: str = "none"

    @nn.compact
    def __call__(self, obs):
        return MLP(self.sizes, 1, 1.0, self.input_norm)(obs)[..., 0]


class BoxBeta:
    """Independent Betas on the box [low, high] (per action dimension), alpha and beta [.., A].

    Sampling and log-probabilities work on the unit-interval value u = (a - low) / (high - low),
    clipped to [BETA_EPS, 1 - BETA_EPS] first, so that both stay finite at the box's bounds.
    """

    def __init__(self, alpha: jax.Array, beta: jax.Array, low: jax.Array, high: jax.Array):
        self.base = distrax.Independent(distrax.Beta(alpha, beta), 1)
        self.low, self.scale = low, high - low

    def _log_prob_unit(self, u: jax.Array) -> jax.Array:
        return self.base.log_prob(jnp.clip(u, BETA_EPS, 1 - BETA_EPS)) - jnp.sum(jnp.log(self.scale))

    def sample_and_log_prob(self, seed: jax.Array) -> tuple[jax.Array, jax.Array]:
        u = jnp.clip(self.base.sample(seed=seed), BETA_EPS, 1 - BETA_EPS)
        return self.low + self.scale * u, self._log_prob_unit(u)

    def log_prob(self, action: jax.Array) -> jax.Array:
        return self._log_prob_unit((action - self.low) / self.scale)


def distribution(kind: str, head: tuple[jax.Array, jax.Array], low: jax.Array, high: jax.Array):
    """The policy's action distribution from the actor head (`sample_and_log_prob`, `log_prob`)."""
    if kind == "beta":
        alpha, beta = head
        return BoxBeta(alpha, beta, low, high)
    mean, log_std = head
    return distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))


def deterministic_action(kind: str, head, low: jax.Array, high: jax.Array) -> jax.Array:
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
        w = weight[:, None]  # masked, not multiplied: a non-finite row of weight 0 must not leak in
        batch_mean = jnp.sum(masked(obs, w), 0) / safe
        batch_var = jnp.sum(masked(jnp.square(obs - batch_mean), w), 0) / safe
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * self.count * n / total
        return Normalizer(mean, m2 / total, total)

    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + VAR_EPS), -OBS_CLIP, OBS_CLIP)


def rival_scale(obs_slots: int, x_scale: float, v_scale: float) -> jax.Array:
    """[2 * obs_slots] the fixed scale of each competitive entry: [x gap, v gap] per slot."""
    return jnp.tile(jnp.array([x_scale, v_scale], jnp.float32), obs_slots)


def fixed_scale_rivals(obs: jax.Array, normed: jax.Array, scale: jax.Array) -> jax.Array:
    """`normed` (obs [..., D] as the normaliser gives it) with its last len(scale) entries, the
    competitive part (`rival_scale`), replaced by obs's own divided by `scale` and clipped to
    +-OBS_CLIP."""
    width = scale.shape[0]
    rivals = jnp.clip(obs[..., -width:] / scale, -OBS_CLIP, OBS_CLIP)
    return jnp.concatenate([normed[..., :-width], rivals], axis=-1)
