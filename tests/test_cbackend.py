"""The `c` backend: MuJoCo's C engine inside the jitted race.

With Gymnasium's exact physics options (`mjx_race.gymnasium_options`; the backend's default keeps
Gymnasium's solver options and, where measured to be enough, swaps RK4 for Euler) one racer of a
race IS Gymnasium's v5 env, to float32 rounding, over 1000 steps with resets; racers of one world
are independent; and the learner's guarantees (determinism, vmapped seeds, chunking, resume, device count) hold.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import gym_ref
import mjx_race
import ppo
from mjx_race import ffi
from mjx_race.cphysics import f64_bits

STEPS = 1000
OBS_RTOL = 1e-6  # float32 rounding of float64 values (seen: 6e-8 of max(1, |value|))
# The reward's forward term is (x' - x) / dt of float32 positions: a difference of near values.
REWARD_RTOL = 2e-5


def test_float64_bits_of_float32_values():
    x = np.array([0.0, -0.0, 1.0, -2.5, 3.4e38, 1.2e-38, np.pi, -1e-5, np.inf, -np.inf], np.float32)
    words = np.asarray(f64_bits(jnp.asarray(x)))
    np.testing.assert_array_equal(words.view(np.float64)[:, 0], x.astype(np.float64))
    assert np.asarray(f64_bits(jnp.float32(1e-45))).view(np.float64)[0] == 0.0  # subnormal: flushed


def _sync(ref, env, state):
    """Gymnasium's env to racer 0's (float32) reset state, by Gymnasium's own reset path."""
    view = env.physics.view(state.data)
    gym_ref.set_state(ref, np.asarray(view.qpos[0], np.float64), np.asarray(view.qvel[0], np.float64))


# Under RK4 the default reads cfrc_ext (Ant's and Humanoid's observation and contact cost) within
# the last substep; exact_contact_forces computes it after the step, as Gymnasium does.
EXACT = dict(exact_contact_forces=True)


def test_the_c_default_is_gymnasiums_solver_with_euler_where_measured():
    swapped = {"MultiHopper", "MultiWalker2d"}  # docs/physics.md: a cheaper c profile, measured
    for name, task in mjx_race.tasks.TASKS.items():
        assert task.c_physics == dataclasses.replace(task.gymnasium_physics, integrator=task.c_physics.integrator)
        assert task.c_physics.integrator == ("euler" if name in swapped else task.gymnasium_physics.integrator)
        assert mjx_race.make(name, 1, backend="c").task.physics == task.c_physics


@pytest.mark.slow
@pytest.mark.parametrize("task", mjx_race.TASKS)
def test_one_racer_is_gymnasiums_env_for_1000_steps(task):
    env = mjx_race.make(task, 1, backend="c", **EXACT, **mjx_race.gymnasium_options(task))
    assert env.task.physics == env.task.gymnasium_physics
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    ref = gym_ref.make_reference(env.task, env.task.physics)
    state = reset(jax.random.PRNGKey(0))
    _sync(ref, env, state)
    rng = np.random.default_rng(1)
    worst, ends = 0.0, 0
    for t in range(STEPS):
        action = rng.uniform(env.action_low, env.action_high, (1, env.action_size)).astype(np.float32)
        state = step(state, jnp.asarray(action))
        obs, reward, terminated, _ = gym_ref.step(ref, action[0].astype(np.float64))
        ours = np.asarray(state.final_obs[0, : env.proprio_size])
        worst = max(worst, float(np.max(np.abs(ours - obs) / np.maximum(1.0, np.abs(obs)))))
        np.testing.assert_allclose(float(state.reward[0]), reward, rtol=REWARD_RTOL, atol=REWARD_RTOL, err_msg=f"step {t}")
        assert bool(state.terminated[0]) == bool(terminated), f"step {t}"
        assert not bool(state.nonfinite[0])
        if bool(state.done):  # a new episode: Gymnasium starts from our reset state
            ends += 1
            _sync(ref, env, state)
    assert worst < OBS_RTOL, worst
    if env.task.health_check != "none":
        assert ends > 0  # the resets were exercised too


