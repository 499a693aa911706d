"""The race: N robots of one kind in one world (MJX or MuJoCo's C engine), each seeing its rivals'
gaps, with Gymnasium v5's observations, rewards and health rules per racer.

`RaceEnv` implements `base.Env`: `reset(key) -> RaceState` and `step_env(state, action) ->
RaceState` are pure and jittable; batched worlds come from `jax.vmap` over states. Every per-racer
array has a leading racer axis N. `make` wraps it for learners (auto-reset, episode statistics).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_race import backends
from mjx_race import physics as physics_lib
from mjx_race.base import (  # noqa: F401 (EpisodeStats, PAIR_SIZE: re-exported)
    PAIR_SIZE,
    Env,
    EpisodeStats,
    RaceState,
    RewardTerms,
    Wrapper,
    fresh_stats,
    split_step_key,
    wrap,
)
from mjx_race.physics import RacerView
from mjx_race.tasks import TASKS, PhysicsProfile, TaskConfig

COMPETITION_MODES = ("relative", "none", "noise")
LAYOUTS = ("vmap", "shared")
BACKENDS = ("auto", "mjx", "c")
DEFAULT_LAYOUT = "vmap"  # about 2x faster than `shared` at N = 5 on CPU (benchmarks/env_throughput.py)
# `shared` needs a solver that stops at its tolerance, not at its iteration cap: at 30 / 30 its
# racers step as the `vmap` layout's do (tests/test_env_semantics.py, to 1e-4 over 5 steps).
SHARED_MIN_ITERATIONS = 30
ACTUATOR_QFRC_SKIP = 6  # Humanoid's observation drops the free joint's 6 actuator-force dofs
ENV_OPTIONS = ("layout", "noise_scale", "obs_slots", "exact_contact_forces")
# MuJoCo's own bound on a sane simulation value (mjMAXVAL, what mj_checkPos/Vel/Acc test): a racer
# whose qpos or qvel leaves it has diverged, even while still finite in float32.
MAX_PHYSICS_VALUE = 1e10


class RaceEnv(Env):
    """A race of `num_racers` copies of one robot: the contract's bare env. `mjx_race.make` builds
    it inside its wrappers (`base.wrap`).

    Attributes:
      task: the robot's `TaskConfig` (overrides applied).
      num_racers: N, the racers of one world.
      competition: `relative`, `none` or `noise`: what the competitive part of the obs holds.
      layout: `vmap` (N single-robot models) or `shared` (one model with N robots in lanes).
      obs_slots: racers described by the competitive part (N, or N_train in `eval_env()`).
      proprio_size, action_size, obs_size: sizes of one racer's s_i, action and [s_i, o_i].
      dt: seconds per environment step.
    """

    def __init__(
        self,
        task_name: str,
        task: TaskConfig,
        num_racers: int,
        competition: str,
        layout: str = DEFAULT_LAYOUT,
        noise_scale: float = 1.0,
        obs_slots: int | None = None,
        backend: str = "mjx",
        exact_contact_forces: bool = False,
    ):
        self.task_name, self.task, self.num_racers = task_name, task, num_racers
        self.episode_length = task.episode_length
        self.competition, self.layout, self.noise_scale = competition, layout, noise_scale
        self.obs_slots = num_racers if obs_slots is None else obs_slots
        self.backend, self.exact_contact_forces = backend, exact_contact_forces
        self.physics = backends.make_physics(task, num_racers, layout, read_fields(task), backend, exact_contact_forces)
        single = physics_lib.single_model(task)
        self.nq, self.nv, self.action_size = single.nq, single.nv, single.nu
        self.dt = float(single.opt.timestep * task.frame_skip)
        self.action_low = jnp.asarray(single.actuator_ctrlrange[:, 0], jnp.float32)
        self.action_high = jnp.asarray(single.actuator_ctrlrange[:, 1], jnp.float32)
        self._body_mass = jnp.asarray(single.body_mass, jnp.float32)
        self._init_qpos = jnp.asarray(single.qpos0, jnp.float32)
        self.proprio_size = int(proprio_obs(task, _rest_view(single)).shape[0])

    def __repr__(self):
        return (
            f"RaceEnv({self.task_name}, num_racers={self.num_racers}, "
            f"competition={self.competition!r}, layout={self.layout!r}, backend={self.backend!r})"
        )

    def spec(self, competition: str | None = None) -> dict:
        """What `mjx_race.make(**spec)` needs to build this env again (JSON-ready); `competition`
        (one of COMPETITION_MODES, default this env's) names the mode it is built in."""
        competition = self.competition if competition is None else _known_competition(competition)
        base = TASKS[self.task_name]
        overrides = {
            f.name: getattr(self.task, f.name)
            for f in dataclasses.fields(base)
            if f.name != "physics" and getattr(self.task, f.name) != getattr(base, f.name)
        }
        default = default_physics(base, self.backend)
        overrides.update(
            {
                f.name: getattr(self.task.physics, f.name)
                for f in dataclasses.fields(default)
                if getattr(self.task.physics, f.name) != getattr(default, f.name)
            }
        )
        return dict(
            task=self.task_name,
            num_racers=self.num_racers,
            competition=competition,
            layout=self.layout,
            noise_scale=self.noise_scale,
            obs_slots=self.obs_slots,
            backend=self.backend,
            exact_contact_forces=self.exact_contact_forces,
            **overrides,
        )

    def eval_env(self) -> "RaceEnv":
        """The one-racer environment of the paper's evaluation: obs [s, zeros(2 N_train)]."""
        return RaceEnv(
            self.task_name,
            self.task,
            1,
            "none",
            self.layout,
            self.noise_scale,
            self.obs_slots,
            self.backend,
            self.exact_contact_forces,
        )

    # ---------------------------------------------------------------- reset

    def reset(self, key: jax.Array, competition: jax.Array | int | None = None) -> RaceState:
        """A new world: every racer at x = 0 of its lane with Gymnasium's reset noise.

        `competition` (an index in COMPETITION_MODES, default this env's mode) is data, carried in
        the state: one compiled program serves every mode, so cells of a sweep that differ only in
        it (3A-Sh-Decent, -Noi, -Comp) share their compilation.
        """
        key, world_key, obs_key = jax.random.split(key, 3)
        competition = jnp.asarray(self.competition_index if competition is None else competition, jnp.int32)
        data = self._fresh_data(world_key)
        view = self.physics.view(data)
        x = forward_position(self.task, view, self._body_mass)
        zeros = jnp.zeros(self.num_racers)
        racing = jnp.ones(self.num_racers, bool)
        obs = self._observe(view, x, zeros, obs_key, competition)
        return RaceState(
            data=data,
            obs=obs,
            final_obs=obs,
            reward=zeros,
            terminated=~racing,
            truncated=~racing,
            raced=racing,
            racing=racing,
            nonfinite=~racing,
            done=jnp.array(False),
            x=x,
            v=zeros,
            x_start=x,
            held_qpos=view.qpos,
            step_count=jnp.array(0, jnp.int32),
            competition=competition,
            terms=RewardTerms(zeros, zeros, zeros, zeros),
            episode=fresh_stats(self.num_racers),
            key=key,
        )

    def _fresh_data(self, key: jax.Array) -> mjx.Data:
        qpos_key, qvel_key = jax.random.split(key)
        n, scale = self.num_racers, self.task.reset_noise_scale
        qpos = self._init_qpos + jax.random.uniform(qpos_key, (n, self.nq), minval=-scale, maxval=scale)
        if self.task.qvel_noise == "normal":
            qvel = scale * jax.random.normal(qvel_key, (n, self.nv))
        else:
            qvel = jax.random.uniform(qvel_key, (n, self.nv), minval=-scale, maxval=scale)
        return self.physics.init(qpos, qvel)

    # ---------------------------------------------------------------- step

    def step_env(self, state: RaceState, action: jax.Array) -> RaceState:
        """Advances every racer by one environment step under action [N, action_size], no reset.

        A racer whose action, physics state or observation is non-finite (a NaN action, a diverged
        physics step, a MuJoCo warning or error on the `c` backend) is out at this step, like a
        fall: terminated, reward 0, held at its last finite state, seen by its rivals there with
        zero velocity, its observation row its last finite one; `nonfinite` marks it.
        """
        expected = (self.num_racers, self.action_size)
        if tuple(action.shape) != expected:
            raise ValueError(f"action must have shape {expected}, got {tuple(action.shape)}")
        racing = state.racing
        sane_action = jnp.all(jnp.isfinite(action), axis=-1)
        action = jnp.where(racing[:, None] & sane_action[:, None], jnp.clip(action, self.action_low, self.action_high), 0.0)
        data = self.physics.step(state.data, action)
        view = self.physics.view(data)
        key, obs_key, _ = split_step_key(state.key)
        x_now = forward_position(self.task, view, self._body_mass)
        proprio = jax.vmap(proprio_obs, (None, 0))(self.task, view)
        sane = sane_action & ~self.physics.fault(data) & _sane_rows(view.qpos, view.qvel, x_now[:, None], proprio)
        stepped = racing & sane  # raced this step and came out finite
        velocity = (x_now - state.x) / self.dt
        healthy = jax.vmap(is_healthy, (None, 0))(self.task, view) & sane
        terms = jax.tree.map(lambda t: jnp.where(stepped, t, 0.0), reward_terms(self.task, view, action, velocity, healthy))
        racing_next = racing & healthy
        x = jnp.where(stepped, x_now, state.x)
        v = jnp.where(racing_next, velocity, 0.0)
        competitive = self._competitive(x, v, obs_key, state.competition, racing_next)
        obs = jnp.where(stepped[:, None], jnp.concatenate([proprio, competitive], -1), state.obs)
        held_qpos = jnp.where(stepped[:, None], view.qpos, state.held_qpos)
        data = self.physics.hold(data, ~racing_next, held_qpos, clear_warmstart=~sane)
        return self._stepped(state, data, obs, terms, racing, racing_next, healthy, sane, x, v, held_qpos, key)

    def _stepped(self, state, data, obs, terms, racing, racing_next, healthy, sane, x, v, held_qpos, key) -> RaceState:
        """The state after a step, before any auto-reset."""
        step_count = state.step_count + 1
        time_up = step_count >= self.task.episode_length
        return state.replace(
            data=data,
            obs=obs,
            final_obs=obs,
            reward=terms.total(),
            terminated=racing & ~healthy,
            truncated=racing_next & time_up,
            raced=racing,
            racing=racing_next,
            nonfinite=racing & ~sane,
            done=time_up | ~jnp.any(racing_next),
            x=x,
            v=v,
            held_qpos=held_qpos,
            step_count=step_count,
            terms=terms,
            key=key,
        )

    # ---------------------------------------------------------------- observation

    def _observe(self, view: RacerView, x: jax.Array, v: jax.Array, key: jax.Array, competition: jax.Array) -> jax.Array:
        """[N, obs_size]: each racer's proprioceptive state, then its competitive part."""
        proprio = jax.vmap(proprio_obs, (None, 0))(self.task, view)
        return jnp.concatenate([proprio, self._competitive(x, v, key, competition)], axis=-1)

    @property
    def competition_index(self) -> int:
        """This env's mode as the index in COMPETITION_MODES that states carry."""
        return competition_index(self.competition)  # the module's function: checks the mode too

    def _competitive(
        self, x: jax.Array, v: jax.Array, key: jax.Array, competition=None, racing: jax.Array | None = None
    ) -> jax.Array:
        """[N, 2 * obs_slots] competitive observation o_i = [x_j - x_i, v_j - v_i for all j], zeros,
        or noise, by `competition` (an index in COMPETITION_MODES; default this env's); with
        `hide_fallen_rivals`, zero in the slots of racers not `racing` ([N], default all)."""
        competition = self.competition_index if competition is None else competition
        shape = (self.num_racers, PAIR_SIZE * self.obs_slots)
        zeros = jnp.zeros(shape)
        # the evaluation env pads a lone racer to the training race's size: nothing to compare
        relative = competitive_obs(x, v) if self.obs_slots == self.num_racers else zeros
        if self.task.hide_fallen_rivals and racing is not None and self.obs_slots == self.num_racers:
            # a static choice: off, the program is today's
            relative = jnp.where(jnp.repeat(racing, PAIR_SIZE)[None, :], relative, 0.0)
        noise = self.noise_scale * jax.random.normal(key, shape)
        modes = {"relative": relative, "none": zeros, "noise": noise}
        return jnp.select([competition == i for i in range(len(COMPETITION_MODES))], [modes[m] for m in COMPETITION_MODES])


def _rest_view(model: mujoco.MjModel) -> RacerView:
    """A RacerView of one racer at the model's rest state, for sizing the observation."""
    mj_data = mujoco.MjData(model)
    return RacerView(
        qpos=jnp.asarray(mj_data.qpos),
        qvel=jnp.asarray(mj_data.qvel),
        xpos=jnp.asarray(mj_data.xpos),
        xipos=jnp.asarray(mj_data.xipos),
        cinert=jnp.asarray(mj_data.cinert),
        cvel=jnp.asarray(mj_data.cvel),
        cfrc_ext=jnp.asarray(mj_data.cfrc_ext),
        qfrc_actuator=jnp.asarray(mj_data.qfrc_actuator),
    )


def _sane_rows(*rows: jax.Array) -> jax.Array:
    """[N] whether every entry of each racer's rows [N, ...] is finite and within MAX_PHYSICS_VALUE."""
    ok = [jnp.all(jnp.isfinite(r) & (jnp.abs(r) < MAX_PHYSICS_VALUE), axis=-1) for r in rows]
    return functools.reduce(jnp.logical_and, ok)


# -------------------------------------------------------------------- task functions (one racer)


def competitive_obs(x: jax.Array, v: jax.Array) -> jax.Array:
    """[N, 2N]: row i is [x_j - x_i, v_j - v_i] for j = 0..N-1, from x [N] and v [N]."""
    pairs = jnp.stack([x[None, :] - x[:, None], v[None, :] - v[:, None]], axis=-1)  # [N, N, 2]
    return pairs.reshape(x.shape[0], -1)


def proprio_obs(task: TaskConfig, view: RacerView) -> jax.Array:
    """Gymnasium v5's `_get_obs()` of one racer (view without the racer axis); with
    `observe_own_x`, the root's x first."""
    own_x = [view.qpos[:1]] if task.observe_own_x else []
    blocks = own_x + [view.qpos[task.excluded_qpos :], jnp.clip(view.qvel, -task.clip_qvel, task.clip_qvel)]
    lo, hi = task.contact_force_range
    extras = {
        "cfrc_ext_clipped": lambda: jnp.clip(view.computed("cfrc_ext")[1:], lo, hi).ravel(),
        "cinert": lambda: view.computed("cinert")[1:].ravel(),
        "cvel": lambda: view.computed("cvel")[1:].ravel(),
        "qfrc_actuator": lambda: view.computed("qfrc_actuator")[ACTUATOR_QFRC_SKIP:],
        "cfrc_ext": lambda: view.computed("cfrc_ext")[1:].ravel(),
    }
    blocks += [extras[name]() for name in task.obs_extras]
    return jnp.concatenate(blocks).astype(jnp.float32)


def read_fields(task: TaskConfig) -> frozenset[str]:
    """The RacerView fields beyond qpos and qvel that the task's observation and reward read
    (`proprio_obs`, `forward_position`, `reward_terms`): the `c` backend computes only these."""
    measure = {"main_body_x": {"xpos"}, "mass_center_x": {"xipos"}}.get(task.forward_measure, set())
    extras = {"cfrc_ext" if name.startswith("cfrc_ext") else name for name in task.obs_extras}
    contact = {"cfrc_ext"} if task.contact_cost_weight > 0 else set()
    return frozenset(measure | extras | contact)


def forward_position(task: TaskConfig, view: RacerView, body_mass: jax.Array) -> jax.Array:
    """[N] forward position of each racer, measured as the task's Gymnasium reward measures it."""
    if task.forward_measure == "main_body_x":
        return view.computed("xpos")[:, 1, 0]
    if task.forward_measure == "mass_center_x":
        return jnp.einsum("b,nb->n", body_mass, view.computed("xipos")[..., 0]) / jnp.sum(body_mass)
    return view.qpos[:, 0]


def is_healthy(task: TaskConfig, view: RacerView) -> jax.Array:
    """Gymnasium v5's `is_healthy` of one racer; always true for tasks without a health check."""
    qpos, qvel = view.qpos, view.qvel
    z_lo, z_hi = task.healthy_z_range
    if task.health_check == "none":
        return jnp.array(True)
    if task.health_check == "ant":
        state = jnp.concatenate([qpos, qvel])
        return jnp.all(jnp.isfinite(state)) & (z_lo <= qpos[2]) & (qpos[2] <= z_hi)
    if task.health_check == "humanoid":
        return (z_lo < qpos[2]) & (qpos[2] < z_hi)
    a_lo, a_hi = task.healthy_angle_range
    healthy = (z_lo < qpos[1]) & (qpos[1] < z_hi) & (a_lo < qpos[2]) & (qpos[2] < a_hi)
    if task.health_check == "hopper":
        s_lo, s_hi = task.healthy_state_range
        state = jnp.concatenate([qpos, qvel])[2:]
        healthy &= jnp.all((s_lo < state) & (state < s_hi))
    return healthy


def reward_terms(task: TaskConfig, view: RacerView, action: jax.Array, velocity: jax.Array, healthy: jax.Array) -> RewardTerms:
    """Gymnasium v5's weighted reward terms for racers [N] (costs are negative terms)."""
    contact_cost = jnp.zeros_like(velocity)  # tasks without a contact cost need no contact forces
    if task.contact_cost_weight > 0:
        sq_forces = jnp.square(jnp.clip(view.computed("cfrc_ext"), *task.contact_force_range))
        contact_cost = task.contact_cost_weight * jnp.sum(sq_forces, axis=(1, 2))
    return RewardTerms(
        forward=task.forward_reward_weight * velocity,
        ctrl=-task.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1),
        contact=-jnp.clip(contact_cost, *task.contact_cost_range),
        survive=task.healthy_reward * healthy.astype(jnp.float32),
    )


