"""Reward scaling by the running standard deviation of the discounted return.

The scaling of CleanRL's and Stable-Baselines3's MuJoCo PPO (Gymnasium's `NormalizeReward`,
SB3's `VecNormalize(norm_reward=True)`): each racer carries its discounted return so far,
G <- gamma * G + r (zeroed where its episode ends); the learner sees r / sqrt(Var[G] + eps), with
Var[G] a running variance over every active racer's G. The mean is not subtracted (a reward's
sign is kept). Evaluation and the records' returns stay unscaled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ppo.networks import Normalizer

RETURN_EPS = 1e-8  # as NormalizeReward's epsilon


@struct.dataclass
class RewardScaler:
    returns: jax.Array  # [W, N] each racer's discounted return of its current episode
    stats: Normalizer  # running mean / variance of those returns, [1]

    @classmethod
    def create(cls, num_worlds: int, num_racers: int) -> "RewardScaler":
        return cls(jnp.zeros((num_worlds, num_racers)), Normalizer.create(1))


def scale_rewards(
    scaler: RewardScaler, reward: jax.Array, episode_end: jax.Array, active: jax.Array, gamma: float
) -> tuple[RewardScaler, jax.Array]:
    """(updated scaler, scaled rewards [T, W, N]) of a rollout's reward, episode_end and active
    [T, W, N]: the returns run through the rollout, the variance takes in every active step's
    return, and every reward is divided by the updated standard deviation."""
    reward = jnp.where(active, reward, 0.0)  # an inactive racer's reward is no sample

    def step(ret, x):
        r, end = x
        ret = gamma * ret + r
        return jnp.where(end, 0.0, ret), ret

    returns, seen = jax.lax.scan(step, scaler.returns, (reward, episode_end))
    stats = scaler.stats.update(seen.reshape(-1, 1), active.reshape(-1).astype(jnp.float32))
    return RewardScaler(returns, stats), reward / jnp.sqrt(stats.var[0] + RETURN_EPS)
