"""Deterministic evaluation: the mean action, one episode per world, alone or in the race."""

from __future__ import annotations

import functools
from typing import Protocol

import jax
import jax.numpy as jnp

from ppo import networks
from ppo.train import Trainer, TrainState


class ActorParams(Protocol):
    """What `policy_action` reads of a state: a `TrainState`, or a policy file's `PolicyParams`."""

    @property
    def actor(self) -> dict: ...

    @property
    def normalizer(self) -> networks.Normalizer: ...


def policy_action(trainer: Trainer, state: ActorParams, obs: jax.Array, first_only: bool = False, racer: int | jax.Array = 0):
    """The deterministic action (the distribution's mode) for obs [..., N, D] -> [..., N, A].

    With `separate` policies racer i's parameters act for racer i; `first_only` keeps only those
    of `racer` (0 unless told; a lone racer, as in the solo evaluation). `racer` may be traced.
    """

    def one(t):
        return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, racer, 1), t)

    pick = one if first_only and trainer.separate else (lambda t: t)
    actor, normalizer = pick(state.actor), pick(state.normalizer)
    head = trainer.per_racer(trainer.actor_net.apply, actor, trainer.normalize(normalizer, obs))
    return networks.deterministic_action(trainer.cfg.distribution, head, trainer.env.action_low, trainer.env.action_high)


@functools.partial(jax.jit, static_argnames=("trainer", "solo", "episodes"))
def evaluate(
    trainer: Trainer,
    state: TrainState,
    key: jax.Array,
    solo: bool = True,
    racer: int | jax.Array = 0,
    episodes: int | None = None,
) -> dict:
    """Mean return, length and forward distance over `episodes` (default `cfg.eval_episodes`)
    first episodes, and `eval_nonfinite`, the racers that a non-finite step put out during them.

    solo=True runs `env.eval_env()` (one racer, competitive part zero: the paper's number); with
    `separate` policies racer `racer`'s parameters drive it (0, the page's number, unless told;
    `sweeps.racer_eval` runs each). solo=False runs the training race and averages over racers.
    """
    env = trainer.env.eval_env() if solo else trainer.env
    cfg = trainer.cfg
    act = functools.partial(policy_action, trainer, state, first_only=solo, racer=racer)

    def step(carry, _):
        env_state, finished, ret, length, dist, bad = carry
        nxt = jax.vmap(env.step)(env_state, act(env_state.obs))
        live = ~finished[:, None] & nxt.raced
        ret = ret + jnp.where(live, nxt.reward, 0.0)
        length = length + live.astype(jnp.int32)
        dist = jnp.where(live, nxt.episode.distance, dist)
        bad = bad + jnp.sum(live & nxt.nonfinite)
        return (nxt, finished | nxt.done, ret, length, dist, bad), None

    e, n = episodes or cfg.eval_episodes, env.num_racers
    competition = None if solo else state.env_state.competition[0]  # the race's own
    start = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, e), competition)
    zeros = jnp.zeros((e, n))
    carry = (start, jnp.zeros(e, bool), zeros, jnp.zeros((e, n), jnp.int32), zeros, jnp.int32(0))
    (_, _, ret, length, dist, bad), _ = jax.lax.scan(step, carry, None, length=env.episode_length)
    return dict(
        eval_return=ret.mean(), eval_length=length.mean(), eval_distance=dist.mean(), eval_nonfinite=bad.astype(jnp.float32)
    )
