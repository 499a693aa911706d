"""What differentiating the entropy costs a PPO update with no entropy bonus, side by side in one run.

    python benchmarks/entropy_gradient.py [--tasks MultiHalfCheetah MultiWalker2d] [--variant 3A-Sh-Decent]
                                          [--updates 2] [--repeats 3]

With `ent_coef` 0 (the cpu preset) the loss reports the policy's entropy without differentiating
it (`ppo.train`); for a Beta policy (HalfCheetah's) that gradient runs through the trigamma
function. Each task's rows time `Trainer.run` of the sweep's cell (the cpu budget of `--grid`,
its task's overrides, 10 seeds over one host device per core, as the sweep runs them) with
`ent_coef` 0 and with `ent_coef` KEPT, a bonus too small to move any parameter that keeps the
gradient in the program: the cost the entropy's gradient adds. Both are compiled first, then
timed from the same start in `--repeats` interleaved rounds (medians), so that a slow spell of a
shared machine falls on both alike.
"""

from __future__ import annotations

from mjx_race.host_devices import request_host_devices

request_host_devices()  # before JAX's first use; XLA_FLAGS that set a count win

import jax  # noqa: E402
from tabulate import tabulate  # noqa: E402

from timing import SEEDS, cell_parser, interleaved_medians, update_timer  # noqa: E402

KEPT = 1e-30  # an entropy bonus that keeps the gradient in the program and moves nothing


def main():
    parser = cell_parser(__doc__)
    args = parser.parse_args()
    rows = []
    for task in args.tasks:
        (skip, skip_compile, cfg), (keep, keep_compile, _) = (
            update_timer(task, args.variant, args.grid, args.updates, ent_coef=coef) for coef in (0.0, KEPT)
        )
        s, k = interleaved_medians([skip, keep], args.repeats)
        rows.append([task, cfg.distribution, f"{k:.2f}", f"{s:.2f}", f"{k / s:.2f}"])
        rows[-1] += [f"{keep_compile:.0f}", f"{skip_compile:.0f}"]
        print(tabulate(rows[-1:], tablefmt="plain"), flush=True)
    print(
        f"\n{args.variant}, {SEEDS} seeds, the {args.grid} grid's cpu budget, {len(jax.devices())} host devices; "
        f"medians of {args.repeats} interleaved rounds of {args.updates} updates\n"
    )
    headers = ["task", "policy", "s/update, gradient kept", "s/update, ent_coef 0", "ratio", "compile s, kept", "compile s, 0"]
    print(tabulate(rows, headers, tablefmt="github"))


if __name__ == "__main__":
    main()
