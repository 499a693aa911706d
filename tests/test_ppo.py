"""PPO: GAE against a plain loop, losses against hand-worked values, seeds, separate policies,
checkpoint resume, and a short run that must learn (on the probe race, which compiles fast)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ppo
from ppo import checkpoint, losses, networks, reward_scale
import probe_env

pytestmark = pytest.mark.xdist_group("ppo")
SMALL = ppo.PPOConfig(rollout_length=20, num_worlds=4, total_env_steps=20 * 4 * 6, num_epochs=3, eval_episodes=2)


def python_gae(r, v, nv, term, end, active, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        nxt = 0.0
        for t in reversed(range(T)):
            if not active[t, b]:
                adv[t, b], nxt = 0.0, 0.0
                continue
            boot = 0.0 if term[t, b] else nv[t, b]
            delta = r[t, b] + gamma * boot - v[t, b]
            nxt = delta + gamma * lam * (0.0 if end[t, b] else nxt)
            adv[t, b] = nxt
    return adv, np.where(active, adv + v, 0.0)


def test_gae_matches_a_python_loop_with_terminations_truncations_and_inactive():
    rng = np.random.default_rng(0)
    T, B = 30, 6
    r, v, nv = (rng.normal(size=(T, B)) for _ in range(3))
    term = rng.random((T, B)) < 0.1
    trunc = (rng.random((T, B)) < 0.1) & ~term
    active = rng.random((T, B)) < 0.85
    end = term | trunc | (rng.random((T, B)) < 0.05)
    adv, target = ppo.gae(*(jnp.asarray(a) for a in (r, v, nv, term, end, active)), 0.99, 0.9)
    adv_ref, target_ref = python_gae(r, v, nv, term, end, active, 0.99, 0.9)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(target, target_ref, rtol=1e-4, atol=1e-5)
    # a truncated step bootstraps on V(final obs), a terminated one does not
    t, b = np.argwhere(trunc & active & ~term)[0]
    assert np.asarray(adv)[t, b] != pytest.approx(r[t, b] - v[t, b])


def test_policy_loss_by_hand():
    # ratio = e^0.5 = 1.6487 > 1.2 with A = 2: min(3.297, 2.4) = 2.4;
    # ratio = e^-0.5 = 0.6065 < 0.8 with A = -1: min(-0.6065, -0.8) = -0.8; mean = 0.8 -> loss -0.8
    logp = jnp.array([0.5, -0.5, 0.0])
    adv = jnp.array([2.0, -1.0, 5.0])
    w = jnp.array([1.0, 1.0, 0.0])  # the third transition is inactive
    loss, clip = losses.policy_loss(logp, jnp.zeros(3), adv, w, 0.2)
    assert float(loss) == pytest.approx(-0.8, abs=1e-6)
    assert float(clip) == pytest.approx(1.0)


def test_value_loss_and_entropy_by_hand():
    v = losses.value_loss(jnp.array([1.0, 2.0, 9.0]), jnp.array([0.0, 4.0, 0.0]), jnp.array([1.0, 1.0, 0.0]))
    assert float(v) == pytest.approx(0.5 * (1 + 4) / 2)
    log_std = jnp.array([0.0, math.log(2.0)])
    ent = networks.entropy("gaussian", (jnp.zeros(2), log_std), -jnp.ones(2), jnp.ones(2))
    assert float(ent) == pytest.approx(sum(0.5 * math.log(2 * math.pi * math.e * s**2) for s in (1, 2)), rel=1e-5)
    # Beta(1, 1) on [-1, 1] is uniform: entropy log 2 per dimension
    ones = jnp.ones(2)
    assert float(networks.entropy("beta", (ones, ones), -ones, ones)) == pytest.approx(2 * math.log(2), rel=1e-5)


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(1)
    a, b = rng.normal(3, 2, (50, 4)), rng.normal(-1, 1, (30, 4))
    nz = networks.Normalizer.create(4).update(jnp.asarray(a), jnp.ones(50))
    nz = nz.update(jnp.asarray(np.concatenate([b, 100 + b])), jnp.asarray([1.0] * 30 + [0.0] * 30))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(nz.mean, both.mean(0), rtol=1e-4)
    np.testing.assert_allclose(nz.var, both.var(0), rtol=1e-3)


def test_reward_scaling_matches_a_python_loop():
    """NormalizeReward's recursion by hand: G = gamma G + r, zeroed after an episode's end; the
    variance of every active G so far; rewards divided by its square root."""
    rng = np.random.default_rng(2)
    t, w, n, gamma = 30, 3, 2, 0.9
    reward = rng.normal(1.0, 2.0, (t, w, n))
    end, active = rng.random((t, w, n)) < 0.1, rng.random((t, w, n)) < 0.8
    scaler = reward_scale.RewardScaler.create(w, n)
    seen, ret = [], np.zeros((w, n))
    for half in (slice(0, 12), slice(12, t)):  # two rollouts: the returns carry across
        scaler, scaled = reward_scale.scale_rewards(
            scaler, jnp.asarray(reward[half]), jnp.asarray(end[half]), jnp.asarray(active[half]), gamma
        )
        g = ret
        ret_rows = []
        for r, e, a in zip(reward[half], end[half], active[half]):
            g = gamma * g + np.where(a, r, 0.0)
            ret_rows.append(g.copy())
            seen.append(g[a])
            g = np.where(e, 0.0, g)
        ret = g
        var = np.concatenate(seen).var()
        np.testing.assert_allclose(scaled, np.where(active[half], reward[half], 0) / np.sqrt(var + 1e-8), rtol=2e-4)
        np.testing.assert_allclose(scaler.returns, ret, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def shared_trainer():
    return ppo.make_train(probe_env.make(3), SMALL)


@pytest.fixture(scope="module")
def runs(shared_trainer):
    """The host loop's runs that the tests below compare, each one compiled program set:
    2 seeds over 2 devices (seed-sharded), the same on 1 device, and 1 seed over 2 devices
    (world-sharded, what `ppo.fit` runs)."""
    devices = tuple(jax.devices())
    assert len(devices) == 2, "conftest asks for 2 host devices"
    fit = lambda keys, devs, chunk=3: ppo.fit_seeds(shared_trainer, keys, chunk, progress=False, devices=devs)  # noqa: E731
    return dict(
        two=fit(ppo.seed_keys(0, 2), devices),
        one=fit(ppo.seed_keys(0, 2), devices[:1]),
        single=fit(ppo.seed_keys(0, 1), devices),
        devices=devices,
        fit=fit,
    )


@pytest.mark.slow
def test_an_unknown_competition_mode_is_named_before_anything_runs(runs, shared_trainer):
    with pytest.raises(ValueError, match="unknown competition 'rival'; allowed: .*'noise'"):
        ppo.fit_seeds(shared_trainer, ppo.seed_keys(0, 2), 3, progress=False, devices=runs["devices"], competition="rival")


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.mark.slow
def test_same_key_same_numbers_bitwise_and_seeds_differ(runs):
    again, _ = runs["fit"](ppo.seed_keys(0, 2), runs["devices"])
    for a, b in zip(_leaves(runs["two"][0]), _leaves(again)):
        np.testing.assert_array_equal(a, b)
    kernel = _leaves(runs["two"][0].actor)[0]
    assert not np.allclose(kernel[0], kernel[1])
    assert runs["two"][1][-1]["metrics"]["policy_loss"].shape == (2, 3)  # [S, updates of the chunk]


@pytest.mark.slow
def test_a_vmapped_seed_matches_its_single_run_to_float32_rounding(runs):
    """Seed 0 of 2 (vmapped, seed-sharded) against seed 0 alone (world-sharded); the key of seed s
    does not depend on the number of seeds."""
    np.testing.assert_array_equal(ppo.seed_keys(0, 3), ppo.seed_keys(0, 10)[:3])
    for a, b in zip(_leaves(_seed(runs["two"][0], 0)), _leaves(_seed(runs["single"][0], 0))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_two_devices_match_one_to_float32_rounding(runs):
    devices = set(runs["devices"])
    for name in ("two", "single"):  # seeds split over the devices; one seed's worlds split
        state = runs[name][0]
        assert {d for x in jax.tree.leaves(state.env_state) for d in x.sharding.device_set} == devices
    for a, b in zip(_leaves(runs["one"][0]), _leaves(runs["two"][0])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for r1, r2 in zip(runs["one"][1], runs["two"][1]):
        np.testing.assert_allclose(r1["evaluation"]["eval_return"], r2["evaluation"]["eval_return"], rtol=1e-5)


@pytest.mark.slow
def test_chunking_and_train_match_to_float32_rounding(runs, shared_trainer):
    by_two, records = runs["fit"](ppo.seed_keys(0, 2), runs["devices"], chunk=2)
    assert [r["update"] for r in records] == [2, 4, 6]
    init_keys = jax.vmap(jax.random.split)(ppo.seed_keys(0, 2))[:, 0]  # fit_seeds' first split
    whole, metrics = jax.jit(jax.vmap(shared_trainer.train))(init_keys)
    for a, b, c in zip(_leaves(runs["two"][0]), _leaves(by_two), _leaves(whole)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(metrics["policy_loss"][:, -3:], runs["two"][1][-1]["metrics"]["policy_loss"], rtol=1e-4, atol=1e-6)


class Crash(Exception):
    pass


def test_host_loop_resumes_after_a_crash(shared_trainer, runs, tmp_path):
    """A run killed in its second chunk (the first chunk's checkpoint written) and started again
    ends with the state of a run never interrupted; records carry steps/s and evaluation."""
    t, key = shared_trainer, ppo.seed_keys(0, 1)[0]  # the `single` run's seed: its programs
    whole, records = ppo.fit(t, key, chunk=3, ckpt_dir=str(tmp_path / "a"), progress=False)
    assert [r["update"] for r in records] == [3, 6]
    assert records[-1]["steps_per_second"] > 0 and "eval_return" in records[-1]

    def crash(record):
        if record["update"] == 6:
            raise Crash

    with pytest.raises(Crash):
        ppo.fit(t, key, chunk=3, ckpt_dir=str(tmp_path / "b"), log=crash, progress=False)
    assert checkpoint.update_of(checkpoint.latest(str(tmp_path / "b"))) == 3
    resumed, records = ppo.fit(t, key, chunk=3, ckpt_dir=str(tmp_path / "b"), progress=False)
    assert [r["update"] for r in records] == [6]
    for a, b in zip(_leaves(whole), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(whole), _leaves(_seed(runs["single"][0], 0))):
        np.testing.assert_array_equal(a, b)
    restored = checkpoint.restore(checkpoint.latest(str(tmp_path / "a")), runs["single"][0])
    assert int(restored.update[0]) == 6 and checkpoint.load_config(checkpoint.latest(str(tmp_path / "a"))) == t.cfg
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        checkpoint.restore(str(tmp_path / "nowhere"), runs["single"][0])


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.slow
def test_separate_policies_do_not_leak():
    cfg = SMALL.replace(policy_sharing="separate", critic_input="global", total_env_steps=20 * 4 * 2)
    t = ppo.make_train(probe_env.make(2), cfg)
    start = t.init(jax.random.PRNGKey(0))
    kernel = start.actor["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert kernel.shape[0] == 2  # one parameter set per racer
    assert start.critic["params"]["MLP_0"]["Dense_0"]["kernel"].shape[1] == 2 * t.env.obs_size
    # Zero racer 1's learning signal: make its transitions inactive (weight 0). Its parameters
    # must not move while racer 0's do.
    env_state, key, out = t._rollout(start)
    batch = t._batch(start, out, out.reward)
    batch = batch.replace(weight=batch.weight.at[:, :, 1].set(0.0))
    flat = jax.tree.map(t.agent_major, batch)
    assert flat.weight.shape == (2, cfg.rollout_length * cfg.num_worlds)
    actor, _, _, _ = jax.vmap(t._sgd, in_axes=(0, 0, 0, 0, None))(start.actor, start.critic, start.opt_state, flat, key)
    before, after = _leaves(start.actor), _leaves(actor)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(before, after))
    assert any(not np.array_equal(a[0], b[0]) for a, b in zip(before, after))
    # a whole update keeps the racer axis on parameters, optimiser and per-racer normalisers
    updated, metrics = t.run(start, 1)
    assert updated.normalizer.mean.shape == (2, t.env.obs_size)
    assert not np.allclose(updated.normalizer.mean[0], updated.normalizer.mean[1])
    assert np.isfinite(float(metrics["policy_loss"][0]))


@pytest.mark.slow
def test_each_racers_policy_is_evaluated_alone_by_its_own_parameters():
    """`evaluate(..., racer=i)` of separate policies runs racer i's parameters: the same as racer
    0's of a state with racers 0 and i swapped; `sweeps.racer_eval` runs each seed's N of them."""
    from sweeps import racer_eval

    t = ppo.make_train(probe_env.make(2), SMALL.replace(policy_sharing="separate"))
    states = jax.vmap(t.init)(jax.random.split(jax.random.PRNGKey(0), 2))  # [S=2, ...]
    # the normaliser differs per racer too (init keeps it at zero mean and unit scale)
    states = states.replace(normalizer=states.normalizer.replace(mean=states.normalizer.mean.at[:, 1].add(0.5)))
    key = jax.random.PRNGKey(1)
    one = jax.tree.map(lambda x: x[0], states)
    swapped = one.replace(**{f: jax.tree.map(lambda x: x[::-1], getattr(one, f)) for f in ("actor", "normalizer")})
    r0, r1 = (float(ppo.evaluate(t, one, key, racer=i)["eval_return"]) for i in (0, 1))
    assert r0 == float(ppo.evaluate(t, one, key)["eval_return"])  # racer 0 unless told
    assert r1 != r0
    assert r1 == float(ppo.evaluate(t, swapped, key)["eval_return"])
    returns, nonfinite = racer_eval.racer_returns(t, states)
    assert returns.shape == nonfinite.shape == (2, 2) and not nonfinite.any()
    keys = jax.random.split(jax.random.key(racer_eval.RACER_EVAL_KEY), 2)
    for s in range(2):
        seed = jax.tree.map(lambda x: x[s], states)
        for i in range(2):
            want = ppo.evaluate(t, seed, keys[s], racer=i)["eval_return"]
            np.testing.assert_allclose(returns[s, i], float(want), rtol=1e-6)


@pytest.mark.parametrize("distribution", ["gaussian", "beta"])
def test_with_no_entropy_bonus_the_entropy_is_reported_and_not_differentiated(distribution):
    """With ent_coef 0 the gradient is the one of a vanishing bonus (to float32 rounding: two
    programs) and the entropy reported is the same, but the entropy's gradient is not in the
    program (a Beta's runs through the trigamma's series of `power`s); a real bonus still moves
    the gradient."""
    cfg = SMALL.replace(distribution=distribution)
    trainers = {coef: ppo.make_train(probe_env.make(2), cfg.replace(ent_coef=coef)) for coef in (0.0, 1e-30, 0.5)}
    t = trainers[0.0]
    start = t.init(jax.random.PRNGKey(0))
    _, _, out = t._rollout(start)
    flat = jax.tree.map(t.agent_major, t._batch(start, out, out.reward))
    params = (start.actor, start.critic)

    def grads(trainer):
        fn = jax.jit(jax.grad(lambda p: trainer._loss(p, flat), has_aux=True))
        return fn(params), fn.lower(params).compile().as_text()

    (g0, info0), hlo0 = grads(trainers[0.0])
    (g_kept, info_kept), hlo_kept = grads(trainers[1e-30])
    (g_bonus, _), _ = grads(trainers[0.5])
    for a, b in zip(_leaves(g0), _leaves(g_kept)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)  # two programs: float32 rounding
    np.testing.assert_allclose(info0["entropy"], info_kept["entropy"], rtol=1e-6)
    assert any(not np.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(_leaves(g0), _leaves(g_bonus)))
    if distribution == "beta":
        assert " power(" in hlo_kept and " power(" not in hlo0


@pytest.mark.slow
def test_full_batch_epochs_are_plain_gradient_steps_and_minibatches_are_shuffled(shared_trainer):
    """num_minibatches=1 (the paper's update) is num_epochs Adam steps on the whole batch, in any
    order, so no key enters it; with minibatches the key reorders them."""
    t = shared_trainer
    assert t.cfg.num_minibatches == 1
    start = t.init(jax.random.PRNGKey(0))
    _, key, out = t._rollout(start)
    flat = jax.tree.map(t.agent_major, t._batch(start, out, out.reward))
    sgd = jax.jit(t._sgd)
    actor, critic, _, _ = sgd(start.actor, start.critic, start.opt_state, flat, key)

    @jax.jit
    def adam_step(params, opt):
        grads = jax.grad(lambda p: t._loss(p, flat)[0])(params)
        updates, opt = t.optimizer.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt

    params, opt = (start.actor, start.critic), start.opt_state
    for _ in range(t.cfg.num_epochs):
        params, opt = adam_step(params, opt)
    for a, b in zip(_leaves((actor, critic)), _leaves(params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    other = sgd(start.actor, start.critic, start.opt_state, flat, jax.random.PRNGKey(9))[0]
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(actor), _leaves(other)))
    mini = ppo.make_train(t.env, t.cfg.replace(num_minibatches=4))
    mini_sgd = jax.jit(mini._sgd)
    first, second = (mini_sgd(start.actor, start.critic, start.opt_state, flat, k)[0] for k in (key, jax.random.PRNGKey(9)))
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(first), _leaves(second)))


def test_bad_configs_name_the_field():
    with pytest.raises(ValueError, match=r"policy_sharing='both'; allowed: \['shared', 'separate'\]"):
        ppo.make_train(probe_env.make(2), SMALL.replace(policy_sharing="both"))
    with pytest.raises(ValueError, match="num_minibatches=7 does not divide the batch of 240"):
        ppo.make_train(probe_env.make(3), SMALL.replace(num_minibatches=7))
    with pytest.raises(ValueError, match=r"unknown PPOConfig field\(s\) \['lr'\]"):
        SMALL.replace(lr=1.0)
    unbounded = probe_env.make(1)
    unbounded.action_high = jnp.array([jnp.inf])
    with pytest.raises(ValueError, match="distribution='beta' needs a bounded"):
        ppo.make_train(unbounded, SMALL.replace(distribution="beta"))


@pytest.mark.slow
@pytest.mark.parametrize("distribution,scale", [("gaussian", False), ("beta", False), ("gaussian", True)])
def test_a_short_run_learns(distribution, scale):
    """The probe race pays velocity: pushing forward gives ~+1 per step after spin-up; a random
    policy's mean push is zero. Evaluation is alone, with the competitive part zero."""
    cfg = ppo.PPOConfig(
        rollout_length=40,
        num_worlds=8,
        total_env_steps=40 * 8 * 40,
        num_epochs=5,
        learning_rate=3e-3,
        distribution=distribution,
        eval_episodes=4,
        normalize_rewards=scale,
    )
    t = ppo.make_train(probe_env.make(2), cfg)
    start = t.init(jax.random.PRNGKey(0))
    before = ppo.evaluate(t, start, jax.random.PRNGKey(1))
    final, metrics = t.run(start, cfg.num_updates)
    after = ppo.evaluate(t, final, jax.random.PRNGKey(1))
    assert float(before["eval_return"]) < 5.0
    assert float(after["eval_return"]) > 20.0, (before, after)
    assert np.all(np.isfinite(np.asarray(metrics["value_loss"])))
    # every racer's episode is counted once where it ends; the last ones approach the evaluation
    assert float(metrics["episodes"].sum()) >= cfg.num_updates * cfg.num_worlds * 2 * 0.9
    assert float(metrics["episode_return"][-1]) > 10.0
    race = ppo.evaluate(t, final, jax.random.PRNGKey(1), solo=False)
    assert float(race["eval_return"]) > 20.0
