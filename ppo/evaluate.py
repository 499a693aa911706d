"""Deterministic evaluation: the mean action, one episode per world, alone or in the race."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ppo import networks
from ppo.train import Trainer, TrainState


@functools.partial(jax.jit, static_argnames=("trainer", "solo"))
def evaluate(trainer: Trainer, state: TrainState, key: jax.Array, solo: bool = True) -> dict:
    """Mean return, length and forward distance over `cfg.eval_episodes` first episodes.

    solo=True runs `env.eval_env()` (one racer, competitive part zero: the paper's number); with
    `separate` policies racer 0's parameters drive it. solo=False runs the training race and
    averages over racers.
    """
    env = trainer.env.eval_env() if solo else trainer.env
    cfg = trainer.cfg
    take_first = solo and trainer.separate
    pick = (lambda t: jax.tree.map(lambda x: x[:1], t)) if take_first else (lambda t: t)
    actor, normalizer = pick(state.actor), pick(state.normalizer)

    def act(obs):  # [E, N, D] -> [E, N, A]
        head = trainer.per_racer(trainer.actor_net.apply, actor, trainer._normalize(normalizer, obs))
        return networks.mode(cfg.distribution, head, env.action_low, env.action_high)

    def step(carry, _):
        env_state, finished, ret, length, dist = carry
        nxt = jax.vmap(env.step)(env_state, act(env_state.obs))
        live = ~finished[:, None] & nxt.active
        ret = ret + jnp.where(live, nxt.reward, 0.0)
        length = length + live.astype(jnp.int32)
        dist = jnp.where(live, nxt.episode.distance, dist)
        return (nxt, finished | nxt.done, ret, length, dist), None

    e, n = cfg.eval_episodes, env.num_racers
    start = jax.vmap(env.reset)(jax.random.split(key, e))
    zeros = jnp.zeros((e, n))
    carry = (start, jnp.zeros(e, bool), zeros, jnp.zeros((e, n), jnp.int32), zeros)
    (_, _, ret, length, dist), _ = jax.lax.scan(step, carry, None, length=env.task.episode_length)
    return dict(eval_return=ret.mean(), eval_length=length.mean(), eval_distance=dist.mean())
