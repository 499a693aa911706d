"""Race semantics on hand-built states: competition modes, falls, time limit, determinism, layouts."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_race
from conftest import STEPS, at
from mjx_race.env import competitive_obs

TASK = "MultiWalker2d"  # its 3-racer world is the one that deadlocked jax 0.10.2 (README: Layout, pinned versions)
WALKER = pytest.mark.xdist_group(TASK)
FALLEN_Z = 0.3  # below Walker2d's healthy z range (0.8, 2.0)
ROOTZ = 1  # qpos index of Walker2d's root height


def test_competitive_obs_formula():
    x = jnp.array([1.0, 3.0, -2.0])
    v = jnp.array([0.5, -1.0, 2.0])
    obs = np.asarray(competitive_obs(x, v))
    assert obs.shape == (3, 6)
    for i in range(3):
        for j in range(3):
            np.testing.assert_allclose(obs[i, 2 * j : 2 * j + 2], [x[j] - x[i], v[j] - v[i]])
        np.testing.assert_array_equal(obs[i, 2 * i : 2 * i + 2], [0.0, 0.0])


@pytest.mark.slow
def test_competition_none_and_noise():
    x, v = jnp.arange(3.0), jnp.ones(3)
    none = mjx_race.make("MultiHopper", 3, "none")
    np.testing.assert_array_equal(none._competitive(x, v, jax.random.PRNGKey(0)), np.zeros((3, 6)))
    noise = mjx_race.make("MultiHopper", 3, "noise")
    draws = jnp.stack([noise._competitive(x, v, jax.random.PRNGKey(k)) for k in range(400)])
    assert abs(float(draws.mean())) < 0.05 and 0.9 < float(draws.std()) < 1.1
    assert not np.allclose(draws[0], draws[1])


@pytest.mark.slow
@pytest.mark.xdist_group("MultiHopper")  # shares the compiled env of test_env_tasks' Hopper-N3
def test_noise_changes_every_step(get_compiled):
    c = get_compiled("MultiHopper", 3, "noise")
    start, states = c.rollout(jax.random.PRNGKey(0))
    p = c.env.proprio_size
    assert not np.allclose(start.obs[:, p:], states.obs[0, :, p:])
    assert not np.allclose(states.obs[0, :, p:], states.obs[1, :, p:])


def _with_qpos(env, state, racer, index, value):
    view = env.physics.view(state.data)
    qpos = view.qpos.at[racer, index].set(value)
    return state.replace(data=env.physics.set_state(state.data, qpos, view.qvel))


def _one_step_in(c):
    """A Walker world one step after its reset (so that data carries a solver warm start)."""
    return at(c.rollout(jax.random.PRNGKey(0))[1], 0)


@pytest.mark.slow
@WALKER
def test_relative_obs_in_a_world(get_compiled):
    c = get_compiled(TASK, 3)
    _, states = c.rollout(jax.random.PRNGKey(3))
    state = at(states, 0)
    comp = np.asarray(state.obs[:, c.env.proprio_size :])
    np.testing.assert_allclose(comp, competitive_obs(state.x, state.v), atol=1e-6)
    np.testing.assert_allclose(state.x, c.env.physics.view(state.data).qpos[:, 0], atol=1e-6)


@pytest.mark.slow
@WALKER
def test_fallen_racer_is_out_and_rivals_race_on(get_compiled):
    c = get_compiled(TASK, 3)
    env = c.env
    ones = jnp.ones((STEPS, 3, env.action_size)).at[0].set(0.0)
    states = c.step_from(_with_qpos(env, _one_step_in(c), 1, ROOTZ, FALLEN_Z), ones)
    state = at(states, 0)
    np.testing.assert_array_equal(state.terminated, [False, True, False])
    np.testing.assert_array_equal(state.raced, [True, True, True])  # its terminal transition counts
    np.testing.assert_array_equal(state.racing, [True, False, True])
    assert state.terms.survive[1] == 0.0 and not state.done
    x_fallen = float(state.x[1])
    for t in range(1, 4):
        state = at(states, t)
        np.testing.assert_array_equal(state.raced, [True, False, True])
        assert state.reward[1] == 0.0 and state.reward[0] != 0.0
        assert not state.terminated[1] and not state.done
        assert float(state.x[1]) == x_fallen and float(state.v[1]) == 0.0
        comp = np.asarray(state.obs[0, env.proprio_size :]).reshape(3, 2)
        np.testing.assert_allclose(comp[1], [x_fallen - state.x[0], -state.v[0]], atol=1e-6)
    assert int(state.episode.length[1]) == 2 and int(state.episode.length[0]) == 5


@pytest.mark.slow
@WALKER
def test_world_resets_when_all_are_out(get_compiled):
    c = get_compiled(TASK, 3)
    state = _one_step_in(c)
    for racer in range(3):
        state = _with_qpos(c.env, state, racer, ROOTZ, FALLEN_Z)
    states = c.step_from(state)
    state, after = at(states, 0), at(states, 1)
    assert bool(state.done)
    np.testing.assert_array_equal(state.terminated, [True] * 3)
    np.testing.assert_array_equal(state.truncated, [False] * 3)
    assert int(state.step_count) == 0 and bool(np.all(state.racing))
    assert not np.allclose(state.obs, state.final_obs)  # obs is the new world's, final_obs the fall
    np.testing.assert_array_equal(state.episode.length, [2, 2, 2])
    np.testing.assert_array_equal(after.episode.length, [1, 1, 1])  # a new episode's statistics


def test_time_limit_truncates_not_terminates(get_compiled):
    # the time limit is RaceEnv's, the same over every engine; the C engine's world compiles in seconds
    c = get_compiled(TASK, 3, backend="c")
    env = c.env
    state = _with_qpos(env, _one_step_in(c), 2, ROOTZ, FALLEN_Z)
    state = state.replace(step_count=jnp.array(env.task.episode_length - 2, jnp.int32))
    states = c.step_from(state)  # racer 2 falls at step 999, the others reach the limit at 1000
    np.testing.assert_array_equal(at(states, 0).terminated, [False, False, True])
    state = at(states, 1)
    assert bool(state.done) and not bool(at(states, 0).done)
    np.testing.assert_array_equal(state.truncated, [True, True, False])
    np.testing.assert_array_equal(state.terminated, [False, False, False])
    np.testing.assert_array_equal(state.raced, [True, True, False])
    assert int(state.step_count) == 0


@pytest.mark.slow
@WALKER
def test_same_key_same_rollout(get_compiled):
    c = get_compiled(TASK, 3)

    def rollout(seed):
        actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (STEPS, 3, c.env.action_size), minval=-1)
        return np.asarray(c.rollout(jax.random.PRNGKey(seed), actions)[1].obs)

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


@pytest.mark.slow
@WALKER
def test_eval_env_pads_competitive_part(get_compiled):
    env = get_compiled(TASK, 3).env
    ev = env.eval_env()
    assert ev.num_racers == 1 and ev.obs_size == env.obs_size
    rebuilt = mjx_race.from_spec(json.loads(json.dumps(ev.spec())))  # as a checkpoint's meta holds it
    assert (rebuilt.num_racers, rebuilt.obs_slots, rebuilt.obs_size) == (1, 3, env.obs_size)
    state = jax.eval_shape(ev.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (1, env.obs_size)
    competitive = ev._competitive(jnp.ones(1), jnp.ones(1), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(competitive, np.zeros((1, 6)))


@pytest.mark.slow
@pytest.mark.xdist_group("MultiHalfCheetah")
def test_layouts_give_the_same_trajectories():
    """`shared` (one model, N robots in lanes) against `vmap` (N models), converged solver."""
    converged = dict(iterations=30, ls_iterations=30)
    envs = [mjx_race.make("MultiHalfCheetah", 2, layout=lay, backend="mjx", **converged) for lay in ("vmap", "shared")]
    assert envs[1].physics.mj_model.nbody == 1 + 2 * (envs[0].physics.mj_model.nbody - 1)
    # each HalfCheetah weighs Gymnasium's 14 kg, not 14 / N (the authors' settotalmass slip)
    np.testing.assert_allclose(envs[1].physics.mj_model.body_mass.sum(), 28.0, rtol=1e-6)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (15, 2, envs[0].action_size), minval=-1)

    def run(env):
        def body(state, a):
            state = env.step(state, a)
            return state, (state.obs, state.reward)

        return jax.jit(lambda k: jax.lax.scan(body, env.reset(k), actions)[1])(jax.random.PRNGKey(4))

    (obs_v, rew_v), (obs_s, rew_s) = run(envs[0]), run(envs[1])
    # The solvers stop at MuJoCo's tolerance, in float32, on a chaotic system: the trajectories
    # agree to 1e-5 over the first steps and drift to ~1e-3 (rarely 2e-2 in a joint velocity).
    np.testing.assert_allclose(obs_s[:5], obs_v[:5], atol=1e-4)
    np.testing.assert_allclose(obs_s, obs_v, atol=5e-2)
    np.testing.assert_allclose(rew_s, rew_v, atol=1e-3)


def test_errors_name_the_bad_value_and_the_allowed_ones():
    with pytest.raises(ValueError, match="unknown task 'MultiDog'.*MultiAnt"):
        mjx_race.make("MultiDog")
    with pytest.raises(ValueError, match="num_racers must be an integer >= 1, got 0"):
        mjx_race.make("MultiHopper", 0)
    with pytest.raises(ValueError, match="unknown competition 'fierce'.*relative"):
        mjx_race.make("MultiHopper", 2, "fierce")
    with pytest.raises(ValueError, match=r"unknown override\(s\) \['gravity'\].*ctrl_cost_weight"):
        mjx_race.make("MultiHopper", 2, gravity=1.0)
    with pytest.raises(ValueError, match="unknown layout 'grid'"):
        mjx_race.make("MultiHopper", 2, layout="grid")
    with pytest.raises(ValueError, match="unknown solver 'pgs2'"):
        mjx_race.make("MultiHopper", 2, solver="pgs2")
    with pytest.raises(ValueError, match="layout='shared'.*iterations=1, ls_iterations=4.*iterations=30"):
        mjx_race.make("MultiHopper", 2, layout="shared", backend="mjx")
    with pytest.raises(ValueError, match="backend='c' steps each racer as its own simulation"):
        mjx_race.make("MultiHopper", 2, layout="shared", backend="c")
    with pytest.raises(ValueError, match="unknown backend 'gpu'; allowed"):
        mjx_race.make("MultiHopper", 2, backend="gpu")
    with pytest.raises(ValueError, match="obs_slots must be an integer >= num_racers=2, got 1"):
        mjx_race.make("MultiHopper", 2, obs_slots=1)
    env = mjx_race.make("MultiHopper", 2)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"action must have shape \(2, 3\), got \(3,\)"):
        jax.eval_shape(env.step, state, jnp.zeros(3))
