"""Stability of every task's default physics profile, MJX and C MuJoCo side by side.

    python benchmarks/stability.py [--tasks MultiHopper ...] [--backends mjx c] [--worlds 256] [--steps 1000]
                                   [--profile mjx|c|gymnasium] [--integrator euler]

`--profile` picks the profile checked: the `mjx` backend's default (ours, the default), the `c`
backend's (`TaskConfig.c_physics`) or Gymnasium's exact options; `--integrator` replaces its
integrator.

Steps `--worlds` single-robot worlds for `--steps` environment steps under bang-bang and uniform
random controls with no resets (`mjx_race.stability`), and prints, per task, backend and law,
the worlds that diverged (non-finite in MJX; reset by MuJoCo's instability check in C), the
largest |qvel| and the seconds the check took (MJX: its compilation included).
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices

request_host_devices(1)  # before JAX's first use; XLA_FLAGS that set a count win

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

from tabulate import tabulate  # noqa: E402

import mjx_race  # noqa: E402
from mjx_race import stability  # noqa: E402
from mjx_race.env import PROFILE_NAMES, named_physics  # noqa: E402
from mjx_race.tasks import TASKS  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tasks", nargs="+", default=list(mjx_race.TASKS))
    parser.add_argument("--backends", nargs="+", default=list(stability.BACKENDS))
    parser.add_argument("--worlds", type=int, default=256)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument(
        "--profile", choices=PROFILE_NAMES, default="mjx", help="a backend's default profile, or Gymnasium's exact options"
    )
    parser.add_argument(
        "--integrator", default=None, help="replace the profile's integrator (e.g. --profile gymnasium --integrator euler)"
    )
    args = parser.parse_args()
    rows = []
    for task in args.tasks:
        profile = named_physics(TASKS[task], args.profile)
        if args.integrator:
            profile = dataclasses.replace(profile, integrator=args.integrator)
        config = dataclasses.replace(TASKS[task], physics=profile)
        for backend in args.backends:
            for law in stability.LAWS:
                start = time.perf_counter()
                r = stability.check(config, backend, law, args.worlds, args.steps)
                seconds = time.perf_counter() - start
                rows.append(
                    [
                        task,
                        f"{profile.integrator} {profile.solver} {profile.iterations}/{profile.ls_iterations}",
                        backend,
                        law,
                        f"{r.diverged}/{r.worlds}",
                        f"{r.max_abs_qvel:.3g}",
                        f"{seconds:.1f}",
                    ]
                )
                print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    headers = ["task", "profile", "backend", "controls", "diverged worlds", "max |qvel|", "seconds"]
    print(f"\n{args.worlds} worlds x {args.steps} env steps, no resets\n")
    print(tabulate(rows, headers, tablefmt="github"))


if __name__ == "__main__":
    main()