# -------------------------------------------------------------------- construction


def default_physics(task: TaskConfig, backend: str) -> PhysicsProfile:
    """The task's physics profile on `backend`: on MJX our fast stable one; in C, where a converged
    solver costs nearly nothing, Gymnasium's solver options (`TaskConfig.c_physics`; docs/physics.md: the
    backends' profiles)."""
    return task.c_physics if backend == "c" else task.physics


PROFILE_NAMES = ("mjx", "c", "gymnasium")


def named_physics(task: TaskConfig, name: str) -> PhysicsProfile:
    """A profile by name: a backend's default (`mjx`, `c`) or Gymnasium's exact options."""
    if name not in PROFILE_NAMES:
        raise ValueError(f"unknown physics profile {name!r}; allowed: {list(PROFILE_NAMES)}")
    return task.gymnasium_physics if name == "gymnasium" else default_physics(task, name)


def gymnasium_options(task: TaskConfig | str) -> dict:
    """`mjx_race.make` overrides that run Gymnasium's exact physics options (on the `c` backend:
    Gymnasium's env, to float32 rounding)."""
    task = TASKS[task] if isinstance(task, str) else task
    return dataclasses.asdict(task.gymnasium_physics)


def resolve_backend(backend: str) -> str:
    """`auto` -> `c` when JAX sees only CPU devices, else `mjx` (the accelerator path)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; allowed: {list(BACKENDS)}")
    if backend != "auto":
        return backend
    return "c" if all(d.platform == "cpu" for d in jax.devices()) else "mjx"


def _split_overrides(task: TaskConfig, overrides: dict, backend: str) -> tuple[TaskConfig, dict]:
    """Applies task and physics overrides (to the backend's default profile); returns the task
    and the environment options."""
    task_keys = {f.name for f in dataclasses.fields(TaskConfig)} - {"name", "xml_file", "physics"}
    physics_keys = {f.name for f in dataclasses.fields(PhysicsProfile)}
    allowed = sorted(task_keys | physics_keys | set(ENV_OPTIONS))
    unknown = sorted(set(overrides) - set(allowed))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown}; allowed: {allowed}")
    physics = dataclasses.replace(default_physics(task, backend), **{k: v for k, v in overrides.items() if k in physics_keys})
    task = dataclasses.replace(task, physics=physics, **{k: v for k, v in overrides.items() if k in task_keys})
    task.validate()
    return task, {k: v for k, v in overrides.items() if k in ENV_OPTIONS}


def _check_converged(profile: PhysicsProfile) -> None:
    """`shared` steps all racers in one solver (one line search, one convergence test for all
    dofs): unless it converges, racer i's step depends on racer j's contacts."""
    if profile.iterations < SHARED_MIN_ITERATIONS or profile.ls_iterations < SHARED_MIN_ITERATIONS:
        raise ValueError(
            f"layout='shared' couples the racers through one constraint solver, so it needs a "
            f"converged one: iterations={profile.iterations}, ls_iterations={profile.ls_iterations} "
            f"are below {SHARED_MIN_ITERATIONS}; pass iterations={SHARED_MIN_ITERATIONS}, "
            f"ls_iterations={SHARED_MIN_ITERATIONS} (or more), or use layout='vmap'"
        )


def _known_competition(competition: str) -> str:
    if competition not in COMPETITION_MODES:
        raise ValueError(f"unknown competition {competition!r}; allowed: {list(COMPETITION_MODES)}")
    return competition


def competition_index(competition: str) -> int:
    """The index in COMPETITION_MODES that states carry for `competition` (an unknown mode raises,
    naming the allowed ones)."""
    return COMPETITION_MODES.index(_known_competition(competition))


def make(task: str, num_racers: int = 3, competition: str = "relative", backend: str = "auto", **overrides) -> Wrapper:
    """Builds the race of `num_racers` copies of `task`'s robot, auto-reset and with episode
    statistics (`base.wrap`; `.unwrapped` is the bare `RaceEnv`).

    Args:
      task: one of `mjx_race.TASKS` (`MultiHopper`, ...).
      num_racers: N >= 1 robots in the world.
      competition: `relative` ([x_j - x_i, v_j - v_i]), `none` (zeros) or `noise` (N(0, 1) noise).
      backend: `mjx` (MJX, the accelerator path), `c` (MuJoCo's C engine through `mujoco.batch`,
        by default with Gymnasium's solver options and, on Hopper and Walker2d, Euler:
        `TaskConfig.c_physics`; `**gymnasium_options(task)` for Gymnasium's exact ones) or `auto`
        (`c` on a CPU-only JAX, else `mjx`).
      **overrides: any `TaskConfig` field (`ctrl_cost_weight=...`, `episode_length=...`), any
        `PhysicsProfile` field (`integrator=`, `solver=`, `iterations=`, `ls_iterations=`),
        `layout` (`vmap` | `shared`; `shared` needs iterations and ls_iterations >=
        SHARED_MIN_ITERATIONS), `noise_scale`, or `obs_slots` (racers the competitive part
        describes, default N; more pads it with zeros, as `eval_env()` does), or
        `exact_contact_forces` (`c` backend under RK4: Gymnasium's cfrc_ext exactly, slower).
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")
    if not isinstance(num_racers, (int, np.integer)) or num_racers < 1:
        raise ValueError(f"num_racers must be an integer >= 1, got {num_racers!r}")
    _known_competition(competition)
    backend = resolve_backend(backend)
    config, options = _split_overrides(TASKS[task], overrides, backend)
    layout = options.get("layout", DEFAULT_LAYOUT)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; allowed: {list(LAYOUTS)}")
    if layout == "shared":
        _check_converged(config.physics)
    obs_slots = options.get("obs_slots", num_racers)
    if not isinstance(obs_slots, (int, np.integer)) or obs_slots < num_racers:
        raise ValueError(f"obs_slots must be an integer >= num_racers={num_racers}, got {obs_slots!r}")
    return wrap(
        RaceEnv(
            task,
            config,
            int(num_racers),
            competition,
            layout,
            options.get("noise_scale", 1.0),
            int(obs_slots),
            backend,
            bool(options.get("exact_contact_forces", False)),
        )
    )


def from_spec(spec: dict) -> Wrapper:
    """`make` from `RaceEnv.spec()`, also after a JSON round trip (lists back to tuples)."""
    spec = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}
    spec.setdefault("backend", "mjx")  # specs written before the `c` backend existed
    return make(**spec)
