"""Policy files (`ppo.policy`, `sweeps.export`): written by every finished cell, loaded in one call,
acting as the trained state does, and evaluated without a checkpoint."""

from __future__ import annotations

import dataclasses
import os
import shutil

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

import mjx_race
import ppo
from ppo import checkpoint, networks
from ppo import policy as policy_file
from ppo.evaluate import policy_action
from sweeps import cli, gym_eval, race_eval, records, runner

CELL = "MultiHopper__2A-Sh-Decent-Comp"  # the smoke grid's competitive cell: 2 seeds, 2 racers
MAX_BYTES = 1_000_000  # the budget per cell
OBSERVATIONS = 64


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One smoke cell trained into a fresh folder (`runner.run_cell`: what `python -m sweep` runs)."""
    (spec,) = cli.cells_of("smoke", "cpu", None, CELL)
    folder = tmp_path_factory.mktemp("results") / CELL
    runner.run_cell(spec, str(folder), progress=False)
    return spec, folder


@pytest.fixture(scope="module")
def clone(cell, tmp_path_factory):
    """The cell as a fresh clone has it: records and policy file, no checkpoint, no evaluations."""
    _, folder = cell
    target = tmp_path_factory.mktemp("clone") / CELL
    shutil.copytree(folder, target, ignore=shutil.ignore_patterns("ckpt", gym_eval.RESULT_FILE, race_eval.RESULT_FILE))
    return target


def _observations(obs_size: int, shape=(OBSERVATIONS,)) -> np.ndarray:
    return np.asarray(jax.random.normal(jax.random.PRNGKey(1), shape + (obs_size,)) * 2.0, np.float32)


@pytest.mark.slow
def test_a_finished_cell_writes_its_policies_with_their_metadata(cell):
    spec, folder = cell
    path = folder / policy_file.POLICY_FILE
    assert path.exists() and (folder / "final.json").exists()
    assert path.stat().st_size < MAX_BYTES
    meta, arrays = policy_file.read_policies(str(folder))
    env = mjx_race.make(spec.task, spec.variant.num_racers)
    assert (meta.task, meta.gym_id, meta.num_racers) == (spec.task, "Hopper-v5", 2)
    assert (meta.competition, meta.variant, meta.policy_sharing) == ("relative", spec.variant.name, "shared")
    assert (meta.seeds, meta.racers, meta.default_racer, meta.update) == (spec.seeds, 1, 0, spec.cfg.num_updates)
    assert meta.obs == policy_file.ObsLayout(env.proprio_size, 2, env.obs_size)
    assert meta.obs.competitive_start == 11 and meta.obs.obs_size == 11 + 2 * 2
    assert meta.action_low == (-1.0,) * 3 and meta.action_high == (1.0,) * 3
    assert meta.distribution == "gaussian" and meta.hidden_sizes == spec.cfg.hidden_sizes
    assert meta.code_version == runner.code_version() and meta.config == spec.cfg.to_record()
    assert mjx_race.from_spec(meta.env).unwrapped.competition == "relative"
    assert all(np.shape(x)[0] == spec.seeds for x in jax.tree.leaves(arrays))


@pytest.mark.slow
def test_each_seeds_policy_acts_as_the_trained_state_bit_for_bit(cell):
    """The file's parameters are the checkpoint's, bit for bit; one program run on either gives the
    same bits; the loaded policy (its own jitted program) agrees to float32 tolerance."""
    _, folder = cell
    trainer, state, _ = checkpoint.load(str(folder))
    _, from_file = policy_file.evaluation_state(str(folder))
    race_obs = _observations(trainer.env.obs_size, (OBSERVATIONS, trainer.env.num_racers))
    clip = lambda a: jnp.clip(a, trainer.env.action_low, trainer.env.action_high)  # noqa: E731
    program = jax.jit(lambda s, o: clip(jax.vmap(lambda one: policy_action(trainer, one, o))(s)))
    ours, theirs = np.asarray(program(state, race_obs)), np.asarray(program(from_file, race_obs))
    np.testing.assert_array_equal(ours, theirs)
    for seed in range(state.update.shape[0]):
        policy = ppo.load_policy(str(folder), seed=seed)
        trained = jax.tree.map(lambda x: np.asarray(x)[seed], (state.actor, dataclasses.asdict(state.normalizer)))
        loaded = jax.tree.map(np.asarray, (policy.actor, dataclasses.asdict(policy.normalizer)))
        assert jax.tree.structure(trained) == jax.tree.structure(loaded)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(loaded)))
        np.testing.assert_allclose(policy.race(race_obs), ours[seed], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(policy(race_obs[:, 0]), ours[seed][:, 0], rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_a_gymnasium_observation_gets_a_zero_competitive_part(cell):
    _, folder = cell
    policy = ppo.load_policy(str(folder), seed=1)
    gym_obs = _observations(policy.meta.obs.proprio_size)
    padded = np.concatenate([gym_obs, np.zeros((OBSERVATIONS, 4), np.float32)], -1)
    np.testing.assert_array_equal(policy(gym_obs), policy(padded))
    assert policy(gym_obs[0]).shape == (3,) and policy(gym_obs).dtype == np.float32
    assert np.all(np.abs(policy(gym_obs * 100)) <= 1.0)  # clipped to the action box


def test_bad_arguments_name_the_allowed_values(cell, tmp_path):
    _, folder = cell
    with pytest.raises(ValueError, match=r"seed 2 out of range: .* holds seeds 0..1"):
        ppo.load_policy(str(folder), seed=2)
    with pytest.raises(ValueError, match=r"racer 1 out of range: .* 1 policy per seed"):
        ppo.load_policy(str(folder), racer=1)
    with pytest.raises(ValueError, match=r"its last axis must be 11 \(Hopper-v5's\) or 15"):
        ppo.load_policy(str(folder))(np.zeros(12))
    with pytest.raises(FileNotFoundError, match="python -m sweep export CELL"):
        ppo.load_policy(str(tmp_path))


def test_a_file_that_is_no_policy_file_is_named_so(tmp_path):
    gif, listed, ext, other = (tmp_path / name for name in ("race.gif", "list.msgpack", "ext.msgpack", "dict.msgpack"))
    gif.write_bytes(b"GIF89a" + bytes(range(256)))
    listed.write_bytes(msgpack.packb([1, 2, 3]))
    ext.write_bytes(b"\xd4\x01\x00")  # a msgpack ext type flax cannot read
    other.write_bytes(msgpack.packb({"a": 1}))
    cases = ((gif, "is not a policy file"), (listed, "it holds a list"), (ext, "is not a policy file"))
    for path, why in cases + ((other, "a dict without a 'format' key"),):
        with pytest.raises(ValueError, match=why):
            ppo.load_policy(str(path))


@pytest.mark.slow
def test_a_clone_evaluates_from_the_policy_file_alone(clone):
    """No checkpoint: `gym_eval` (any episode count) and `race_eval` run from the file (which acts
    as the checkpoint does: the test above)."""
    assert not (clone / "ckpt").exists()
    alone = gym_eval.evaluate_cell(str(clone), episodes=3)
    assert alone["episodes"] == 3 and len(alone["gym_return"]) == 2 and np.isfinite(alone["gym_return_mean"])
    assert (clone / gym_eval.RESULT_FILE).exists()
    euler = gym_eval.evaluate_cell(str(clone), episodes=3, integrator="euler")  # cached apart, read back
    assert euler["integrator"] == "euler" and (clone / records.gym_file("euler")).exists()
    assert records.cached_evaluation(str(clone), "gym", euler["update"], 3, "euler") == euler
    assert records.cached_evaluation(str(clone), "gym", alone["update"], 3) == alone  # Gymnasium's own, untouched
    race = race_eval.evaluate_cell(str(clone))
    assert len(race["race_return"]) == 2 and np.isfinite(race["race_return_mean"])


@pytest.mark.slow
def test_export_writes_the_file_from_the_checkpoint(cell, tmp_path):
    _, folder = cell
    copy = tmp_path / CELL
    shutil.copytree(folder, copy)
    (copy / policy_file.POLICY_FILE).unlink()
    assert cli.main(["export", str(copy)]) == [str(copy / policy_file.POLICY_FILE)]
    assert (copy / policy_file.POLICY_FILE).read_bytes() == (folder / policy_file.POLICY_FILE).read_bytes()
    shutil.rmtree(copy / "ckpt")
    with pytest.raises(SystemExit, match="no complete checkpoint"):
        cli.main(["export", str(copy)])


@pytest.mark.slow
def test_separate_policies_store_every_racer_and_run_each_one(tmp_path):
    """One policy per racer (`Sp`): every racer's is stored; `racer` picks who acts alone, and a
    race observation is acted on by each racer's own (fresh parameters: no training needed)."""
    (spec,) = cli.cells_of("smoke", "cpu", None, CELL)
    trainer = ppo.make_train(mjx_race.make("MultiHopper", 2), spec.cfg.replace(policy_sharing="separate"))
    seeds = _separate_policies(trainer, 2)
    meta = policy_file.describe(trainer, 2, 0, "relative", "2A-Sp-Decent-Comp")
    path = policy_file.save_policies(str(tmp_path), meta, policy_file.policy_arrays(seeds))
    assert os.path.basename(path) == policy_file.POLICY_FILE
    race_obs = _observations(trainer.env.obs_size, (8, 2))
    seed_state = jax.tree.map(lambda x: x[1], seeds)
    both = np.asarray(policy_action(trainer, seed_state, race_obs))
    for racer in (0, 1):
        policy = ppo.load_policy(path, seed=1, racer=racer)
        alone = policy_action(trainer, seed_state, race_obs[:, racer : racer + 1], first_only=True, racer=racer)
        np.testing.assert_allclose(policy(race_obs[:, racer]), np.asarray(alone)[:, 0], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(policy.race(race_obs), both, rtol=1e-6, atol=1e-6)
    assert ppo.load_policy(path).racer == meta.default_racer == 0 and meta.racers == 2
    swapped = np.asarray(policy_action(trainer, seed_state, race_obs[:, ::-1]))  # racer 1's policy on racer 0's obs
    assert not np.allclose(both[:, 0], swapped[:, 1])


def _separate_policies(trainer, seeds: int) -> policy_file.PolicyParams:
    """[S, N] fresh actors and normalisers of random statistics (what a TrainState holds)."""
    n, d = trainer.env.num_racers, trainer.env.obs_size
    keys = jax.random.split(jax.random.PRNGKey(0), (seeds, n))
    actor = jax.vmap(jax.vmap(lambda k: trainer.actor_net.init(k, jnp.zeros(d))))(keys)
    mean = jax.random.normal(jax.random.PRNGKey(2), (seeds, n, d))
    var = jnp.exp(jax.random.normal(jax.random.PRNGKey(3), (seeds, n, d)))
    return policy_file.PolicyParams(actor, networks.Normalizer(mean, var, jnp.full((seeds, n), 100.0)))


# ---------------------------------------------------------------- ONNX

ONNX_OBSERVATIONS = 1000
ONNX_TOLERANCE = 1e-5
# one Gymnasium episode from an ONNX model, in a process that must never import JAX
JAX_FREE_EPISODE = """
import json, sys
import gymnasium, numpy as np, onnxruntime
session = onnxruntime.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
meta = json.loads(session.get_modelmeta().custom_metadata_map["policy_meta"])
env = gymnasium.make(meta["gym_id"])
obs, _ = env.reset(seed=0)
pad = np.zeros(meta["obs"]["obs_size"] - meta["obs"]["proprio_size"], np.float32)
total, steps, done = 0.0, 0, False
while not done:
    full = np.concatenate([obs.astype(np.float32), pad])[None]
    action = session.run(None, {"obs": full})[0][0]
    obs, reward, terminated, truncated, _ = env.step(action.astype(np.float64))
    total, steps, done = total + reward, steps + 1, terminated or truncated
assert "jax" not in sys.modules, sorted(m for m in sys.modules if m.startswith("jax"))
print(json.dumps({"return": total, "steps": steps}))
"""


def _onnx_matches(path: str, out_dir) -> None:
    """Every model `write_onnx` writes of the policy file at `path` against its JAX policy."""
    ort = pytest.importorskip("onnxruntime")
    from ppo.onnx_export import write_onnx

    meta, _ = policy_file.read_policies(path)
    models = write_onnx(path, str(out_dir))
    assert len(models) == meta.seeds * meta.racers
    obs = _observations(meta.obs.obs_size, (ONNX_OBSERVATIONS,)) * 3.0  # past the normaliser's clip too
    for model, (seed, racer) in zip(models, [(s, r) for s in range(meta.seeds) for r in range(meta.racers)]):
        session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
        ours = ppo.load_policy(path, seed=seed, racer=racer)(obs)
        np.testing.assert_allclose(session.run(None, {"obs": obs})[0], ours, rtol=0, atol=ONNX_TOLERANCE)


def test_onnx_models_act_as_the_jax_policy(cell, tmp_path):
    _, folder = cell
    _onnx_matches(str(folder), tmp_path)


@pytest.mark.slow
def test_onnx_models_of_beta_and_separate_policies_act_as_the_jax_policy(tmp_path):
    """HalfCheetah's Beta (its mean in the box), and one policy per racer with its rivals at a fixed
    scale, from fresh parameters."""
    (spec,) = cli.cells_of("smoke", "cpu", None, CELL)
    cases = (
        ("MultiHalfCheetah", {"distribution": "beta"}),
        ("MultiHopper", {"policy_sharing": "separate", "rival_obs": "fixed_scale", "rival_x_scale": 10.0, "rival_v_scale": 0.5}),
    )
    for task, fields in cases:
        trainer = ppo.make_train(mjx_race.make(task, 2), spec.cfg.replace(**fields))
        params = _separate_policies(trainer, 2) if trainer.separate else _shared_policies(trainer, 2)
        meta = policy_file.describe(trainer, 2, 0, "relative")
        path = policy_file.save_policies(str(tmp_path / f"{task}.msgpack"), meta, policy_file.policy_arrays(params))
        _onnx_matches(path, tmp_path / task)


def _shared_policies(trainer, seeds: int) -> policy_file.PolicyParams:
    """[S] fresh actors with a trained-looking last layer (Beta means away from the box's middle)."""
    one = _separate_policies(trainer, seeds)
    pick = jax.tree.map(lambda x: x[:, 0], one)
    actor = jax.tree.map(lambda x: x * 30.0 if x.ndim == 3 and x.shape[-1] != 64 else x, pick.actor)
    return policy_file.PolicyParams(actor, pick.normalizer)


def test_an_onnx_model_runs_a_gymnasium_episode_without_jax(cell, tmp_path):
    import json
    import subprocess
    import sys

    pytest.importorskip("onnxruntime")
    _, folder = cell
    assert cli.main(["export", str(folder), "--onnx", str(tmp_path)])[1:] == [
        str(tmp_path / "seed_0.onnx"),
        str(tmp_path / "seed_1.onnx"),
    ]
    done = subprocess.run(
        [sys.executable, "-c", JAX_FREE_EPISODE, str(tmp_path / "seed_0.onnx")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    episode = json.loads(done.stdout.strip().splitlines()[-1])
    assert episode["steps"] > 1 and np.isfinite(episode["return"])


# ---------------------------------------------------------------- TensorBoard


def _events(run) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value)]} of a run's event files, read back through their TFRecord framing
    (u64 length, u32 CRC, the Event proto, u32 CRC) with tensorboardX's own protos."""
    import struct

    from tensorboardX.proto import event_pb2

    out = {}
    for path in sorted(run.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at : at + 8])
            event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
            at += 12 + length + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


