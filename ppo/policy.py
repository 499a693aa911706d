"""Trained policies as files: each seed's final actor and observation normaliser, with what a
user needs to run them (`load_policy`), and without a checkpoint.

Format: flax msgpack (`flax.serialization`), one file per cell, POLICY_FILE. Chosen over
safetensors because the actor is a nested parameter tree (flax's `{"params": {"MLP_0": ...}}`,
with a leading seed axis and, for one policy per racer, a racer axis) that msgpack stores as it is
and restores bit for bit, and the metadata (nested: env spec, config) goes beside it as JSON text;
safetensors holds a flat {name: tensor} map with string-only metadata and would be a new pinned
dependency, for no gain at this size (float32 weights barely compress; a cell's file is the
weights' bytes and a few kB of metadata). Runtimes without JAX take the ONNX export instead.

File layout (a msgpack map): `format` (FORMAT), `meta` (a `PolicyMeta` as JSON), `actor` (the
actor's parameter tree, every leaf [S, ...], or [S, N, ...] when `separate`) and `normalizer`
(`mean`, `var` [S(, N), D], `count` [S(, N)]).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from mjx_race.base import Env, RaceState
from ppo import networks

POLICY_FILE = "policies.msgpack"
FORMAT = "mjx_race-policies-1"  # bumped whenever the layout above changes
COMPETITIVE_LAYOUT = (
    "[x_j - x_i, v_j - v_i] for j = 0..obs_slots-1 (forward position and velocity "
    "gaps to each racer j, the racer's own pair zero); zeros when alone or `none`, "
    "N(0, noise_scale) noise for `noise`"
)


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    """One racer's observation [obs_size]: Gymnasium v5's [proprio_size], then the competitive part
    [competitive_start:obs_size], PAIR_SIZE entries per slot of `obs_slots` (`layout`)."""

    proprio_size: int
    obs_slots: int
    obs_size: int
    layout: str = COMPETITIVE_LAYOUT

    @property
    def competitive_start(self) -> int:
        return self.proprio_size


@dataclasses.dataclass(frozen=True)
class PolicyMeta:
    """What a policy file says about its policies (JSON in the file; see the module docstring)."""

    task: str  # mjx_race task, e.g. `MultiHopper`
    gym_id: str  # Gymnasium's env of the robot, e.g. `Hopper-v5`
    num_racers: int  # N of the race it trained in
    competition: str  # the race's competition mode (`mjx_race.COMPETITION_MODES`)
    variant: str | None  # the sweep's variant name (e.g. `3A-Sh-Decent-Comp`), None outside a sweep
    policy_sharing: str  # `shared` (one policy) or `separate` (one per racer: `racers` of them)
    critic_input: str
    seeds: int  # S, seed s's policy at index s
    racers: int  # policies per seed: N when `separate`, else 1
    default_racer: int  # the one `load_policy` runs alone (racer 0, as `ppo.evaluate` does)
    update: int  # updates trained
    obs: ObsLayout
    action_size: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    distribution: str  # `gaussian` (the mean acts) or `beta` (the mean in the box acts)
    hidden_sizes: tuple[int, ...]
    normalize_obs: bool  # obs -> clip((obs - mean) / sqrt(var + var_eps), +-obs_clip) first
    obs_clip: float
    var_eps: float
    code_version: str  # the commit that trained it
    env: dict  # `RaceEnv.spec()` of the race: `mjx_race.from_spec` builds it again
    config: dict  # `PPOConfig.to_record()`: `ppo.make_train` builds its trainer again

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> "PolicyMeta":
        raw = json.loads(text)
        raw["obs"] = ObsLayout(**raw["obs"])
        for name in ("action_low", "action_high", "hidden_sizes"):
            raw[name] = tuple(raw[name])
        return cls(**raw)


def describe(
    trainer, seeds: int, update: int, competition: str, variant: str | None = None, code_version: str = "unknown"
) -> PolicyMeta:
    """The PolicyMeta of `seeds` seeds of `trainer` (a `ppo.Trainer`) in `competition` mode."""
    env, cfg = trainer.env, trainer.cfg
    return PolicyMeta(
        task=env.task_name,
        gym_id=env.task.name,
        num_racers=env.num_racers,
        competition=competition,
        variant=variant,
        policy_sharing=cfg.policy_sharing,
        critic_input=cfg.critic_input,
        seeds=seeds,
        racers=env.num_racers if trainer.separate else 1,
        default_racer=0,
        update=int(update),
        obs=ObsLayout(env.proprio_size, env.obs_slots, env.obs_size),
        action_size=env.action_size,
        action_low=tuple(np.asarray(env.action_low).tolist()),
        action_high=tuple(np.asarray(env.action_high).tolist()),
        distribution=cfg.distribution,
        hidden_sizes=tuple(cfg.hidden_sizes),
        normalize_obs=cfg.normalize_obs,
        obs_clip=networks.OBS_CLIP,
        var_eps=networks.VAR_EPS,
        code_version=code_version,
        env=env.spec(competition),
        config=cfg.to_record(),
    )


def policy_arrays(state) -> dict:
    """{actor, normalizer} of a seed-batched TrainState [S, ...] as host numpy trees."""
    tree = {"actor": state.actor, "normalizer": dataclasses.asdict(state.normalizer)}
    if jax.process_count() > 1:  # seeds sharded over processes: every process joins the gather
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def save_policies(path: str, meta: PolicyMeta, arrays: dict) -> str:
    """Writes `arrays` (`policy_arrays`) with `meta` to `path` (a file, or a folder: its
    POLICY_FILE), whole or not at all; returns the file's path."""
    from mjx_race.atomic import atomic_path

    path = _file(path)
    _check_shapes(meta, arrays)
    payload = {"format": FORMAT, "meta": meta.to_json(), **arrays}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))
    return path


