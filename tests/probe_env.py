"""A probe race that compiles in seconds: point masses on a line, for testing the learner (it
implements only `mjx_race.base.Env`; `make` wraps it).

Each racer pushes itself with a in [-1, 1]; reward = velocity - 0.01 a^2; a racer that backs past
x < -BACK_LIMIT falls (terminates). The state is a real `RaceState` (its `data` a plain array), so
PPO runs on it exactly as on an MJX race.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_race.base import PAIR_SIZE, Env, RaceState, RewardTerms, fresh_stats, split_step_key, wrap
from mjx_race.env import COMPETITION_MODES, competition_index, competitive_obs

RELATIVE = COMPETITION_MODES.index("relative")

DT = 0.1
DAMPING = 0.5
BACK_LIMIT = 0.5
CTRL_WEIGHT = 0.01
EPISODE = 40


class PointRace(Env):
    """The bare probe race: only the contract (`make` wraps it as `mjx_race.make` wraps a race)."""

    proprio_size = 2  # [velocity, sin(x)] (x itself is excluded, as in Gymnasium)
    action_size = 1
    episode_length = EPISODE
    task_name = "probe"

    def __init__(self, num_racers: int, competition: str = "relative", obs_slots: int | None = None):
        self.num_racers, self.competition = num_racers, competition
        self.obs_slots = num_racers if obs_slots is None else obs_slots
        self.action_low, self.action_high = -jnp.ones(1), jnp.ones(1)

    def eval_env(self):
        return PointRace(1, "none", self.obs_slots)

    def spec(self, competition=None):
        return dict(task=self.task_name, num_racers=self.num_racers, competition=competition or self.competition)

    def _obs(self, x, v, mode):
        zeros = jnp.zeros((self.num_racers, PAIR_SIZE * self.obs_slots))
        relative = competitive_obs(x, v) if self.obs_slots == self.num_racers else zeros
        comp = jnp.where(mode == RELATIVE, relative, zeros)  # noise: not needed by the PPO tests
        return jnp.concatenate([jnp.stack([v, jnp.sin(x)], -1), comp], -1)

    def reset(self, key, competition=None):
        key, sub = jax.random.split(key)
        n = self.num_racers
        mode = jnp.asarray(competition_index(self.competition) if competition is None else competition, jnp.int32)
        x = 0.05 * jax.random.normal(sub, (n,))
        v, zeros, on = jnp.zeros(n), jnp.zeros(n), jnp.ones(n, bool)
        obs = self._obs(x, v, mode)
        return RaceState(
            data=jnp.stack([x, v], -1),
            obs=obs,
            final_obs=obs,
            reward=zeros,
            terminated=~on,
            truncated=~on,
            raced=on,
            racing=on,
            nonfinite=~on,
            done=jnp.array(False),
            x=x,
            v=v,
            x_start=x,
            held_qpos=x[:, None],
            step_count=jnp.array(0, jnp.int32),
            competition=mode,
            terms=RewardTerms(zeros, zeros, zeros, zeros),
            episode=fresh_stats(n),
            key=key,
        )

    def step_env(self, state, action):
        a = jnp.where(state.racing, jnp.clip(action[:, 0], -1, 1), 0.0)
        v = jnp.where(state.racing, state.v + DT * (a - DAMPING * state.v), 0.0)
        x = jnp.where(state.racing, state.x + DT * v, state.x)
        fell = state.racing & (x < -BACK_LIMIT)
        reward = jnp.where(state.racing, v - CTRL_WEIGHT * a**2, 0.0)
        racing = state.racing & ~fell
        count = state.step_count + 1
        time_up = count >= EPISODE
        obs = self._obs(x, jnp.where(racing, v, 0.0), state.competition)
        return state.replace(
            data=jnp.stack([x, v], -1),
            obs=obs,
            final_obs=obs,
            reward=reward,
            terminated=fell,
            truncated=racing & time_up,
            raced=state.racing,
            racing=racing,
            nonfinite=jnp.zeros_like(fell),
            done=time_up | ~jnp.any(racing),
            x=x,
            v=jnp.where(racing, v, 0.0),
            step_count=count,
            terms=RewardTerms(v, -CTRL_WEIGHT * a**2, 0 * v, 0 * v),
            key=split_step_key(state.key)[0],
        )


def make(num_racers: int, competition: str = "relative", obs_slots: int | None = None) -> Env:
    """The probe race as learners see it: auto-reset, with episode statistics."""
    return wrap(PointRace(num_racers, competition, obs_slots))