@pytest.mark.slow
def test_tensorboard_writes_every_cell_and_seeds_curves(cell, tmp_path):
    pytest.importorskip("tensorboardX")
    from sweeps.records import read_jsonl, read_metrics

    spec, folder = cell
    runs = cli.main(["tensorboard", str(folder.parent), "--logdir", str(tmp_path)])
    assert runs == [str(tmp_path / CELL / f"seed_{s}") for s in range(spec.seeds)]
    metrics = [r for r in read_metrics(folder) if r["seed"] == 1]
    evals = [r for r in read_jsonl(folder / "evals.jsonl") if r["seed"] == 1]
    events = _events(tmp_path / CELL / "seed_1")
    for name in ("episode_return", "policy_loss", "value_loss", "approx_kl", "entropy"):
        assert events[f"train/{name}"] == [(r["env_steps"], pytest.approx(r[name], rel=1e-6)) for r in metrics]
    for name in ("eval_return", "steps_per_second"):
        assert events[f"eval/{name}"] == [(r["env_steps"], pytest.approx(r[name], rel=1e-6)) for r in evals]
    cli.main(["tensorboard", str(folder.parent), "--logdir", str(tmp_path)])  # again: rewritten, not appended
    assert len(_events(tmp_path / CELL / "seed_1")["train/policy_loss"]) == len(metrics)