@pytest.mark.slow
@pytest.mark.parametrize("task", ["MultiAnt", "MultiHumanoid"])
def test_fast_contact_forces_change_only_the_contact_terms(task):
    """The default (fast) path under RK4: the same trajectory, bit for bit, as the exact one; only
    cfrc_ext-derived quantities differ."""
    fast, exact = (
        mjx_race.make(task, 1, backend="c", exact_contact_forces=e, **mjx_race.gymnasium_options(task)) for e in (False, True)
    )
    actions = jax.random.uniform(jax.random.PRNGKey(5), (60, 1, fast.action_size), minval=-1)

    def run(env):
        def body(s, a):
            s = env.step(s, a)
            return s, (env.physics.view(s.data).qpos, s.terms.contact, s.final_obs)

        return jax.jit(lambda k: jax.lax.scan(body, env.reset(k), actions)[1])(jax.random.PRNGKey(6))

    (q_fast, c_fast, o_fast), (q_exact, c_exact, o_exact) = run(fast), run(exact)
    np.testing.assert_array_equal(q_fast, q_exact)
    assert not np.allclose(c_fast, c_exact)  # contact forces did act, and the two read them apart
    n_kin = fast.nq - fast.task.excluded_qpos + fast.nv  # qpos and qvel blocks: identical
    np.testing.assert_array_equal(o_fast[..., :n_kin], o_exact[..., :n_kin])


@pytest.mark.slow
def test_racers_of_a_world_are_independent():
    """Each racer of a 3-racer HalfCheetah world, bit for bit, is a 1-racer world run alone."""
    three, one = (mjx_race.make("MultiHalfCheetah", n, backend="c") for n in (3, 1))
    actions = jax.random.uniform(jax.random.PRNGKey(3), (30, 3, three.action_size), minval=-1)

    def run(env, state, acts):
        def body(s, a):
            s = env.step(s, a)
            return s, env.physics.view(s.data).qpos

        return jax.jit(lambda s: jax.lax.scan(body, s, acts)[1])(state)

    start = jax.jit(three.reset)(jax.random.PRNGKey(4))
    together = np.asarray(run(three, start, actions))
    view = three.physics.view(start.data)
    for i in range(3):
        alone = jax.jit(one.reset)(jax.random.PRNGKey(0))
        alone = alone.replace(data=one.physics.set_state(alone.data, view.qpos[i : i + 1], view.qvel[i : i + 1]))
        np.testing.assert_array_equal(np.asarray(run(one, alone, actions[:, i : i + 1]))[:, 0], together[:, i])


def test_the_c_backend_computes_only_the_fields_its_task_reads():
    """What the race reads (`read_fields`) is what MuJoCo's outputs are copied for; the parity
    test above shows it is enough. Unread fields are None, so reading one fails loudly."""
    fields = {name: mjx_race.make(name, 1, backend="c").physics.fields for name in mjx_race.TASKS}
    assert fields["MultiHopper"] == fields["MultiWalker2d"] == fields["MultiHalfCheetah"] == ()
    assert fields["MultiAnt"] == ("xpos", "cfrc_ext")
    assert fields["MultiHumanoid"] == ("xipos", "cinert", "cvel", "cfrc_ext", "qfrc_actuator")
    env = mjx_race.make("MultiHopper", 1, backend="c")
    view = env.physics.view(jax.jit(env.reset)(jax.random.PRNGKey(0)).data)
    assert view.xpos is None and view.qpos.shape == (1, env.nq)
    with pytest.raises(ValueError, match=r"unknown derived fields \['xpoz'\]"):
        mjx_race.cphysics.CPhysics(env.task, 1, ("xpoz",))


def _thread_calls() -> dict[int, int]:
    """{MuJoCo threads: FFI calls so far on that many}."""
    return {n: ffi.calls(n) for n in range(1, mjx_race.cpu_count() + 2)}


def _new_calls(before: dict[int, int]) -> dict[int, int]:
    return {n: c - before[n] for n, c in _thread_calls().items() if c > before[n]}


