"""The environment contract a race implements, its state, and the wrappers that sit on top of it.

An env (`Env`) knows one race's rules: `reset(key)` and `step_env(state, action)`, one step with no
reset. What every env needs on top, a world that starts again when it is done and per-episode
statistics, is a `Wrapper` (brax's `Env`/`Wrapper`, JaxMARL's `step`/`step_env`): `wrap(env)` gives
`AutoReset(EpisodeStatistics(env))`, what `mjx_race.make` returns and what PPO trains on. The probe
race of the tests implements only this contract.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

STEP_KEYS = 3  # a step splits its state's key into (next state's key, the env's own, a reset's)
PAIR_SIZE = 2  # a rival's entry of the competitive observation: [x_j - x_i, v_j - v_i]


@struct.dataclass
class RewardTerms:
    """Weighted reward terms of one step, each [N]; their sum is the reward."""

    forward: jax.Array
    ctrl: jax.Array
    contact: jax.Array
    survive: jax.Array

    def total(self) -> jax.Array:
        return self.forward + self.ctrl + self.contact + self.survive


@struct.dataclass
class EpisodeStats:
    """Per-racer statistics of the current episode up to this step, each [N]."""

    episode_return: jax.Array
    length: jax.Array
    distance: jax.Array


@struct.dataclass
class RaceState:
    """State of one race world after a step (or a reset). Arrays have a leading racer axis N."""

    data: object  # the env's physics state (mjx.Data, C integration state, or the probe's array)
    obs: jax.Array  # [N, obs_size], the next step's input (after any auto-reset)
    final_obs: jax.Array  # [N, obs_size], the observation this step led to, before any reset
    reward: jax.Array  # [N]
    terminated: jax.Array  # [N] bool, the racer fell during this step
    truncated: jax.Array  # [N] bool, the time limit cut the racer's episode at this step
    raced: jax.Array  # [N] bool, the racer raced during this step: its transition counts
    racing: jax.Array  # [N] bool, the racer takes part in the next step
    nonfinite: jax.Array  # [N] bool, the racer went out at this step: its action, physics state or
    # observation was non-finite (or diverged past the env's bound)
    done: jax.Array  # [] bool, the world ends at this step (AutoReset starts a new one)
    x: jax.Array  # [N] forward position (held where the racer fell)
    v: jax.Array  # [N] forward velocity (zero once fallen)
    x_start: jax.Array  # [N] forward position at the episode's start
    held_qpos: jax.Array  # [N, nq] where a fallen racer is held
    step_count: jax.Array  # [] int32, steps of the current episode
    competition: jax.Array  # [] int32, index in COMPETITION_MODES of what the competitive part holds
    terms: RewardTerms
    episode: EpisodeStats  # zeros from `reset`; EpisodeStatistics fills it
    key: jax.Array


def split_step_key(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(next state's key, the env's own key for this step, the key of a reset after it)."""
    next_key, env_key, reset_key = jax.random.split(key, STEP_KEYS)
    return next_key, env_key, reset_key


def fresh_stats(num_racers: int) -> EpisodeStats:
    zeros = jnp.zeros(num_racers)
    return EpisodeStats(zeros, jnp.zeros(num_racers, jnp.int32), zeros)


class Env(abc.ABC):
    """The contract: pure, jittable `reset` and `step_env` on a `RaceState`, and the sizes.

    Attributes every env sets: `num_racers` (N), `action_size`, `proprio_size` (one racer's own
    state s_i), `obs_slots` (racers the competitive part describes), `competition` (its mode),
    `action_low` and `action_high` ([action_size] bounds), `episode_length` (the time limit in
    steps) and `task_name`.
    """

    num_racers: int
    action_size: int
    proprio_size: int
    obs_slots: int
    competition: str
    episode_length: int
    task_name: str
    action_low: jax.Array
    action_high: jax.Array

    @property
    def obs_size(self) -> int:
        """One racer's observation [s_i, o_i]: its own state, then [gap, speed difference] per slot."""
        return self.proprio_size + PAIR_SIZE * self.obs_slots

    @abc.abstractmethod
    def reset(self, key: jax.Array, competition: jax.Array | int | None = None) -> RaceState:
        """A new world; `competition` (an index in COMPETITION_MODES) defaults to this env's."""

    @abc.abstractmethod
    def step_env(self, state: RaceState, action: jax.Array) -> RaceState:
        """One step under action [N, action_size], never a reset; draws its randomness from the
        second key of `split_step_key(state.key)`, sets `key` to the first and leaves `episode`."""

    @abc.abstractmethod
    def eval_env(self) -> Env:
        """The one-racer env of the paper's evaluation, its observation padded to this env's slots."""

    @abc.abstractmethod
    def spec(self, competition: str | None = None) -> dict:
        """What rebuilds this env (JSON-ready); with `competition`, the same env in that mode (a run
        feeds the mode as data to one env's programs, and its record names the mode it ran)."""

    def step(self, state: RaceState, action: jax.Array) -> RaceState:
        """The step a learner takes; a bare env's is `step_env`, wrappers add to it."""
        return self.step_env(state, action)

    @property
    def unwrapped(self) -> Env:
        return self


class Wrapper(Env):
    """An env around another: everything it does not change is the inner env's."""

    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        # only reached for what this wrapper does not define: the inner env's attributes
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def __repr__(self):
        return f"{type(self).__name__}({self.env!r})"

    @property
    def obs_size(self) -> int:
        return self.env.obs_size

    def reset(self, key, competition=None):
        return self.env.reset(key, competition)

    def step_env(self, state, action):
        return self.env.step_env(state, action)

    def step(self, state, action):
        return self.env.step(state, action)

    def eval_env(self) -> Env:
        return type(self)(self.env.eval_env())

    def spec(self, competition: str | None = None) -> dict:
        return self.env.spec(competition)

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped


class EpisodeStatistics(Wrapper):
    """Fills `episode` with each racer's return, length and distance so far; a world that was done
    at the previous step starts them anew."""

    def step(self, state: RaceState, action: jax.Array) -> RaceState:
        out = self.env.step(state, action)
        prev = jax.tree.map(lambda s: jnp.where(state.done, jnp.zeros_like(s), s), state.episode)
        episode = EpisodeStats(
            episode_return=prev.episode_return + out.reward,
            length=prev.length + state.racing.astype(jnp.int32),
            distance=out.x - state.x_start,
        )
        return dataclasses.replace(out, episode=episode)


# what a step's outcome is: kept when AutoReset swaps in a new world
_OUTCOME = ("final_obs", "reward", "terminated", "truncated", "raced", "nonfinite", "done", "terms", "episode", "key")


class AutoReset(Wrapper):
    """Where a step ends the world (`done`), swaps in a new world, keeping the step's outcome
    (`final_obs`, reward, flags, statistics): `obs` is then the new episode's first observation."""

    def step(self, state: RaceState, action: jax.Array) -> RaceState:
        reset_key = split_step_key(state.key)[2]
        out = self.env.step(state, action)
        fresh = self.env.reset(reset_key, out.competition)
        fresh = dataclasses.replace(fresh, **{name: getattr(out, name) for name in _OUTCOME})
        return jax.tree.map(lambda a, b: jnp.where(out.done, a, b), fresh, out)


def wrap(env: Env) -> Wrapper:
    """What learners step: `AutoReset(EpisodeStatistics(env))`."""
    return AutoReset(EpisodeStatistics(env))
