"""The race through the ecosystem's APIs: a PettingZoo `ParallelEnv` of N racers, a Gymnasium `Env`
of one racer, a drop-in Gymnasium `Env` of one robot (Gymnasium v5's spaces exactly), and a
Gymnasium `VectorEnv` of W one-racer worlds.

The core keeps its racer axis and pure functions; dicts keyed by agent live only here. Each
adapter steps the jitted `Env.reset` and `Env.step` (one compiled program each) and
converts at the boundary: numpy float32 observations, rewards as Python floats, `terminated` and
`truncated` kept apart, exactly as the env reports them.

    from mjx_race.adapters import RaceParallelEnv, RaceGymEnv, RaceVectorEnv
    env = RaceParallelEnv("MultiHopper", num_racers=3)       # agents racer_0 .. racer_2
    gym_env = gymnasium.make("mjx_race/MultiHopper-v0")     # registered on import
    hopper = gymnasium.make("mjx_race/Hopper-v0")           # Hopper-v5's spaces: a drop-in env
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step(
        {a: env.action_space(a).sample() for a in env.agents})
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import gymnasium
import jax
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space
from pettingzoo import ParallelEnv

from mjx_race.base import Env, RaceState, Wrapper
from mjx_race.env import RaceEnv, make
from mjx_race.physics import single_model
from mjx_race.tasks import TASKS, TaskConfig

if TYPE_CHECKING:
    from mjx_race.render import RaceRenderer

AGENT_PREFIX = "racer_"
GYM_NAMESPACE = "mjx_race"  # gymnasium.make("mjx_race/MultiHopper-v0", backend="c"), after importing this
SEED_BOUND = 2**31  # reset keys are drawn below this from the env's seeded generator
DEFAULT_SIZE = (480, 640)  # rgb_array frames: height, width


def _with_outputs(step):
    """step(state, action) -> (state, (final_obs, obs, reward, terminated, truncated, done)): what
    an adapter returns, fetched to the host in one transfer (`jax.device_get`) per step."""

    def stepped(state, action):
        s = step(state, action)
        return s, (s.final_obs, s.obs, s.reward, s.terminated, s.truncated, s.done)

    return stepped


def _spaces(env: Env) -> tuple[spaces.Box, spaces.Box]:
    """One racer's (observation, action) Box spaces, float32."""
    obs = spaces.Box(-np.inf, np.inf, (env.obs_size,), np.float32)
    act = spaces.Box(np.asarray(env.action_low, np.float32), np.asarray(env.action_high, np.float32), dtype=np.float32)
    return obs, act


class _Frames:
    """rgb_array frames of a race world through `mjx_race.render.RaceRenderer`, made on first use."""

    def __init__(self, env: Wrapper, height: int, width: int):
        self.env, self.size = env, (height, width)
        self._renderer: RaceRenderer | None = None

    def frame(self, state) -> np.ndarray:
        if self._renderer is None:
            from mjx_race.render import RaceRenderer  # OpenGL only where a frame is asked for

            self._renderer = RaceRenderer(self.env.task, self.env.num_racers, self.size[1], self.size[0])
        return self._renderer.frame(np.asarray(self.env.physics.view(state.data).qpos))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class _Rendered:
    """`render()` (an rgb_array frame of the current world) and `close()` of an adapter."""

    RENDER_MODES = ("rgb_array",)
    race: Wrapper  # `mjx_race.make`'s race
    state: RaceState | None  # the current world, None before the first reset
    render_mode: str | None
    _frames: _Frames

    def _set_rendering(self, render_mode: str | None, size: tuple[int, int]) -> None:
        if render_mode not in (None, *self.RENDER_MODES):
            raise ValueError(f"render_mode={render_mode!r}; allowed: {[None, *self.RENDER_MODES]}")
        self.render_mode, self._frames = render_mode, _Frames(self.race, *size)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        return self._frames.frame(self.state)

    def close(self) -> None:
        self._frames.close()


