"""End-to-end PPO training throughput on MultiWalker2d (N = 1, 3) next to Stable-Baselines3.

    pip install -e ".[bench]"        # stable-baselines3 and a CPU torch, for the SB3 column
    python benchmarks/train_throughput.py [--worlds 64] [--rollout 128] [--updates 3]

Ours: environment steps (world steps) and robot samples per second of `Trainer.run` (rollout, GAE,
PPO epochs, all in one jitted program), timed after compilation, with the seed axis of one seed
and the world axis sharded over all host devices. SB3: PPO with its defaults on Gymnasium's
`Walker2d-v5` (one env), timed over `--sb3-steps` steps in the same process.
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices

request_host_devices()  # before JAX's first use; XLA_FLAGS that set a count win

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402
import numpy as np  # noqa: E402
from tabulate import tabulate  # noqa: E402

import mjx_race  # noqa: E402
import ppo  # noqa: E402


def ours(num_racers: int, worlds: int, rollout: int, updates: int) -> tuple[float, float]:
    """(env steps per second, compile seconds)."""
    env = mjx_race.make("MultiWalker2d", num_racers, backend="mjx")  # the MJX learner on a CPU
    cfg = ppo.PPOConfig(rollout_length=rollout, num_worlds=worlds, total_env_steps=rollout * worlds * updates * 10)
    trainer = ppo.make_train(env, cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    mesh = Mesh(np.array(jax.devices()), ("worlds",))
    shard = NamedSharding(mesh, PartitionSpec("worlds"))
    state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))  # parameters: replicated
    state = state.replace(env_state=jax.device_put(state.env_state, shard))  # worlds: sharded
    shardings = jax.tree.map(lambda x: x.sharding, state)
    start = time.perf_counter()
    compiled = jax.jit(trainer.train_step, out_shardings=(shardings, None)).lower(state).compile()
    compile_s = time.perf_counter() - start
    state, _ = jax.block_until_ready(compiled(state))
    start = time.perf_counter()
    for _ in range(updates):
        state, metrics = compiled(state)
    jax.block_until_ready(metrics)
    return updates * cfg.env_steps_per_update / (time.perf_counter() - start), compile_s


def sb3(steps: int) -> float | None:
    try:
        import gymnasium
        from stable_baselines3 import PPO
        from stable_baselines3.common.logger import Logger
    except ImportError:
        return None
    model = PPO("MlpPolicy", gymnasium.make("Walker2d-v5"), device="cpu", verbose=0)
    model.set_logger(Logger(None, []))  # SB3's default logger makes a folder under /tmp per run
    model.learn(total_timesteps=2048)  # warm up
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--rollout", type=int, default=128)
    parser.add_argument("--updates", type=int, default=3)
    parser.add_argument("--sb3-steps", type=int, default=8192)
    args = parser.parse_args()
    base = sb3(args.sb3_steps)
    print(f"SB3 PPO on Walker2d-v5: {base:,.0f} env steps/s" if base else "SB3 not installed", flush=True)
    rows = []
    for n in (1, 3):
        rate, compile_s = ours(n, args.worlds, args.rollout, args.updates)
        ratio = f"{rate / base:.1f}" if base else "n/a (install .[bench])"
        rows.append([f"ours, N = {n}", f"{rate:,.0f}", f"{rate * n:,.0f}", ratio, f"{compile_s:.1f}"])
    rows.append(["SB3 PPO, Walker2d-v5", f"{base:,.0f}" if base else "n/a", f"{base:,.0f}" if base else "n/a", "1.0", "-"])
    print(
        f"\n{len(jax.devices())} host devices; ours: {args.worlds} worlds x {args.rollout} steps "
        f"per update, 15 epochs on the whole batch\n"
    )
    print(tabulate(rows, ["run", "env steps/s", "robot samples/s", "env steps vs SB3", "compile s"], tablefmt="github"))


if __name__ == "__main__":
    main()