def _check_shapes(meta: PolicyMeta, arrays: dict) -> None:
    lead = (meta.seeds, meta.racers) if meta.policy_sharing == "separate" else (meta.seeds,)
    for name, x in jax.tree_util.tree_flatten_with_path(arrays)[0]:
        if np.shape(x)[: len(lead)] != lead:
            raise ValueError(
                f"policy leaf {jax.tree_util.keystr(name)} is {np.shape(x)}: expected a "
                f"leading {lead} (seeds{', racers' if len(lead) == 2 else ''})"
            )


def _file(path: str) -> str:
    return os.path.join(path, POLICY_FILE) if os.path.isdir(path) else path


def read_policies(path: str) -> tuple[PolicyMeta, dict]:
    """(meta, {actor, normalizer} of every seed) of a policy file or a cell folder holding one."""
    path = _file(path)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"no policy file at {path!r} (a finished sweep cell writes {POLICY_FILE}; "
            f"`python -m sweep export CELL` writes it from the cell's checkpoint)"
        )
    with open(path, "rb") as f:
        data = f.read()
    try:
        payload = serialization.msgpack_restore(data)
    except (ValueError, TypeError) as e:  # msgpack's errors for bytes that are not one msgpack object
        raise ValueError(f"{path!r} is not a policy file (a {POLICY_FILE}): {e}") from e
    if not isinstance(payload, dict) or "format" not in payload:
        held = f"a {type(payload).__name__}" + (" without a 'format' key" if isinstance(payload, dict) else "")
        raise ValueError(f"{path!r} is not a policy file (a {POLICY_FILE}): it holds {held}")
    if payload["format"] != FORMAT:
        raise ValueError(f"{path!r} is format {payload.get('format')!r}; this code reads {FORMAT!r}")
    return PolicyMeta.from_json(payload["meta"]), {k: payload[k] for k in ("actor", "normalizer")}


_NO_RACE = "a policy file's trainer has no race to reset or step: ppo.policy.evaluation_state rebuilds it"