class RaceParallelEnv(_Rendered, ParallelEnv):
    """A race of N racers as a PettingZoo `ParallelEnv`: agents `racer_0 .. racer_{N-1}`.

    A racer that falls (`terminations`) or runs out of time (`truncations`) leaves `agents`; when
    none is left the race is over and `reset` starts another. A step's observation of a racer
    whose episode ended is its last one (`RaceState.final_obs`).
    """

    metadata = {"name": "mjx_race_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        task: str = "MultiHopper",
        num_racers: int = 3,
        competition: str = "relative",
        backend: str = "auto",
        render_mode: str | None = None,
        size: tuple[int, int] = DEFAULT_SIZE,
        **options,
    ):
        self.race = make(task, num_racers, competition, backend, **options)
        self._set_rendering(render_mode, size)
        self.possible_agents = [f"{AGENT_PREFIX}{i}" for i in range(num_racers)]
        self.agents: list[str] = []
        # one space object per agent, the same one every call (PettingZoo seeds them per agent)
        self._obs_spaces = {a: _spaces(self.race)[0] for a in self.possible_agents}
        self._act_spaces = {a: _spaces(self.race)[1] for a in self.possible_agents}
        self._reset, self._step = jax.jit(self.race.reset), jax.jit(_with_outputs(self.race.step))
        self._rng, self.state = np.random.default_rng(), None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.state = self._reset(jax.random.PRNGKey(int(self._rng.integers(SEED_BOUND))))
        self.agents = list(self.possible_agents)
        obs = np.asarray(self.state.obs)
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict):
        """Actions of the live agents (a missing one pushes nothing); the usual five dicts over them."""
        live = [self.possible_agents.index(a) for a in self.agents]
        act = np.zeros((self.race.num_racers, self.race.action_size), np.float32)
        for agent, a in actions.items():
            act[self.possible_agents.index(agent)] = a
        self.state, outputs = self._step(self.state, act)
        obs, _, reward, term, trunc, _ = jax.device_get(outputs)
        names = [self.possible_agents[i] for i in live]
        out: tuple[dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]
        out = (
            {a: obs[i] for a, i in zip(names, live)},
            {a: float(reward[i]) for a, i in zip(names, live)},
            {a: bool(term[i]) for a, i in zip(names, live)},
            {a: bool(trunc[i]) for a, i in zip(names, live)},
            {a: {} for a in names},
        )
        self.agents = [a for a, i in zip(names, live) if not (term[i] or trunc[i])]
        return out


class RaceGymEnv(_Rendered, gymnasium.Env):
    """One racer as a Gymnasium `Env`: a race of one (`num_racers=1`), or with `obs_slots=N` the
    evaluation env of an N-racer race (the competitive part zero, as a race-trained policy is
    evaluated alone). After `terminated` or `truncated`, call `reset`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        task: str = "MultiHopper",
        backend: str = "auto",
        obs_slots: int = 1,
        render_mode: str | None = None,
        size: tuple[int, int] = DEFAULT_SIZE,
        **options,
    ):
        self.race = make(task, 1, "none", backend, obs_slots=obs_slots, **options)
        self.observation_space, self.action_space = _spaces(self.race)
        self._set_rendering(render_mode, size)
        self.metadata = {**self.metadata, "render_fps": round(1 / self.race.dt)}
        self._reset, self._step = jax.jit(self.race.reset), jax.jit(_with_outputs(self.race.step))
        self.state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = self._reset(jax.random.PRNGKey(int(self.np_random.integers(SEED_BOUND))))
        return np.asarray(self.state.obs[0]), {}

    def step(self, action):
        self.state, outputs = self._step(self.state, np.asarray(action, np.float32)[None])
        final_obs, _, reward, terminated, truncated, _ = jax.device_get(outputs)
        return final_obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), {}


# Gymnasium robot name (the id's stem, `Hopper` of `Hopper-v5`) -> the race task that races it.
ROBOTS = {config.name.split("-v")[0]: task for task, config in TASKS.items()}


def robot_task(robot: str) -> str:
    """The race task (`MultiHopper`) of a Gymnasium robot name (`Hopper`)."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; allowed: {sorted(ROBOTS)}")
    return ROBOTS[robot]


