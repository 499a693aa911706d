"""Steps/s of the adapters (mjx_race/adapters.py) beside Gymnasium's own Hopper-v5, in one run.

    python benchmarks/adapters.py [--steps K] [--worlds W]

Random actions; every env is stepped K times (RaceVectorEnv K / 4, each of its steps stepping W
worlds) after a warm-up (compilation excluded). Rows:
Gymnasium's Hopper-v5 (C MuJoCo, its Python), RaceGymEnv (one racer, the c backend), the
PettingZoo RaceParallelEnv (3 racers: env steps and racer steps), RaceVectorEnv (W worlds).
"""

from __future__ import annotations

import argparse
import time

import gymnasium

from mjx_race.adapters import RaceGymEnv, RaceParallelEnv, RaceVectorEnv

WARMUP = 20


def _timed(reset, step, steps: int) -> float:
    reset()
    for _ in range(WARMUP):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


def single(env, steps: int) -> float:
    def step():
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()

    return _timed(lambda: env.reset(seed=0), step, steps)


def parallel(env, steps: int) -> float:
    def step():
        env.step({a: env.action_space(a).sample() for a in env.agents})
        if not env.agents:
            env.reset()

    return _timed(lambda: env.reset(seed=0), step, steps)


def vector(env, steps: int) -> float:
    return _timed(lambda: env.reset(seed=0), lambda: env.step(env.action_space.sample()), steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--worlds", type=int, default=16)
    args = parser.parse_args()
    gym_rate = single(gymnasium.make("Hopper-v5"), args.steps)
    rows = [("Gymnasium Hopper-v5", gym_rate, gym_rate)]
    rate = single(RaceGymEnv("MultiHopper", backend="c"), args.steps)
    rows.append(("RaceGymEnv MultiHopper (c)", rate, rate))
    rate = parallel(RaceParallelEnv("MultiHopper", 3, backend="c"), args.steps)
    rows.append(("RaceParallelEnv MultiHopper N=3 (c)", rate, 3 * rate))
    rate = vector(RaceVectorEnv("MultiHopper", args.worlds, backend="c"), args.steps // 4)
    rows.append((f"RaceVectorEnv MultiHopper W={args.worlds} (c)", rate, args.worlds * rate))
    print(f"{'env':44s} {'env steps/s':>12s} {'robot steps/s':>14s} {'robot steps vs Gymnasium':>26s}")
    for name, env_rate, robot_rate in rows:
        print(f"{name:44s} {env_rate:12,.0f} {robot_rate:14,.0f} {robot_rate / gym_rate:25.2f}x")


if __name__ == "__main__":
    main()
