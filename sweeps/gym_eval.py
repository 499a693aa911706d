"""A trained cell's policy, alone, in Gymnasium's own v5 env (C MuJoCo, Gymnasium's code and physics).

`python -m sweep eval gym CELL [CELL ...] [--episodes E]` prints, per seed, the mean return of E
episodes in Gymnasium beside our own final evaluation's, and writes them to CELL/gym_eval.json
(read back while the cell's final update and E are unchanged). The policies are
the cell's newest checkpoint's or, without one (a clone: checkpoints are not committed), its
policy file's (`policies.msgpack`, `ppo.policy`), which act the same. `python -m sweep` runs it for
every cell it reports, and its table shows the ratio: how much of its return a policy keeps when
the physics and the code are Gymnasium's, not ours. `--integrator` sets another integrator in
Gymnasium's env (that of the cell's training, say), to tell the physics from the code apart.

The policy sees Gymnasium's observation (with its x first for an `own-x` cell: `gym_env`) followed
by zeros for the competitive part, as our solo evaluation shows it (`RaceEnv.eval_env`), and acts
with its deterministic action clipped to the action box, as our env clips it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import warnings
from typing import cast

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from mjx_race.tasks import INTEGRATORS
from ppo.evaluate import policy_action
from sweeps.export import cell_policies
from sweeps.records import EVALUATION_FILES, GYM_EPISODES, cached_evaluation, final_evaluations, gym_file, store

RESULT_FILE = EVALUATION_FILES["gym"]
# Gymnasium's half_cheetah.xml sets the compiler's settotalmass, which MuJoCo deprecates (our race
# models drop it: `mjx_race.physics`); left alone, every seed's env prints it and logs it to cwd.
TOTALMASS_DEPRECATION = "compiler attribute 'settotalmass' is deprecated"


@contextlib.contextmanager
def without_totalmass_deprecation():
    """MuJoCo's warnings inside the block as Python `RuntimeWarning`s, less the deprecation of
    `settotalmass`; MuJoCo's own warning handler is restored afterwards."""

    def handle(message: str) -> None:
        if not message.startswith(TOTALMASS_DEPRECATION):
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(handle)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def seed_policy(trainer, state):
    """A jitted [S, D] -> [S, A] action of every seed's policy on its own observation row."""

    def one(seed_state, obs):
        return policy_action(trainer, seed_state, obs[None], first_only=True)[0]

    low, high = trainer.env.action_low, trainer.env.action_high
    return jax.jit(lambda obs: jnp.clip(jax.vmap(one)(state, obs), low, high))


def gym_env(task, integrator: str | None = None):
    """Gymnasium's v5 env of `task` (a TaskConfig), its integrator set to `integrator` (one of
    `INTEGRATORS`; None: Gymnasium's own), and the map from its observation to our s_i: with
    `observe_own_x`, Gymnasium's env keeping the positions
    (`exclude_current_positions_from_observation=False`: x, then y where our task excludes two
    entries) less that y, so x comes first as in ours."""
    if integrator is not None:
        dataclasses.replace(task.gymnasium_physics, integrator=integrator).validate()
    keep_positions = {"exclude_current_positions_from_observation": False} if task.observe_own_x else {}
    with without_totalmass_deprecation():
        env = gymnasium.make(task.name, **keep_positions)
    if integrator is not None:
        cast(MujocoEnv, env.unwrapped).model.opt.integrator = INTEGRATORS[integrator]
    if not task.observe_own_x:
        return env, lambda obs: obs
    y = np.arange(1, task.excluded_qpos)  # empty where only x is excluded
    return env, lambda obs: np.delete(obs, y, axis=-1)


