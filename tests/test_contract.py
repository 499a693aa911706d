"""The env contract and its wrappers, on the probe race (it implements only the contract)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_race
from mjx_race import base

import probe_env
from conftest import F32_ATOL, F32_RTOL

RACERS = 2
PUSH = -1.0  # every racer backs away: it falls within a few steps


def _run(env, steps, push=PUSH):
    step = jax.jit(env.step)
    state = env.reset(jax.random.key(0))
    states = [state]
    for _ in range(steps):
        state = step(state, jnp.full((RACERS, 1), push))
        states.append(state)
    return states


def test_bare_env_never_resets():
    states = _run(probe_env.PointRace(RACERS), probe_env.EPISODE + 5)
    assert bool(states[-1].done)
    assert int(states[-1].step_count) == probe_env.EPISODE + 5  # no reset: the count runs on
    np.testing.assert_array_equal(states[-1].obs, states[-1].final_obs)
    np.testing.assert_array_equal(states[-1].episode.length, 0)  # nobody keeps statistics


@pytest.mark.slow
@pytest.mark.cross_program
def test_wrappers_reset_the_world_and_keep_the_outcome():
    bare, wrapped = probe_env.PointRace(RACERS), probe_env.make(RACERS)
    states = _run(wrapped, probe_env.EPISODE)
    done_at = next(i for i, s in enumerate(states) if bool(s.done))
    before, after = states[done_at - 1], states[done_at]
    ended = jax.jit(bare.step_env)(before, jnp.full((RACERS, 1), PUSH))
    fresh = jax.jit(bare.reset)(base.split_step_key(before.key)[2], before.competition)
    # `ended` and `fresh` come from their own jitted programs, which XLA may compile with other
    # rounding (FMA contraction differs by host ISA): equal to float32 rounding, not bit for bit
    close = functools.partial(np.testing.assert_allclose, rtol=F32_RTOL, atol=F32_ATOL)
    close(after.final_obs, ended.obs)  # the outcome of the step
    close(after.reward, ended.reward)
    np.testing.assert_array_equal(after.terminated, ended.terminated)
    close(after.obs, fresh.obs)  # then a new world
    close(after.x_start, fresh.x_start)
    assert int(after.step_count) == 0
    rewards = sum(np.asarray(s.reward) for s in states[1 : done_at + 1])
    np.testing.assert_allclose(after.episode.episode_return, rewards, rtol=1e-6)
    lengths = sum(np.asarray(s.raced, int) for s in states[1 : done_at + 1])
    np.testing.assert_array_equal(after.episode.length, lengths)
    # the step after a reset starts the statistics anew
    nxt = jax.jit(wrapped.step)(after, jnp.zeros((RACERS, 1)))
    np.testing.assert_array_equal(nxt.episode.length, 1)


def test_wrapper_delegates_and_rewraps():
    env = probe_env.make(RACERS)
    assert isinstance(env, base.AutoReset) and isinstance(env.env, base.EpisodeStatistics)
    assert isinstance(env.unwrapped, probe_env.PointRace)
    assert (env.num_racers, env.obs_size, env.episode_length) == (RACERS, 2 + 2 * RACERS, probe_env.EPISODE)
    lone = env.eval_env()
    assert isinstance(lone, base.AutoReset) and lone.num_racers == 1 and lone.obs_size == env.obs_size
    assert repr(env) == f"AutoReset(EpisodeStatistics({env.unwrapped!r}))"
    with pytest.raises(AttributeError):
        env.no_such_field


def test_make_wraps_the_race():
    env = mjx_race.make("MultiHopper", 2, backend="c")
    assert isinstance(env, mjx_race.AutoReset) and isinstance(env.unwrapped, mjx_race.RaceEnv)
    assert env.spec() == env.unwrapped.spec() and env.physics is env.unwrapped.physics
    # a run's record names the mode it fed as data, the rest of the env unchanged
    assert env.spec("noise") == {**env.spec(), "competition": "noise"} != env.spec()
    with pytest.raises(ValueError, match="unknown competition 'rival'.*'relative'"):
        env.spec("rival")