@pytest.mark.slow
def test_threads_set_each_physics_calls_mujoco_threads_and_keep_its_results(monkeypatch):
    env = mjx_race.make("MultiHalfCheetah", 1, backend="c")
    assert env.physics.call == "ffi"
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    action = jnp.full((1, env.action_size), 0.5)
    before = _thread_calls()
    default = jax.block_until_ready(step(state, action))
    assert _new_calls(before) == {mjx_race.cpu_count(): 1}
    before = _thread_calls()
    with mjx_race.threads(3), mjx_race.threads(1):  # overlapping blocks: the newest counts
        one = jax.block_until_ready(step(state, action))
    assert _new_calls(before) == {1: 1}
    for a, b in zip(_leaves(default), _leaves(one)):  # MuJoCo: bit-identical at any thread count
        np.testing.assert_array_equal(a, b)
    assert mjx_race.c_host._OVERRIDES == [] and ffi._threads == 0  # each call's own count again
    with pytest.raises(ValueError, match=r"threads\(0\)"):
        with mjx_race.threads(0):
            pass
    # the pure_callback path too: a Batch of the block's count
    monkeypatch.setenv(ffi.CALL_ENV, "callback")
    physics = mjx_race.make("MultiHalfCheetah", 1, backend="c").physics
    assert physics.call == "callback"
    with mjx_race.threads(1):
        jax.block_until_ready(physics.step(state.data, action))
    batches = physics._batches
    assert [b.nthread for key, free in batches._free.items() for b, _ in free] == [1]


@pytest.mark.parametrize(
    "task,exact", [("MultiHopper", False), ("MultiAnt", False), ("MultiHumanoid", False), ("MultiAnt", True)]
)
def test_the_ffi_and_callback_calls_give_the_same_bits(task, exact):
    """The FFI handlers (the default) and the pure_callback path, vmapped over 4 worlds of 3
    racers from a reset's kinematics, 12 steps with one racer's NaN control: the same states,
    fields and faults; with exact contact forces (RK4: Ant's c default), the handler's mjb_apply
    step and Python's loop over MjData."""
    config = mjx_race.make(task, 1, backend="c").task  # the c default's physics options
    fields = mjx_race.env.read_fields(config)
    runs = []
    for call in ("ffi", "callback"):
        physics = mjx_race.cphysics.CPhysics(config, 3, fields, call=call, exact_contact_forces=exact)
        assert physics.call == call and physics.exact == exact
        rng = np.random.default_rng(0)
        qpos = physics.mj_model.qpos0 + rng.uniform(-0.01, 0.01, (4, 3, physics.nq))
        ctrl = rng.uniform(-1, 1, (12, 4, 3, physics.nu)).astype(np.float32)
        ctrl[5, 1, 2, 0] = np.nan  # MuJoCo warns of a bad control: a fault

        def run(qpos, ctrl, physics=physics):
            data = jax.vmap(physics.init)(qpos, jnp.zeros(qpos.shape[:2] + (physics.nv,)))
            return data, jax.lax.scan(lambda d, u: (jax.vmap(physics.step)(d, u),) * 2, data, ctrl)[1]

        runs.append(jax.jit(run)(jnp.asarray(qpos, jnp.float32), jnp.asarray(ctrl)))
    (start, ffi_steps), _ = runs
    assert all(getattr(start, f) is not None for f in fields)
    np.testing.assert_array_equal(np.asarray(ffi_steps.fault).nonzero(), [[5], [1], [2]])
    assert jax.tree.structure(runs[0]) == jax.tree.structure(runs[1])
    for a, b in zip(_leaves(runs[0]), _leaves(runs[1])):
        np.testing.assert_array_equal(a, b)


def test_both_calls_compute_with_denormals_as_mujoco_does():
    """XLA runs programs with denormals flushed to zero; both ways of calling MuJoCo compute
    under the default mode, as Gymnasium does: a root x of 1e-39 (a float32 subnormal) is the
    torso's x in the kinematics, not 0."""
    config = mjx_race.make("MultiAnt", 1, backend="c").task
    tiny = 1e-39
    for call in ("ffi", "callback"):
        physics = mjx_race.cphysics.CPhysics(config, 1, ("xpos",), call=call)
        qpos = jnp.asarray(physics.mj_model.qpos0, jnp.float32)[None]
        rows = np.asarray(physics.init(qpos, jnp.zeros((1, physics.nv))).state).view(np.float64).copy()
        rows[0, physics._offset[mujoco.mjtState.mjSTATE_QPOS]] = tiny  # f64_bits would flush it
        xpos = jax.jit(lambda s, p=physics: p._kinematics(s, ("xpos",))["xpos"])(jnp.asarray(rows.view(np.uint32)))
        assert np.asarray(xpos)[0, 1, 0] == np.float32(tiny) != 0, call