@dataclasses.dataclass(frozen=True, eq=False)
class _PolicyEnv(Env):
    """What a `ppo.Trainer`'s policy path (`ppo.evaluate.policy_action`) reads of its env: sizes
    and the action box (`obs_size` is `Env`'s, from proprio_size and obs_slots), without building
    the race: it can neither reset nor step."""

    num_racers: int
    action_size: int
    obs_slots: int
    proprio_size: int
    action_low: jax.Array
    action_high: jax.Array

    def reset(self, key: jax.Array, competition: jax.Array | int | None = None) -> RaceState:
        raise NotImplementedError(_NO_RACE)

    def step_env(self, state: RaceState, action: jax.Array) -> RaceState:
        raise NotImplementedError(_NO_RACE)

    def eval_env(self) -> Env:
        raise NotImplementedError(_NO_RACE)

    def spec(self, competition: str | None = None) -> dict:
        raise NotImplementedError(_NO_RACE)


def policy_config(meta: PolicyMeta):
    """The file's `ppo.PPOConfig` (fields it predates at their defaults); a field this code does
    not know is an error naming the code version that wrote it."""
    from ppo.config import PPOConfig

    unknown = sorted(set(meta.config) - {f.name for f in dataclasses.fields(PPOConfig)})
    if unknown:
        raise ValueError(
            f"the policy file's config has fields this code does not know: {unknown} "
            f"(written by code version {meta.code_version}: run that code)"
        )
    return PPOConfig.from_dict(meta.config)


def policy_trainer(meta: PolicyMeta):
    """A `ppo.Trainer` of the file's config over a bare `_PolicyEnv`: its `normalize`, actor and
    `policy_action` are the training run's (whatever the config's observation options), but it
    can neither reset nor step."""
    from ppo.train import Trainer

    cfg = policy_config(meta)
    env = _PolicyEnv(
        meta.num_racers,
        meta.action_size,
        meta.obs.obs_slots,
        meta.obs.proprio_size,
        jnp.asarray(meta.action_low, jnp.float32),
        jnp.asarray(meta.action_high, jnp.float32),
    )
    return Trainer(env, cfg)


@struct.dataclass
class PolicyParams:
    """The two fields of a TrainState that `policy_action` reads (a pytree: leaves [S, ...] for
    many seeds)."""

    actor: dict
    normalizer: networks.Normalizer


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """One seed's deterministic policy: `ppo.evaluate.policy_action` (the Gaussian's mean, the
    Beta's mean in the box), clipped to the action box as the race env clips it.

    `policy(obs)`: numpy [..., proprio_size] (Gymnasium's observation: a zero competitive part is
    appended, as the paper's solo evaluation shows it) or [..., obs_size] (a racer's full race
    observation) -> numpy float32 [..., action_size], by `racer`'s policy. `policy.race(obs)`:
    [..., N, obs_size] -> [..., N, action_size], each racer by its own policy (with one shared
    policy, by it). `act` and `race_act` are the jitted JAX functions of full observations.
    """

    meta: PolicyMeta
    seed: int
    racer: int  # whose policy `__call__` and `act` run (0 unless a separate policy's other racer)
    actor: dict  # parameters, [N, ...] leaves when `separate`
    normalizer: networks.Normalizer  # [(N,) D] statistics

    @functools.cached_property
    def trainer(self):
        return policy_trainer(self.meta)

    def _clip(self, action: jax.Array) -> jax.Array:
        return jnp.clip(action, self.trainer.env.action_low, self.trainer.env.action_high)

    @functools.cached_property
    def act(self):
        """jitted [..., obs_size] -> [..., action_size] of `racer`'s policy."""
        from ppo.evaluate import policy_action

        state, trainer = PolicyParams(self.actor, self.normalizer), self.trainer  # built before tracing

        def act(obs):  # a lone racer: [..., 1, D], `racer`'s parameters, as the solo evaluation
            one = policy_action(trainer, state, obs[..., None, :], first_only=True, racer=self.racer)
            return self._clip(one[..., 0, :])

        return jax.jit(act)

    @functools.cached_property
    def race_act(self):
        """jitted [..., N, obs_size] -> [..., N, action_size]: racer i by policy i (or the shared one)."""
        from ppo.evaluate import policy_action

        state, trainer = PolicyParams(self.actor, self.normalizer), self.trainer  # built before tracing
        return jax.jit(lambda obs: self._clip(policy_action(trainer, state, obs)))

    def full_observation(self, obs: np.ndarray) -> np.ndarray:
        """[..., proprio_size] (zeros appended) or [..., obs_size] -> float32 [..., obs_size]."""
        obs, layout = np.asarray(obs, np.float32), self.meta.obs
        if obs.shape[-1] == layout.proprio_size:
            pad = np.zeros(obs.shape[:-1] + (layout.obs_size - layout.proprio_size,), np.float32)
            return np.concatenate([obs, pad], -1)
        if obs.shape[-1] != layout.obs_size:
            raise ValueError(
                f"observation of shape {obs.shape}: its last axis must be {layout.proprio_size} "
                f"({self.meta.gym_id}'s) or {layout.obs_size} (with the competitive part)"
            )
        return obs

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.act(self.full_observation(obs)))

    def race(self, obs: np.ndarray) -> np.ndarray:
        obs, n = np.asarray(obs, np.float32), self.meta.num_racers
        if obs.ndim < 2 or obs.shape[-2:] != (n, self.meta.obs.obs_size):
            raise ValueError(f"race observation of shape {obs.shape}: expected [..., {n}, {self.meta.obs.obs_size}]")
        return np.asarray(self.race_act(obs))