def gym_returns(trainer, state, episodes: int = GYM_EPISODES, integrator: str | None = None) -> np.ndarray:
    """[S, E] undiscounted returns of each seed's policy (`state` seed-batched [S, ...]) in
    Gymnasium's v5 env of the trainer's task (under `integrator`: `gym_env`), its TimeLimit
    included, stepped in lockstep."""
    seeds = int(np.asarray(state.update).shape[0])
    envs, ours = zip(*[gym_env(trainer.env.task, integrator) for _ in range(seeds)])
    ours = ours[0]
    width = ours(np.zeros(envs[0].observation_space.shape)).shape[0]
    if width != trainer.env.proprio_size:
        raise ValueError(
            f"{trainer.env.task.name}'s observation is {width} wide, ours {trainer.env.proprio_size}: not the same env"
        )
    pad = trainer.env.obs_size - width  # the competitive part, zero as in our solo evaluation
    act = seed_policy(trainer, state)
    returns = np.zeros((seeds, episodes))
    for e in range(episodes):
        obs = np.stack([ours(env.reset(seed=e)[0]) for env in envs])
        running = np.ones(seeds, bool)
        while running.any():
            actions = np.asarray(act(jnp.asarray(np.pad(obs, ((0, 0), (0, pad))), jnp.float32)))
            for s in np.flatnonzero(running):
                gym_obs, reward, terminated, truncated, _ = envs[s].step(actions[s].astype(np.float64))
                obs[s] = ours(gym_obs)
                returns[s, e] += reward
                running[s] = not (terminated or truncated)
    for env in envs:
        env.close()
    return returns


def evaluate_cell(folder: str, episodes: int = GYM_EPISODES, integrator: str | None = None) -> dict:
    """The cell's Gymnasium returns per seed (under `integrator`: `gym_env`) beside its own final
    evaluation's, and their ratio; cached in `folder/gym_eval.json` (`records.gym_file`: one file
    per integrator set) for the cell's final update (so a committed cell, whose checkpoints are
    not, still reports it)."""
    update, ours = _own_evaluation(folder)
    done = cached_evaluation(folder, "gym", update, episodes, integrator)
    if done:
        return done
    trainer, state = cell_policies(folder, update)  # the checkpoint's, else the policy file's
    gym = gym_returns(trainer, state, episodes, integrator)
    result = {
        "task": trainer.env.task.name,
        "update": update,
        "episodes": episodes,
        "integrator": integrator,
        "gym_return": gym.mean(1).tolist(),
        "gym_return_mean": float(gym.mean()),
        "gym_return_std": float(gym.mean(1).std()),
        "our_return": ours,
        "our_return_mean": float(np.mean(ours)),
        "ratio": float(gym.mean() / np.mean(ours)),
        "ratio_per_seed": (gym.mean(1) / np.asarray(ours)).tolist(),
        "gymnasium": gymnasium.__version__,
    }
    return store(folder, gym_file(integrator), result)


def _own_evaluation(folder: str) -> tuple[int, list[float]]:
    """The cell's last evaluated update and every seed's evaluation return there."""
    update, finals = final_evaluations(folder)
    return update, [r["eval_return"] for r in finals]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(
        prog="python -m sweep eval gym", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("cells", nargs="+", help="sweep cell folders, e.g. results/sa/MultiHopper__SA")
    parser.add_argument("--episodes", type=int, default=GYM_EPISODES, help="episodes per seed")
    parser.add_argument(
        "--integrator",
        choices=sorted(INTEGRATORS),
        help="set Gymnasium's env's integrator to this one, e.g. the one the cell trained under "
        "(cached apart, in gym_eval_<integrator>.json); default: Gymnasium's own",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    results = [evaluate_cell(folder, args.episodes, args.integrator) for folder in args.cells]
    for folder, r in zip(args.cells, results):
        print(
            f"{folder}: Gymnasium {r['gym_return_mean']:.0f} ± {r['gym_return_std']:.0f}, "
            f"ours {r['our_return_mean']:.0f}, ratio {r['ratio']:.3f}"
        )
        for s, (g, o) in enumerate(zip(r["gym_return"], r["our_return"])):
            print(f"  seed {s}: Gymnasium {g:.1f}, ours {o:.1f}")
    return results


if __name__ == "__main__":
    main()
