"""A trained cell's race on video: `python -m sweep render SOURCE [--seed-index I] [--steps 1000]
[--out race.mp4]`, SOURCE a sweep cell's folder (its best seed by final evaluation unless
`--seed-index`), a checkpoint folder, or one checkpoint. The drawing is `mjx_race.render`'s."""

from __future__ import annotations

import argparse
import os

import jax

from mjx_race import render, xla_log
from ppo import checkpoint
from ppo import policy as policy_file
from ppo.evaluate import policy_action
from sweeps.records import final_evaluations


def load_policy(source: str, seed_index: int | None = None):
    """(env, policy, description) of a checkpoint, a checkpoint folder or a sweep cell's folder
    (without a checkpoint, its policy file's); the seed is `seed_index`, else the best final
    evaluation in the cell's evals.jsonl, else 0."""
    trainer, state, meta = _trainer_state(source)
    if "seeds" in meta:
        index = best_seed(source) if seed_index is None else seed_index
        if not 0 <= index < meta["seeds"]:
            raise ValueError(f"seed index {index} out of range: the checkpoint holds {meta['seeds']} seeds")
        state = jax.tree.map(lambda x: x[index], state)
        label = f"seed {index}"
    else:
        label = "single run"
    policy = lambda obs: policy_action(trainer, state, obs)  # noqa: E731
    env = meta["env"]
    return trainer.env, policy, f"{env['task']} {env['competition']}, {label}, update {meta['update']}"


def _trainer_state(source: str):
    """(trainer, state, meta) of `checkpoint.load`, or where there is no checkpoint and `source`
    holds a policy file, the file's (`ppo.policy.evaluation_state`; meta: seeds, update, env)."""
    try:
        return checkpoint.load(source)
    except checkpoint.NoCheckpoint as err:
        path = source if os.path.isfile(source) else os.path.join(source, policy_file.POLICY_FILE)
        if not os.path.exists(path):
            raise checkpoint.NoCheckpoint(f"{err}; nor a policy file {path!r}") from None
    meta, _ = policy_file.read_policies(path)
    trainer, state = policy_file.evaluation_state(path)
    return trainer, state, {"seeds": meta.seeds, "update": meta.update, "env": meta.env}


def best_seed(source: str) -> int:
    """The seed with the best final evaluation of a cell's folder (0 without records)."""
    if not os.path.exists(os.path.join(source, "evals.jsonl")):
        return 0
    _, finals = final_evaluations(source)
    return max(finals, key=lambda r: r["eval_return"])["seed"]


def render_cell(source: str, seed_index: int | None = None, **video) -> dict:
    """`mjx_race.render.render_race` of a trained policy (`video`: its steps, out, gif, width,
    height, seed, comment)."""
    env, policy, title = load_policy(source, seed_index)
    return render.render_race(env, policy, title=title, **video)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m sweep render", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("source", help="sweep cell folder, checkpoint folder or checkpoint")
    parser.add_argument("--seed-index", type=int, default=None, help="which trained seed (default: best)")
    args = render.video_arguments(parser).parse_args(argv)
    try:
        info = render_cell(
            args.source,
            args.seed_index,
            steps=args.steps,
            out=args.out,
            gif=not args.no_gif,
            width=args.width,
            height=args.height,
            seed=args.seed,
        )
    except (FileNotFoundError, ValueError, RuntimeError) as err:  # a bad argument or no OpenGL
        raise SystemExit(f"python -m sweeps.render: {err}") from err
    render.report(info)
    return info


if __name__ == "__main__":
    xla_log.drop_cache_false_alarms()
    main()