@pytest.mark.slow
def test_the_last_user_of_a_model_frees_its_ffi_batches():
    import gc

    def stepped(n):  # Swimmer reads no fields: one batch per simulation count
        physics = mjx_race.make("MultiSwimmer", n, backend="c", iterations=7).physics  # a model of its own
        qpos = jnp.broadcast_to(jnp.asarray(physics.mj_model.qpos0, jnp.float32), (n, physics.nq))
        data = physics.init(qpos, jnp.zeros((n, physics.nv)))
        jax.block_until_ready(physics.step(data, jnp.zeros((n, physics.nu))))
        return physics

    one, three = stepped(1), stepped(3)
    key = int(one._attrs["model"])
    assert int(three._attrs["model"]) == key and ffi.batches(key) == 2
    del one
    gc.collect()
    assert ffi.batches(key) == 2  # the 3-racer env still uses the model
    del three
    gc.collect()
    assert ffi.batches(key) == 0


# Steps a c race once through programs that XLA's persistent cache may keep; prints its cache
# hits, the call and the state's bytes.
CACHED_C_STEP = r"""
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
events = []
jax.monitoring.register_event_listener(lambda event, **_: events.append(event))
import mjx_race
env = mjx_race.make("MultiHopper", 1, backend="c")
start, action = jax.random.PRNGKey(0), jnp.full((1, env.action_size), 0.5)
reset, step = jax.jit(env.reset), jax.jit(env.step)
before = len(events)
state = step(reset(start), action)
mine = events[before:]  # the two programs' lookups only
print(mine.count("/jax/compilation_cache/cache_hits"), mine.count("/jax/compilation_cache/cache_misses"),
      env.physics.call, np.asarray(state.data.state).tobytes().hex())
"""


@pytest.mark.slow
def test_a_cached_c_program_runs_the_same_model_in_a_new_process(tmp_path):
    """FFI calls, unlike callbacks, may be kept in XLA's persistent cache (a rerun of a sweep
    cell loads its programs), so a program names its model by a hash of the model's contents:
    the same in another process, another for other physics options."""
    import subprocess
    import sys

    key = lambda p: int(p._attrs["model"])  # noqa: E731
    hopper = mjx_race.make("MultiHopper", 1, backend="c").physics
    assert key(hopper) == key(mjx_race.make("MultiHopper", 3, backend="c").physics)
    assert key(hopper) != key(mjx_race.make("MultiHopper", 1, backend="c", integrator="rk4").physics)
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"), JAX_PLATFORMS="cpu")
    runs = [
        subprocess.run([sys.executable, "-c", CACHED_C_STEP], capture_output=True, text=True, env=env, timeout=600, check=True)
        .stdout.splitlines()[-1]
        .split()
        for _ in range(2)
    ]
    (cold_hits, cold_misses, cold_call, cold), (warm_hits, warm_misses, warm_call, warm) = runs
    assert cold_call == warm_call == "ffi"
    assert (int(cold_hits), int(cold_misses)) == (0, 2) and (int(warm_hits), int(warm_misses)) == (2, 0)
    assert warm == cold


def test_without_a_compiler_the_c_backend_falls_back_to_the_callback(tmp_path, monkeypatch):
    monkeypatch.setattr(ffi, "_library", None)  # as in a process that has not built the handlers
    monkeypatch.setattr(ffi, "_failure", None)
    monkeypatch.setenv("MJX_RACE_CACHE", str(tmp_path))  # nothing built there
    monkeypatch.setenv("CXX", "false")  # a compiler that fails
    monkeypatch.delenv(ffi.CALL_ENV, raising=False)
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    with pytest.warns(RuntimeWarning, match=r"false \.\.\. failed \(1\).*steps through jax.pure_callback"):
        assert ffi.resolve_call() == "callback"
    with pytest.raises(RuntimeError, match="MJX_RACE_C_CALL=ffi, but the FFI handlers cannot be used"):
        ffi.resolve_call("ffi")
    with pytest.raises(ValueError, match=r"unknown c-backend call 'fast'.*allowed: \['auto', 'ffi', 'callback'\]"):
        ffi.resolve_call("fast")
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []  # the failed build left no file
    monkeypatch.setattr(ffi, "_failure", None)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # the handlers are the CPU's
    assert ffi.resolve_call() == "callback"
    with pytest.raises(RuntimeError, match="they run on CPU devices, and JAX's default is 'gpu'"):
        ffi.resolve_call("ffi")