def load_policy(path: str, seed: int = 0, racer: int | None = None) -> Policy:
    """Seed `seed`'s deterministic policy (`Policy`) from a policy file or a cell folder; `racer`
    picks whose policy of a `separate` cell acts alone (default the file's `default_racer`)."""
    meta, arrays = read_policies(path)
    if not (isinstance(seed, (int, np.integer)) and 0 <= seed < meta.seeds):
        raise ValueError(f"seed {seed!r} out of range: {path!r} holds seeds 0..{meta.seeds - 1}")
    racer = meta.default_racer if racer is None else racer
    if not (isinstance(racer, (int, np.integer)) and 0 <= racer < meta.racers):
        raise ValueError(
            f"racer {racer!r} out of range: {path!r} holds {meta.racers} "
            f"polic{'ies' if meta.racers > 1 else 'y'} per seed (racers 0..{meta.racers - 1})"
        )
    actor, normalizer = _device_arrays(jax.tree.map(lambda x: np.asarray(x)[seed], arrays))
    return Policy(meta, int(seed), int(racer), actor, normalizer)


def _device_arrays(arrays: dict) -> tuple[dict, networks.Normalizer]:
    """(actor, Normalizer) as JAX arrays from a file's numpy trees."""
    n = arrays["normalizer"]
    normalizer = networks.Normalizer(*(jnp.asarray(n[k]) for k in ("mean", "var", "count")))
    return jax.tree.map(jnp.asarray, arrays["actor"]), normalizer


def evaluation_state(path: str):
    """(trainer, seed-batched state [S]) that `ppo.evaluate` and `ppo.evaluate.policy_action` run
    exactly as on the checkpoint's: the race and trainer rebuilt from the file's metadata, fresh
    worlds in its competition mode, the file's actors and normalisers. Critic and optimiser are a
    fresh init's: evaluate with it, never train on."""
    from mjx_race import competition_index, from_spec  # the env, only where a race is rebuilt
    from ppo.config import PPOConfig
    from ppo.train import make_train

    meta, arrays = read_policies(path)
    trainer = make_train(from_spec(meta.env), PPOConfig.from_dict(meta.config))
    keys = jax.random.split(jax.random.PRNGKey(0), meta.seeds)  # worlds only: evaluate draws its own starts
    state = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))(keys, competition_index(meta.competition))
    actor, normalizer = _device_arrays(arrays)
    # jaxlib ships no stub of its pytree module, so mypy cannot resolve PyTreeDef's comparison
    if jax.tree.structure(actor) != jax.tree.structure(state.actor):  # type: ignore[operator]
        raise ValueError(
            f"{path!r}: its actor's parameters {jax.tree.structure(actor)} are not the "
            f"config's actor's {jax.tree.structure(state.actor)}"
        )
    return trainer, state.replace(actor=actor, normalizer=normalizer, update=jnp.full(meta.seeds, meta.update))
