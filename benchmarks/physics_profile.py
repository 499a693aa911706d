"""What our physics profiles change against Gymnasium's, measured in C MuJoCo (Gymnasium's code).

    python benchmarks/physics_profile.py [--episodes 5] [--steps 200]

For every task, Gymnasium's own environment is run twice on the same reset states and random
actions (uniform over the control range, one generator per run, seeded alike): once with
Gymnasium's model options, once with ours (`TaskConfig.physics`). The two runs' actions agree
until one profile ends an episode earlier than the other; from there on they are other draws.
Printed per task: the one-step relative observation error from the same state (median over the
visited states of the Gymnasium run), and the mean random-policy return and episode length under
each profile (the statistics a learner sees).
"""

from __future__ import annotations

import argparse

import gymnasium
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from tabulate import tabulate

from mjx_race.physics import apply_profile
from mjx_race.tasks import TASKS


def _env(task, profile) -> MujocoEnv:
    env = gymnasium.make(task.name).unwrapped
    if not isinstance(env, MujocoEnv):
        raise TypeError(f"{task.name} is not a Gymnasium MuJoCo env: {env!r}")
    apply_profile(env.model, profile)
    return env


def _episodes(env, seeds, steps, rng):
    """Returns, lengths and visited (qpos, qvel, action) of random-action episodes."""
    returns, lengths, visited = [], [], []
    for seed in seeds:
        env.reset(seed=int(seed))
        total, length = 0.0, 0
        for _ in range(steps):
            action = rng.uniform(*env.model.actuator_ctrlrange.T)
            visited.append((env.data.qpos.copy(), env.data.qvel.copy(), action))
            _, reward, terminated, _, _ = env.step(action)
            total, length = total + reward, length + 1
            if terminated:
                break
        returns.append(total)
        lengths.append(length)
    return np.mean(returns), np.mean(lengths), visited


def _one_step_error(gym_env, our_env, visited) -> float:
    errors = []
    for qpos, qvel, action in visited[:: max(1, len(visited) // 50)]:
        obs = []
        for env in (gym_env, our_env):
            mujoco.mj_resetData(env.model, env.data)
            env.set_state(qpos, qvel)
            obs.append(env.step(action)[0])
        errors.append(np.linalg.norm(obs[1] - obs[0]) / max(float(np.linalg.norm(obs[0])), 1e-6))
    return float(np.median(errors))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    rows = []
    for name, task in TASKS.items():
        gym_env, our_env = _env(task, task.gymnasium_physics), _env(task, task.physics)
        seeds = range(args.episodes)
        g_ret, g_len, visited = _episodes(gym_env, seeds, args.steps, np.random.default_rng(0))
        o_ret, o_len, _ = _episodes(our_env, seeds, args.steps, np.random.default_rng(0))
        p, g = task.physics, task.gymnasium_physics
        rows.append(
            [
                name,
                f"{g.integrator}/{g.solver} {g.iterations}/{g.ls_iterations}",
                f"{p.integrator}/{p.solver} {p.iterations}/{p.ls_iterations}",
                f"{_one_step_error(gym_env, our_env, visited):.1e}",
                f"{g_ret:.1f} / {o_ret:.1f}",
                f"{g_len:.0f} / {o_len:.0f}",
            ]
        )
        print(rows[-1], flush=True)
    print()
    print(
        tabulate(
            rows,
            [
                "task",
                "Gymnasium",
                "ours",
                "1-step rel. obs error",
                f"random return (<= {args.steps} steps) gym / ours",
                "length gym / ours",
            ],
            tablefmt="github",
        )
    )


if __name__ == "__main__":
    main()