# ---------------------------------------------------------------- the learner on the C backend

CFG = ppo.PPOConfig(rollout_length=8, num_worlds=2, total_env_steps=8 * 2 * 4, num_epochs=2, eval_episodes=1)


@pytest.fixture(scope="module")
def c_runs(tmp_path_factory):
    trainer = ppo.make_train(mjx_race.make("MultiHopper", 2, backend="c", episode_length=50), CFG)
    devices = tuple(jax.devices())

    def fit(keys, devs, chunk=2, **kw):
        return ppo.fit_seeds(trainer, keys, chunk, progress=False, devices=devs, **kw)

    return dict(
        trainer=trainer, fit=fit, devices=devices, two=fit(ppo.seed_keys(0, 2), devices), tmp=tmp_path_factory.mktemp("c_ckpt")
    )


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.slow
@pytest.mark.xdist_group("c_learner")
def test_c_backend_learner_is_deterministic_and_seed_and_chunk_independent(c_runs):
    fit, devices, (two, _) = c_runs["fit"], c_runs["devices"], c_runs["two"]
    before = _thread_calls()
    again, _ = fit(ppo.seed_keys(0, 2), devices)
    counts = _new_calls(before)
    by_one, _ = fit(ppo.seed_keys(0, 2), devices[:1], chunk=1)  # chunks of 1
    single, _ = fit(ppo.seed_keys(0, 1), devices)
    # Bitwise for the same program; other programs (device count, chunk, seed count) round
    # differently, which 4 updates of a real robot amplify to ~3e-6 (docs/reproducibility.md).
    for a, b in zip(_leaves(two), _leaves(again)):
        np.testing.assert_array_equal(a, b)
    # host physics runs one program per device over its share of the seeds (ppo.seed_programs
    # says why), on one device where the devices do not divide the seeds
    groups = ppo.seed_programs(c_runs["trainer"], 2, devices)
    assert isinstance(groups, ppo.DeviceGroups)
    assert [g.mesh.devices.tolist() for g in groups.groups] == [[d] for d in devices]
    # side by side, each group's physics (training's and evaluation's) runs on its share of the CPUs
    assert groups.physics_threads == max(1, mjx_race.cpu_count() // len(devices))
    assert list(counts) == [groups.physics_threads] and counts[groups.physics_threads] > 0
    odd = ppo.seed_programs(c_runs["trainer"], 1, devices)
    assert isinstance(odd, ppo.SeedPrograms) and odd.mesh.devices.tolist() == [devices[0]]
    learned = lambda s: _leaves((s.actor, s.critic, s.normalizer))  # noqa: E731  (floats)
    for a, c, d in zip(learned(two), learned(by_one), learned(single)):
        np.testing.assert_allclose(a, c, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(a[:1], d, rtol=1e-3, atol=1e-4)
    kernel = _leaves(two.actor)[0]
    assert not np.allclose(kernel[0], kernel[1])


class Crash(Exception):
    pass


@pytest.mark.slow
@pytest.mark.xdist_group("c_learner")
def test_c_backend_run_resumes_after_a_crash(c_runs):
    fit, devices, (two, _) = c_runs["fit"], c_runs["devices"], c_runs["two"]
    ckpt = str(c_runs["tmp"] / "run")

    def crash(record):
        if record["update"] == 4:
            raise Crash

    with pytest.raises(Crash):
        fit(ppo.seed_keys(0, 2), devices, ckpt_dir=ckpt, on_chunk=crash)
    resumed, records = fit(ppo.seed_keys(0, 2), devices, ckpt_dir=ckpt)
    assert [r["update"] for r in records] == [4]
    for a, b in zip(_leaves(two), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)


def test_every_blow_up_of_a_simulation_slot_is_a_fault():
    """MuJoCo resets a blown-up simulation and its warning counters persist per slot: the second
    blow-up in the same slot (a new episode) must put the racer out as the first did."""
    env = mjx_race.make("MultiHalfCheetah", 1, backend="c")
    reset, step = jax.jit(env.reset), jax.jit(env.step)

    def blow_up(state):
        view = env.physics.view(state.data)
        data = env.physics.set_state(state.data, view.qpos, view.qvel.at[0, 0].set(1e12))
        return step(state.replace(data=data), jnp.zeros((1, env.action_size)))

    state = reset(jax.random.PRNGKey(0))
    for episode in range(3):
        state = blow_up(state)
        assert bool(state.nonfinite[0]) and bool(state.done), episode  # out, so the world resets
        state = step(state, jnp.zeros((1, env.action_size)))  # a normal step of the new world
        assert not bool(state.nonfinite[0]), episode


def test_old_specs_without_a_backend_build_the_mjx_env():
    assert mjx_race.from_spec({"task": "MultiHopper", "num_racers": 2}).backend == "mjx"


def test_concurrent_callbacks_each_get_their_own_batch():
    """Callbacks that run at once (XLA may run several) each take a free Batch or make one, and
    give what the same calls give one after another."""
    import concurrent.futures

    from mjx_race import c_host

    physics = mjx_race.make("MultiHopper", 4, backend="c").physics
    qpos = jnp.broadcast_to(jnp.asarray(physics.mj_model.qpos0, jnp.float32), (4, physics.nq))
    rows = np.asarray(physics.init(qpos, jnp.zeros((4, physics.nv))).state).view(np.float64)
    ctrls = [np.random.default_rng(k).uniform(-1, 1, (4, physics.nu)) for k in range(6)]
    batches = c_host.Batches(physics.mj_model, 1, False)
    one_by_one = [c_host._batch_step(batches, rows, c, 4, ())[0] for c in ctrls]
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        together = list(pool.map(lambda c: c_host._batch_step(batches, rows, c, 4, ())[0], ctrls))
    for a, b in zip(one_by_one, together):
        np.testing.assert_array_equal(a, b)
    assert 1 <= len(batches._free[4, 1, False]) <= 3  # made on demand, at most one per concurrent caller


def _stepped(model: mujoco.MjModel, steps: int = 20) -> mujoco.MjData:
    """MjData after `steps` mj_steps from reset under a fixed control."""
    data = mujoco.MjData(model)
    data.ctrl[:] = 0.5
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return data


def test_the_c_backend_stops_mujocos_stage_timers_and_steps_alike(monkeypatch):
    """MuJoCo's Python bindings install a clock that every stage of a step reads to fill
    MjData.timer; making a `c` env clears it (the FFI handlers share the wheel's libmujoco, so this
    covers their steps too), $MJX_RACE_MUJOCO_TIMERS=1 keeps it, and the steps are the same bits
    either way (one program, one machine)."""
    from mjx_race import c_host

    model = mjx_race.make("MultiHopper", 1, backend="c").physics.mj_model
    step_timer = mujoco.mjtTimer.mjTIMER_STEP
    try:
        mujoco.set_mjcb_time(None)  # the bindings' clock back
        monkeypatch.setenv(c_host.TIMERS_ENV, "1")
        assert not c_host.stop_stage_timers()
        mjx_race.make("MultiHopper", 1, backend="c")
        timed = _stepped(model)
        assert timed.timer[step_timer].duration > 0
        monkeypatch.delenv(c_host.TIMERS_ENV)
        mjx_race.make("MultiHopper", 1, backend="c")
        untimed = _stepped(model)
        assert untimed.timer[step_timer].duration == 0 and untimed.timer[step_timer].number == 20
        for field in ("qpos", "qvel", "qacc", "cfrc_ext"):
            np.testing.assert_array_equal(getattr(timed, field), getattr(untimed, field))
    finally:
        c_host.stop_stage_timers()  # as every `c` env leaves the process