def gymnasium_start(task: TaskConfig, init_qpos: np.ndarray, nv: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(qpos [nq], qvel [nv]) float64 of a reset about `init_qpos` [nq], drawn from `rng` as
    Gymnasium v5's `reset_model` draws them (qpos first, then qvel; same calls, same order), so
    that one seed gives one start. Gymnasium's `init_qvel` is zero for every robot."""
    scale = task.reset_noise_scale
    qpos = init_qpos + rng.uniform(low=-scale, high=scale, size=init_qpos.shape[0])
    if task.qvel_noise == "normal":  # HalfCheetah, Ant
        return qpos, scale * rng.standard_normal(nv)
    return qpos, rng.uniform(low=-scale, high=scale, size=nv)


def _reset_at(race: Wrapper):
    """reset_at(key, qpos [nq], qvel [nv]) -> RaceState: the race's own reset, its one racer put at
    a given start instead of at its key's noise (to be jitted).

    The start enters through the one seam where `RaceEnv.reset` draws it (`_fresh_data`), swapped
    only while this function is traced, so everything else of the reset stays the env's code."""
    bare = race.unwrapped
    if not isinstance(bare, RaceEnv):
        raise TypeError(f"a start is put into a RaceEnv's reset; {race!r} wraps {bare!r}")

    def reset_at(key, qpos, qvel):
        setattr(bare, "_fresh_data", lambda _key: bare.physics.init(qpos[None], qvel[None]))
        try:
            return race.reset(key)
        finally:
            delattr(bare, "_fresh_data")  # the class's own draw again, for AutoReset's resets in `step`

    return reset_at


class SingleRobotEnv(RaceGymEnv):
    """One robot as a drop-in for Gymnasium v5's env of it: `mjx_race/Hopper-v0` has exactly
    `Hopper-v5`'s spaces (observation (11,) float64, unbounded; action (3,) float32 in the control
    range), the racer's proprioceptive observation only, no competitive slots, so a policy moves
    between the two unchanged. `reset(seed=s)` starts where `Hopper-v5`'s `reset(seed=s)` does.

    Physics and rewards are the race's (`mjx_race.make`'s defaults for `backend`); pass
    `**mjx_race.gymnasium_options(task)` for Gymnasium's integrator and solver options. For a
    race-trained policy, whose input has the slots, use `RaceGymEnv(task, obs_slots=N)`."""

    def __init__(
        self,
        robot: str = "Hopper",
        backend: str = "auto",
        render_mode: str | None = None,
        size: tuple[int, int] = DEFAULT_SIZE,
        **options,
    ):
        if "obs_slots" in options:
            raise ValueError(
                "SingleRobotEnv has no competitive slots; for a padded observation use RaceGymEnv(task, obs_slots=N)"
            )
        super().__init__(robot_task(robot), backend, render_mode=render_mode, size=size, **options)
        # Gymnasium's MujocoEnv: float64, unbounded; the action space is already its (ctrlrange, float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.race.proprio_size,), np.float64)
        self._init_qpos = single_model(self.race.task).qpos0.copy()  # Gymnasium's init_qpos, float64
        self._reset_at = jax.jit(_reset_at(self.race))

    def _own(self, obs: np.ndarray) -> np.ndarray:
        """[proprio_size] float64: a race observation [obs_size] less its (zero) competitive part."""
        return np.asarray(obs[: self.race.proprio_size], np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gymnasium.Env.reset(self, seed=seed)  # seeds np_random; the start is drawn here, not by a key
        qpos, qvel = gymnasium_start(self.race.task, self._init_qpos, self.race.nv, self.np_random)
        key = jax.random.PRNGKey(int(self.np_random.integers(SEED_BOUND)))  # after: keeps the start Gymnasium's
        self.state = self._reset_at(key, np.float32(qpos), np.float32(qvel))
        return self._own(np.asarray(self.state.obs[0])), {}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return self._own(obs), reward, terminated, truncated, info


class RaceVectorEnv(gymnasium.vector.VectorEnv):
    """W worlds of one racer as a Gymnasium `VectorEnv`, stepped by one vmapped, jitted program.

    Autoreset is SAME_STEP (Gymnasium's `AutoresetMode`): a world whose episode ends this step
    returns its next episode's first observation, with the last one in `infos["final_obs"]`
    (masked by `infos["_final_obs"]`), as the race itself resets.
    """

    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP}

    def __init__(self, task: str = "MultiHopper", num_envs: int = 16, backend: str = "auto", obs_slots: int = 1, **options):
        self.race = make(task, 1, "none", backend, obs_slots=obs_slots, **options)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.race)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset = jax.jit(jax.vmap(self.race.reset))
        self._step = jax.jit(jax.vmap(_with_outputs(self.race.step)))
        self.state: RaceState | None = None
        self._np_random: np.random.Generator = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
            self.action_space.seed(seed)
        keys = jax.random.split(jax.random.PRNGKey(int(self._np_random.integers(SEED_BOUND))), self.num_envs)
        self.state = self._reset(keys)
        return np.asarray(self.state.obs[:, 0]), {}

    def step(self, actions):
        self.state, outputs = self._step(self.state, np.asarray(actions, np.float32)[:, None])
        final_obs, obs, reward, terminated, truncated, ended = jax.device_get(outputs)
        infos = {"final_obs": final_obs[:, 0], "_final_obs": ended} if ended.any() else {}
        return obs[:, 0], reward[:, 0], terminated[:, 0], truncated[:, 0], infos


def _register(names, entry_point, argument: str) -> list[str]:
    """Registers `mjx_race/<name>-v0` with Gymnasium for every name (entry_point(argument=name)); the ids."""
    ids = []
    for name in names:
        env_id = f"{GYM_NAMESPACE}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry_point, kwargs={argument: name})
        ids.append(env_id)
    return ids


def register_envs() -> list[str]:
    """Registers `mjx_race/<task>-v0` (a `RaceGymEnv`) with Gymnasium for every task; the ids."""
    return _register(TASKS, RaceGymEnv, "task")


def register_robot_envs() -> list[str]:
    """Registers `mjx_race/<robot>-v0` (a `SingleRobotEnv`: `mjx_race/Hopper-v0`, ...) for every
    robot; the ids. No `max_episode_steps`: the env truncates at its own `episode_length` (1000, as
    Gymnasium's TimeLimit), which an override may change."""
    return _register(ROBOTS, SingleRobotEnv, "robot")


GYM_IDS = register_envs()
ROBOT_IDS = register_robot_envs()
