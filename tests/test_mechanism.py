"""Issue 40's mechanisms: rival gaps at a fixed scale, own x, fallen rivals hidden, an input
LayerNorm, Noi at raw scale; a longer endpoint evaluation; how grids name them. Every option's
default is today's behaviour."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_race
import ppo
import probe_env
from ppo import networks
from ppo.loop import _fold_keys
from sweeps import cli, grids, gym_eval, runner
from sweeps.variants import MECHANISMS, RIVAL_SPREAD, parse

SMALL = ppo.PPOConfig(rollout_length=20, num_worlds=4, total_env_steps=20 * 4 * 6, num_epochs=3, eval_episodes=2)
HOPPER = "MultiHopper"
FALLEN_Z = 0.3  # below Hopper's healthy z (0.7)
ROOTZ = 1  # qpos index of Hopper's root height


# ---------------------------------------------------------------- rival-fixed-scale


def test_fixed_scale_rival_slots_are_raw_over_scale_and_the_rest_standardised():
    trainer = ppo.make_train(probe_env.make(3), SMALL.replace(rival_obs="fixed_scale"))
    p, d = trainer.env.proprio_size, trainer.env.obs_size
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, 3, d)) * 4.0
    nz = networks.Normalizer(jnp.linspace(-1, 1, d), jnp.linspace(0.5, 3.0, d), jnp.array(10.0))
    seen = np.asarray(trainer.normalize(nz, obs))
    np.testing.assert_allclose(seen[..., :p], np.asarray(nz(obs))[..., :p], rtol=1e-6)
    scale = np.tile([1.0, 1.0], 3)  # the defaults: 1 m, 1 m/s
    np.testing.assert_allclose(seen[..., p:], np.clip(np.asarray(obs)[..., p:] / scale, -10, 10), rtol=1e-6)
    assert not np.allclose(seen[..., p:], np.asarray(nz(obs))[..., p:])  # not the normaliser's
    plain = ppo.make_train(probe_env.make(3), SMALL)
    np.testing.assert_array_equal(plain.normalize(nz, obs), nz(obs))  # today's default
    spread = ppo.make_train(probe_env.make(3), SMALL.replace(rival_obs="fixed_scale", rival_x_scale=10.0, rival_v_scale=0.5))
    wide = np.asarray(spread.normalize(nz, obs))
    np.testing.assert_allclose(wide[..., p:], np.clip(np.asarray(obs)[..., p:] / np.tile([10.0, 0.5], 3), -10, 10), rtol=1e-6)
    np.testing.assert_array_equal(wide[..., :p], seen[..., :p])


def test_a_rival_scale_must_be_positive():
    for field in ("rival_x_scale", "rival_v_scale"):
        with pytest.raises(ValueError, match=f"{field} must be > 0"):
            SMALL.replace(**{field: 0.0}).validate(3)


@pytest.mark.slow
def test_fixed_scale_leaves_decent_bit_for_bit_and_changes_comp():
    """Decent's slots are zero either way; Comp's reach the policy at another scale."""
    key = jax.random.PRNGKey(1)

    def first_updates(cfg, competition):
        trainer = ppo.make_train(probe_env.make(2), cfg)
        state, metrics = trainer.run(trainer.init(key, mjx_race.competition_index(competition)), 2)
        return state.actor, metrics["policy_loss"]

    fixed = SMALL.replace(rival_obs="fixed_scale")
    for a, b in zip(jax.tree.leaves(first_updates(SMALL, "none")), jax.tree.leaves(first_updates(fixed, "none"))):
        np.testing.assert_array_equal(a, b)
    comp, comp_fixed = first_updates(SMALL, "relative"), first_updates(fixed, "relative")
    assert not np.allclose(comp[1], comp_fixed[1])


# ---------------------------------------------------------------- own-x, fallen-hidden (C physics: quick to compile)


def _steps(env, key, n):
    step = jax.jit(env.step)
    state = env.reset(key)
    states = [state]
    for _ in range(n):
        state = step(state, jnp.full((env.num_racers, env.action_size), 0.3))
        states.append(state)
    return states


@pytest.mark.slow
def test_own_x_is_first_tracks_qpos_and_keeps_the_rest():
    plain = mjx_race.make(HOPPER, 2, backend="c")
    own = mjx_race.make(HOPPER, 2, backend="c", observe_own_x=True)
    assert own.proprio_size == plain.proprio_size + 1 and own.obs_size == plain.obs_size + 1
    assert own.eval_env().proprio_size == own.proprio_size  # the solo evaluation sees it too
    assert mjx_race.from_spec(own.spec()).proprio_size == own.proprio_size  # a checkpoint rebuilds it
    assert "observe_own_x" not in plain.spec()  # today's records' env is unchanged
    key = jax.random.PRNGKey(2)
    for a, b in zip(_steps(own, key, 5), _steps(plain, key, 5)):
        qpos = np.asarray(own.physics.view(a.data).qpos)
        np.testing.assert_array_equal(a.obs[:, 0], qpos[:, 0])
        np.testing.assert_array_equal(a.obs[:, 1:], b.obs)
    assert abs(float(a.obs[0, 0]) - float(_steps(own, key, 0)[0].obs[0, 0])) > 1e-4  # it moved


@pytest.mark.parametrize("task", ["MultiHopper", "MultiAnt"])
def test_gymnasium_eval_of_own_x_feeds_x_first(task):
    config = dataclasses.replace(mjx_race.tasks.TASKS[task], observe_own_x=True)
    env, ours = gym_eval.gym_env(config)
    obs = ours(env.reset(seed=0)[0])
    assert obs.shape == (mjx_race.make(task, 1, backend="c", observe_own_x=True).proprio_size,)
    qpos = env.unwrapped.data.qpos
    np.testing.assert_allclose(obs[:2], [qpos[0], qpos[config.excluded_qpos]])
    env.close()


@pytest.mark.slow
def test_a_fallen_rival_reads_zero_when_hidden():
    key = jax.random.PRNGKey(3)
    seen = {}
    for hidden in (False, True):
        env = mjx_race.make(HOPPER, 3, backend="c", hide_fallen_rivals=hidden)
        start = env.reset(key)
        view = env.physics.view(start.data)
        fell = start.replace(data=env.physics.set_state(start.data, view.qpos.at[1, ROOTZ].set(FALLEN_Z), view.qvel))
        states = _steps_from(env, fell, 3)
        assert not bool(states[0].racing[1]) and bool(states[0].racing[0])
        seen[hidden] = [np.asarray(s.obs[0, env.proprio_size :]).reshape(3, 2) for s in states]
    for plain, hidden in zip(seen[False], seen[True]):
        assert np.all(np.abs(plain[1]) > 0) and np.all(hidden[1] == 0)  # rival 1's slot
        np.testing.assert_array_equal(plain[2], hidden[2])  # a racing rival's stays


def _steps_from(env, state, n):
    step, out = jax.jit(env.step), []
    for _ in range(n):
        state = step(state, jnp.full((env.num_racers, env.action_size), 0.3))
        out.append(state)
    return out


# ---------------------------------------------------------------- layernorm


@pytest.mark.slow
def test_layernorm_actor_ignores_the_inputs_scale_and_default_has_none():
    obs = jax.random.normal(jax.random.PRNGKey(4), (7, 11))
    actor = networks.Actor((16, 16), 3, "gaussian", 0.0, "layernorm")
    params = actor.init(jax.random.PRNGKey(5), obs[0])
    assert "LayerNorm_0" in params["params"]["MLP_0"]
    mean, _ = actor.apply(params, obs)
    moved, _ = actor.apply(params, 100.0 * obs + 3.0)  # per-sample standardised first
    np.testing.assert_allclose(mean, moved, rtol=1e-3, atol=1e-5)
    plain = networks.Actor((16, 16), 3, "gaussian", 0.0).init(jax.random.PRNGKey(5), obs[0])
    assert "LayerNorm_0" not in plain["params"]["MLP_0"]  # older checkpoints' trees read back


# ---------------------------------------------------------------- the endpoint's evaluation


@pytest.mark.slow
def test_the_last_evaluation_has_final_eval_episodes():
    cfg = SMALL.replace(final_eval_episodes=3)
    trainer = ppo.make_train(probe_env.make(2), cfg)
    keys = ppo.seed_keys(0, 2)
    devices = tuple(jax.devices()[:1])
    state, records = ppo.fit_seeds(trainer, keys, 3, progress=False, devices=devices)
    assert [r["update"] for r in records] == [3, 6]
    eval_keys = jax.vmap(jax.random.split, out_axes=1)(keys)[1]  # as ppo.loop._start splits them
    last = jax.vmap(lambda s, k: ppo.evaluate(trainer, s, k, episodes=3))(state, _fold_keys(eval_keys, 6))
    np.testing.assert_allclose(records[1]["evaluation"]["eval_return"], last["eval_return"], rtol=1e-6)
    other = jax.vmap(lambda s, k: ppo.evaluate(trainer, s, k))(state, _fold_keys(eval_keys, 6))
    assert not np.allclose(other["eval_return"], last["eval_return"])
    assert "evaluate_final" not in ppo.seed_programs(ppo.make_train(probe_env.make(2), SMALL), 2, devices).jobs(3)


# ---------------------------------------------------------------- naming and grids


def test_mechanism_names_round_trip_and_errors_list_the_allowed():
    for name in ("3A-Sh-Decent-Comp+rival-fixed-scale", "5A-Sh-Decent+own-x", "5A-Sh-Decent-Noi+noise-raw-scale"):
        assert parse(name).name == name and parse(name).mechanism == name.split("+")[1]
    with pytest.raises(ValueError, match="unknown mechanism 'bogus'.*rival-fixed-scale.*own-x"):
        parse("3A-Sh-Decent-Comp+bogus")
    with pytest.raises(ValueError, match="changes nothing under competition 'none'.*Comp"):
        parse("3A-Sh-Decent+rival-fixed-scale")
    budget = grids.GRIDS["mechanism"].budgets["cpu"]
    with pytest.raises(ValueError, match="never do"):
        runner.make_cell("MultiHalfCheetah", parse("5A-Sh-Decent-Comp+fallen-hidden"), 1, budget)
    with pytest.raises(ValueError, match=r"rival-spread-scale is set for \['MultiAnt', 'MultiHalfCheetah'\] only"):
        runner.make_cell("MultiWalker2d", parse("5A-Sh-Decent-Comp+rival-spread-scale"), 1, budget)


def test_rival_spread_scale_sets_its_tasks_spread_and_nothing_else():
    budget = grids.GRIDS["mechanism"].budgets["cpu"]
    for task, (x, v) in RIVAL_SPREAD.items():
        spread = runner.make_cell(task, parse("3A-Sh-Decent-Comp+rival-spread-scale"), 1, budget)
        fixed = runner.make_cell(task, parse("3A-Sh-Decent-Comp+rival-fixed-scale"), 1, budget)
        assert (spread.cfg.rival_x_scale, spread.cfg.rival_v_scale) == (x, v)
        assert spread.cfg == fixed.cfg.replace(rival_x_scale=x, rival_v_scale=v)
        assert (fixed.cfg.rival_x_scale, fixed.cfg.rival_v_scale) == (1.0, 1.0)


def test_mechanism_grid_cells_set_their_options_and_keep_folders_apart():
    cells = cli.cells_of("mechanism", "cpu", None, None)
    assert [c.name for c in cells[:3]] == [
        "MultiAnt__3A-Sh-Decent-Comp+rival-fixed-scale",
        "MultiAnt__3A-Sh-Decent-Comp+own-x",
        "MultiAnt__3A-Sh-Decent+own-x",
    ]
    assert len({c.name for c in cells}) == len(cells) and all("+" in c.name for c in cells)
    (one,) = cli.cells_of("mechanism", "cpu", None, "MultiAnt__3A*rival-fixed*")
    assert one.cfg.rival_obs == "fixed_scale" and one.cfg.final_eval_episodes == 10 and one.seeds == 10
    assert one.cfg.total_env_steps == 1_024_000 and one.cfg.init_log_std == -0.5 and not one.env_options
    by = {c.name: c for c in cells}
    assert by["MultiAnt__3A-Sh-Decent+own-x"].env_options == (("observe_own_x", True),)
    assert by["MultiWalker2d__5A-Sh-Decent+layernorm"].cfg.input_norm == "layernorm"
    assert not by["MultiWalker2d__5A-Sh-Decent+layernorm"].cfg.normalize_obs
    # noise-raw-scale's Noi runs rival-fixed-scale's Comp program: the same trainer
    noi, comp = by["MultiWalker2d__5A-Sh-Decent-Noi+noise-raw-scale"], by["MultiWalker2d__5A-Sh-Decent-Comp+rival-fixed-scale"]
    assert (noi.cfg, noi.env_options) == (comp.cfg, comp.env_options)
    assert {m for c in cells for m in [c.variant.mechanism]} == set(MECHANISMS)


def test_long_grid_anneals_over_its_run_task_by_task():
    cells = cli.cells_of("long", "cpu", None, None)
    assert [c.task for c in cells[::3]] == ["MultiHopper", "MultiWalker2d", "MultiHalfCheetah", "MultiAnt"]
    assert [c.variant.name for c in cells[:3]] == ["3A-Sh-Decent", "3A-Sh-Decent-Comp", "3A-Sh-Decent-Noi"]
    cfg = cells[0].cfg
    assert cfg.total_env_steps == 5_120_000 and cfg.num_updates == 2500 and cfg.anneal_lr
    assert cfg.num_updates // cells[0].chunk == 125 and cfg.final_eval_episodes == 10
    assert cfg == grids.GRIDS["table"].budgets["cpu"].config_for("MultiHopper", distribution="gaussian").replace(
        total_env_steps=5_120_000, final_eval_episodes=10
    )


def test_an_old_record_without_the_new_fields_still_reads_back():
    cell = cli.cells_of("table", "cpu", None, "MultiHopper__3A-Sh-Decent-Comp")[0]
    added = ("rival_obs", "rival_x_scale", "rival_v_scale", "input_norm", "final_eval_episodes")
    old = {k: v for k, v in cell.cfg.to_record().items() if k not in added}
    runner.check_settings({"config": old, "env": {"backend": "c"}}, cell, "folder")
    with pytest.raises(runner.SettingsDiffer, match="rival_obs"):
        runner.check_settings({"config": {**old, "rival_obs": "fixed_scale"}, "env": {"backend": "c"}}, cell, "folder")
