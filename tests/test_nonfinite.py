"""Nothing non-finite reaches the learner: NaN actions and diverged states put a racer out.

HalfCheetah, the task whose cheap profile diverged and which has no health check (before, one
NaN racer poisoned its rival's observation and the world never reset).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_race
import ppo
from conftest import F32_ATOL, F32_RTOL, at
from faults import NaNAction
from ppo import networks

TASK = "MultiHalfCheetah"
CHEETAH = pytest.mark.xdist_group(TASK)  # the N = 3 world compiled for test_env_tasks
HUGE_QVEL = 1e12  # a diverged step's velocity: finite in float32, far past MAX_PHYSICS_VALUE


def _with_qvel(env, state, racer, value):
    view = env.physics.view(state.data)
    return state.replace(data=env.physics.set_state(state.data, view.qpos, view.qvel.at[racer].set(value)))


def _assert_out_at(states, env, t, racer, x_before):
    """Racer `racer` went out at step t of states [T] and stays out, harmlessly."""
    s = at(states, t)
    assert bool(s.nonfinite[racer]) and bool(s.terminated[racer]) and bool(s.raced[racer])
    assert int(np.sum(s.nonfinite)) == 1 and float(s.reward[racer]) == 0.0
    assert float(s.x[racer]) == x_before and float(s.v[racer]) == 0.0
    for name in ("obs", "final_obs", "reward", "x", "v"):
        assert np.all(np.isfinite(np.asarray(getattr(states, name)))), name
    rival = 1 - racer if racer == 0 else 0
    comp = np.asarray(s.obs[rival, env.proprio_size :]).reshape(env.num_racers, 2)
    np.testing.assert_allclose(comp[racer], [x_before - s.x[rival], -s.v[rival]], atol=1e-5)
    later = at(states, t + 1)
    assert not bool(later.raced[racer]) and not bool(later.nonfinite[racer]) and not bool(later.done)
    np.testing.assert_array_equal(later.obs[racer], s.obs[racer])  # its last finite row, held


@pytest.mark.slow
@CHEETAH
@pytest.mark.cross_program
@pytest.mark.parametrize("backend", ["mjx", "c"])
@pytest.mark.parametrize("fault", ["nan_action", "huge_qvel"])
def test_a_nonfinite_racer_is_out_and_its_rivals_unharmed(get_compiled, fault, backend):
    c = get_compiled(TASK, 3, backend=backend)
    env = c.env
    actions = jax.random.uniform(jax.random.PRNGKey(1), (8, 3, env.action_size), minval=-1)
    start, clean = c.rollout(jax.random.PRNGKey(0), actions)
    before = at(clean, 2)
    if fault == "nan_action":
        racer, faulty_actions, state = 1, actions.at[3, 1, 2].set(jnp.nan), before
    else:
        racer, faulty_actions, state = 2, actions, _with_qvel(env, before, 2, HUGE_QVEL)
    states = c.step_from(state, faulty_actions[3:])
    _assert_out_at(states, env, 0, racer, float(before.x[racer]))
    if fault == "huge_qvel" and backend == "mjx":  # its warm start must not poison the held racer
        assert np.all(np.asarray(at(states, 0).data.qacc_warmstart[racer]) == 0.0)
    others = [r for r in range(3) if r != racer]  # vmap layout: the others' physics is untouched
    # step_from and rollout are two compiled programs (MJX's physics is XLA's): float32 rounding
    np.testing.assert_allclose(
        states.obs[:, others, : env.proprio_size], clean.obs[3:, others, : env.proprio_size], rtol=F32_RTOL, atol=F32_ATOL
    )


@pytest.mark.slow
def test_beta_log_prob_is_finite_at_the_box_bounds():
    low, high = -jnp.ones(3), jnp.ones(3)
    head = (jnp.full((4, 3), 3.0), jnp.full((4, 3), 2.0))  # alpha, beta > 1: density 0 at the bounds
    dist = networks.distribution("beta", head, low, high)
    at_bounds = jnp.array([[-1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [0.3, -0.2, 1.0]])
    assert np.all(np.isfinite(np.asarray(dist.log_prob(at_bounds))))
    action, log_prob = dist.sample_and_log_prob(seed=jax.random.PRNGKey(0))
    np.testing.assert_allclose(log_prob, dist.log_prob(action), rtol=1e-5)
    assert np.all((np.asarray(action) > -1) & (np.asarray(action) < 1))


def test_rows_of_weight_zero_never_inject_nan():
    x = jnp.array([1.0, jnp.nan, 3.0, jnp.inf])
    w = jnp.array([1.0, 0.0, 1.0, 0.0])
    assert float(ppo.losses.weighted_mean(x, w)) == 2.0
    obs = jnp.array([[1.0, 2.0], [jnp.nan, jnp.inf], [3.0, 4.0]])
    nz = networks.Normalizer.create(2).update(obs, jnp.array([1.0, 0.0, 1.0]))
    assert np.all(np.isfinite(np.asarray(nz.mean))) and np.all(np.isfinite(np.asarray(nz.var)))
    np.testing.assert_allclose(nz.mean, [2.0, 3.0], rtol=1e-5)


# ---------------------------------------------------------------- in a seed-batched training run

CFG = ppo.PPOConfig(rollout_length=12, num_worlds=4, total_env_steps=12 * 4, num_epochs=2, distribution="beta", eval_episodes=1)
NAN_WORLD, NAN_RACER, NAN_STEP = 1, 0, 3
QVEL_WORLD, QVEL_RACER = 2, 1
SEEDS = 2


def _diverged(env, data, world, racer):
    """Seed-batched world data [S, W, ...] with racer `racer` of world `world` at HUGE_QVEL."""

    def one(d):
        view = env.physics.view(d)
        return env.physics.set_state(d, view.qpos, view.qvel.at[racer].set(HUGE_QVEL))

    hit = jax.vmap(jax.vmap(one))(data)
    pick = lambda h, d: d.at[:, world].set(h[:, world])  # noqa: E731
    return jax.tree.map(pick, hit, data)


@pytest.mark.slow
@pytest.mark.cross_program
@pytest.mark.xdist_group("nonfinite")
def test_faults_in_a_training_run_never_reach_the_learner():
    """Two seeds vmapped; world 1's racer 0 acts NaN at step 3 and world 2's racer 1 starts from a
    diverged velocity. After the update every leaf is finite, each seed counts 2 non-finite
    events, and worlds 0 and 3 made exactly the transitions of a run without faults.

    On the `c` backend only: the learner's handling is the same code for both backends, and MJX's
    own part (the racer put out, its warm start cleared, its rivals untouched) is the test above;
    MJX's rollout and update programs cost over two minutes of the suite's compiling."""
    env = mjx_race.make(TASK, 2, backend="c")
    clean_t = ppo.make_train(env, CFG)
    faulty_t = ppo.make_train(NaNAction(env, NAN_WORLD, NAN_RACER, NAN_STEP), CFG)
    start = jax.jit(jax.vmap(clean_t.init))(jax.random.split(jax.random.PRNGKey(0), SEEDS))
    data = _diverged(env, start.env_state.data, QVEL_WORLD, QVEL_RACER)
    faulty_start = start.replace(env_state=start.env_state.replace(data=data))
    env_state, key, out = jax.jit(jax.vmap(faulty_t._rollout))(faulty_start)
    new, metrics = jax.jit(jax.vmap(faulty_t._learn))(faulty_start, env_state, key, out)
    for leaf in jax.tree.leaves((new.actor, new.critic, new.opt_state, new.normalizer)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_array_equal(metrics["nonfinite"], [2.0] * SEEDS)
    for name in ("raw_obs", "final_obs", "reward", "log_prob", "value"):
        assert np.all(np.isfinite(np.asarray(getattr(out, name)))), name
    hits = np.argwhere(np.asarray(out.nonfinite))  # [seed, t, world, racer]
    assert {(int(w), int(r)) for _, _, w, r in hits} == {(NAN_WORLD, NAN_RACER), (QVEL_WORLD, QVEL_RACER)}
    _, _, clean = jax.jit(jax.vmap(clean_t._rollout))(start)
    for name in ("terminated", "raced"):
        np.testing.assert_array_equal(
            np.asarray(getattr(out, name))[:, :, [0, 3]], np.asarray(getattr(clean, name))[:, :, [0, 3]]
        )
    for name in ("raw_obs", "action", "reward"):  # the faulty and clean trainers: two programs
        np.testing.assert_allclose(
            np.asarray(getattr(out, name))[:, :, [0, 3]],
            np.asarray(getattr(clean, name))[:, :, [0, 3]],
            rtol=F32_RTOL,
            atol=F32_ATOL,
        )
