"""A short random-action race: `python -m mjx_race [TASK] [--racers N] [--steps T] [--worlds W]`.

Prints each racer's forward distance, so that a fresh install can be checked in a minute.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import mjx_race


def random_race(task: str, num_racers: int, steps: int, worlds: int, seed: int = 0):
    """Runs `worlds` race worlds for `steps` steps of uniform random actions.

    Returns (distance [worlds, N], seconds of compile + run).
    """
    env = mjx_race.make(task, num_racers)

    def body(state, key):
        action = jax.random.uniform(key, (worlds, num_racers, env.action_size), minval=env.action_low, maxval=env.action_high)
        return jax.vmap(env.step)(state, action), None

    @jax.jit
    def run(key):
        reset_key, step_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, worlds))
        state, _ = jax.lax.scan(body, state, jax.random.split(step_key, steps))
        return state.episode.distance

    start = time.perf_counter()
    distance = jax.block_until_ready(run(jax.random.PRNGKey(seed)))
    return np.asarray(distance), time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("task", nargs="?", default="MultiHopper", choices=mjx_race.TASKS)
    parser.add_argument("--racers", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--worlds", type=int, default=4)
    args = parser.parse_args(argv)
    distance, seconds = random_race(args.task, args.racers, args.steps, args.worlds)
    print(
        f"{args.task}: {args.worlds} worlds x {args.racers} racers, {args.steps} random steps "
        f"({seconds:.1f} s including compilation)"
    )
    print("forward distance of the current episode, per racer (mean over worlds):")
    for i, d in enumerate(distance.mean(axis=0)):
        print(f"  racer {i}: {d:+.3f} m")


if __name__ == "__main__":
    main()
