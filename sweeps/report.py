"""A grid's outputs: summary.csv, table.md (ours beside the paper's), learning curves, report.md."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tabulate import tabulate  # noqa: E402

from mjx_race.atomic import atomic_path, write_atomic  # noqa: E402
from sweeps.gym_eval import GYM_EPISODES  # noqa: E402
from sweeps.records import CellResult, evaluations  # noqa: E402
from sweeps.variants import parse  # noqa: E402

PAPER_TABLE = os.path.join(os.path.dirname(__file__), "paper_table.csv")
PUBLISHED_PPO = os.path.join(os.path.dirname(__file__), "ppo_baselines.csv")
PUBLISHED_STEPS = 1_000_000  # the published PPO scores shown: those at the cpu budget's length
SUMMARY_FIELDS = (
    "task",
    "variant",
    "num_racers",
    "seeds",
    "eval_return_mean",
    "eval_return_std",
    "gym_return_mean",
    "gym_return_std",
    "gym_ratio",
    "race_return_mean",
    "race_return_std",
    "race_ratio",
    "env_steps",
    "robot_samples",
    "wall_s",
    "compile_s",
    "steps_per_second",
    "finite",
    "nonfinite",
    "eval_nonfinite",
)
X_AXES = {"env_steps": "environment steps", "robot_samples": "robot samples"}
LINE_STYLES = {"none": "-", "relative": "--", "noise": ":"}  # per competition mode: Decent, Comp, Noi
BAND_ALPHA = 0.12  # the +- std bands: light, as up to ten of them overlap


def paper_numbers() -> dict:
    """{(task, setting, N): (mean, std)} from the paper's table; setting as in the paper's CSV."""
    with open(PAPER_TABLE) as f:
        rows = csv.DictReader(line for line in f if not line.startswith("#"))
        return {(r["task"], r["setting"], int(r["num_racers"])): (r["mean"], r["std"]) for r in rows}


def published_ppo(env_steps: int = PUBLISHED_STEPS) -> dict:
    """{task: "CleanRL 2383 ± 272, SB3 2410 ± 10, ..."}: published single-robot PPO returns after
    `env_steps` (sweeps/ppo_baselines.csv, with its sources)."""
    with open(PUBLISHED_PPO) as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    out: dict[str, list[str]] = {}
    for r in rows:
        if int(r["env_steps"]) == env_steps:
            out.setdefault(r["task"], []).append(f"{r['library']} {r['mean']}" + (f" ± {r['std']}" if r["std"] else ""))
    return {task: ", ".join(scores) for task, scores in out.items()}


def paper_setting(variant: str) -> str:
    """`3A-Sh-Decent-Comp` -> `Sh-Decent-Comp` (the CSV's setting column); `SA` stays."""
    return variant if variant == "SA" else variant.split("-", 1)[1]


def write_summary(out: str, finals: list[CellResult]) -> str:
    """Writes out/summary.csv, SUMMARY_FIELDS of each cell (empty where it is None); its text."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, SUMMARY_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(f.as_record() for f in finals)
    write_atomic(os.path.join(out, "summary.csv"), buf.getvalue())
    return buf.getvalue()


def table_markdown(finals: list[CellResult]) -> str:
    """The cells `finals` beside the paper's table and published PPO, as markdown."""
    paper, published = paper_numbers(), published_ppo()
    rows = []
    for f in finals:
        task = f.task.removeprefix("Multi")
        mean, std = paper.get((task, paper_setting(f.variant), f.num_racers), ("", ""))
        ours, gym = f"{f.eval_return_mean:.0f} ± {f.eval_return_std:.0f}", _gym_cell(f)
        if not f.finite:  # a run that produced NaN failed: no number for it
            ours, gym = "failed (non-finite records)", "-"
        theirs = f"{mean} ± {std}" if std else (mean or "-")
        rows.append(
            [
                task,
                f.variant,
                f.seeds,
                ours,
                gym,
                theirs,
                published.get(task, "-"),
                f"{f.env_steps:,}",
                f"{f.robot_samples:,}",
                f.nonfinite,
            ]
        )
    headers = [
        "task",
        "variant",
        "seeds",
        "ours (eval return)",
        "in Gymnasium v5 (ratio)",
        "paper (30M env steps, Walker2d 50M)",
        "published PPO, 1M steps",
        "env steps",
        "robot samples",
        "non-finite racers",
    ]
    return tabulate(rows, headers, tablefmt="github")


def _gym_cell(final: CellResult) -> str:
    if final.gym_return_mean is None:
        return "-"
    return f"{final.gym_return_mean:.0f} ± {final.gym_return_std:.0f} ({final.gym_ratio:.2f})"


def curve_path(out: str, task: str, x_key: str) -> str:
    """The PNG of a task's learning curves against `x_key` (one of X_AXES) in grid folder `out`."""
    return os.path.join(out, f"curves_{task}_{x_key}.png")


# one colour per variant without its competition part (3A-Sh-Decent and 3A-Sh-Decent-Comp share
# one), the same on every task's and every grid's plots
BASE_COLOURS = {
    "SA": "C0",
    "2A-Sh-Decent": "C1",
    "3A-Sh-Decent": "C2",
    "4A-Sh-Decent": "C3",
    "5A-Sh-Decent": "C4",
    "3A-Sh-Cent": "C5",
    "3A-Sp-Decent": "C6",
    "3A-Sp-Cent": "C7",
}
# the `mechanism` grid's: one colour per mechanism (a darker one at 3A), its Comp and Decent (or
# Noi) cells told apart by line style as above
BASE_COLOURS.update(
    {
        "3A-Sh-Decent+rival-fixed-scale": "darkgoldenrod",
        "5A-Sh-Decent+rival-fixed-scale": "goldenrod",
        "3A-Sh-Decent+rival-spread-scale": "darkred",
        "5A-Sh-Decent+rival-spread-scale": "lightcoral",
        "3A-Sh-Decent+own-x": "teal",
        "5A-Sh-Decent+own-x": "darkturquoise",
        "3A-Sh-Decent+layernorm": "indigo",
        "5A-Sh-Decent+layernorm": "mediumpurple",
        "3A-Sh-Decent+fallen-hidden": "sienna",
        "5A-Sh-Decent+fallen-hidden": "peru",
        "3A-Sh-Decent+noise-raw-scale": "olive",
        "5A-Sh-Decent+noise-raw-scale": "yellowgreen",
    }
)
OTHER_COLOURS = ("C8", "C9")  # for variants of no grid here, in the order a plot meets them


def line_style(variant: str, others: dict[str, str]) -> dict:
    """A variant's line: its BASE_COLOURS colour (else one of OTHER_COLOURS, kept in `others` per
    plot) and a style per competition mode."""
    v = parse(variant)
    base = dataclasses.replace(v, competition="none").name
    colour = BASE_COLOURS.get(base) or others.setdefault(base, OTHER_COLOURS[len(others) % len(OTHER_COLOURS)])
    return dict(color=colour, linestyle=LINE_STYLES[v.competition])


def curve_of(records: list[dict], x_key: str) -> tuple[list, np.ndarray]:
    """A cell's learning curve from its evaluation records: ([U] `x_key` at each evaluated update,
    [U, S] each seed's evaluation return there)."""
    updates = sorted({r["update"] for r in records})
    x = [next(r[x_key] for r in records if r["update"] == u) for u in updates]
    return x, np.array([[r["eval_return"] for r in records if r["update"] == u] for u in updates])


def plot_curves(out: str, task: str, curves: dict) -> list[str]:
    """One PNG per x axis: a line per variant (mean over seeds), shaded +- std."""
    paths = []
    for x_key, label in X_AXES.items():
        fig, ax = plt.subplots(figsize=(7, 4))
        others: dict[str, str] = {}  # base variant -> its colour of OTHER_COLOURS in this plot
        for variant, records in curves.items():
            x, y = curve_of(records, x_key)
            style = line_style(variant, others)
            ax.plot(x, y.mean(1), label=variant, **style)
            ax.fill_between(x, y.mean(1) - y.std(1), y.mean(1) + y.std(1), alpha=BAND_ALPHA, color=style["color"])
        ax.set(xlabel=label, ylabel="evaluation return (alone)", title=task)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize="small")
        fig.tight_layout()
        path = curve_path(out, task, x_key)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


TABLE_NOTE = (
    "Final deterministic evaluation return, alone (rivals' part zero), mean ± std over seeds, after "
    "the env steps shown; beside it the same policies in Gymnasium's own v5 env (`python -m "
    f"sweeps.gym_eval`, {GYM_EPISODES} episodes per seed) and, in brackets, the share of our return "
    "they keep there. The paper's numbers are its table's, over 10 seeds, \"after convergence\": 30M env "
    "steps (50M for Walker2d) is its authors' earlier code's run, which the paper does not state. "
    "Published PPO's are single-robot PPO after 1M env steps in older MuJoCo envs, each ± as its "
    "source gives it: SB3's zoo over one trained agent's evaluation episodes (v3), Tianshou's the \"max "
    "average return over 10 trials\" of its README (v3), CleanRL's over 3 seeds (v4) (sweeps/ppo_baselines.csv; the paper's "
    "own baseline columns are in sweeps/paper_table.csv). Robot samples: all racers' together; with "
    "one policy per racer (`Sp`) each policy learned from 1/N of them. Non-finite racers: "
    "training racers put out by a non-finite action or physics state, over the whole run and all seeds. "
)
STATS_NOTE = (
    "Each Comp cell against its controls (the same variant without competition, and with "
    "noise; the paper's method, Sh-Decent-Comp, also against the ablation's Sh-Cent-Comp and "
    "Sp-Decent-Comp), at equal env steps (final evaluations){robot}: Welch's t-test, a bootstrap "
    "95 % CI of the difference of means, Holm's correction over each basis's rows (* where p < 0.05)."
    "{iqm} `sweeps/stats.py` says how."
)
STATS_SA_PARTS = dict(
    robot=(
        " and at equal robot samples (curves read at the SA cell's robot samples, each seed's linearly "
        "between its evaluations; Comp against SA too: for two cells of N racers each that is 1/N of the "
        "way into their runs, a comparison of early learning, where `results/README.md` compares cells of "
        "the same racers at their end only)"
    ),
    iqm=" Then the IQM of SA-normalised returns over tasks with stratified bootstrap CIs (rliable).",
)
STATS_NO_SA_PARTS = dict(
    robot="",
    iqm=(
        " This grid has no SA cell, so no rows at equal robot samples and no "
        "IQM over tasks here: `results/README.md` has them across the grids."
    ),
)


def stats_note(finals: list[CellResult]) -> str:
    """STATS_NOTE for a grid's finished cells: what it compares depends on whether it has SA cells."""
    return STATS_NOTE.format(**(STATS_SA_PARTS if any(f.variant == "SA" for f in finals) else STATS_NO_SA_PARTS))


VIDEO_STEPS = 300  # a short race per task in the report
VIDEO_SIZE = (320, 180)
RUN_DIGEST_CHARS = 16  # of a run's sha256 in its GIF: enough to tell runs apart


def proposed_cell(finals: list[CellResult], task: str) -> CellResult | None:
    """The task's cell of the paper's method (shared policy, local critic, relative competition)
    with the best final evaluation, or None if the grid has none."""
    cells = [f for f in finals if f.task == task and parse(f.variant).is_method]
    return max(cells, key=lambda f: f.eval_return_mean) if cells else None


def run_stamp(cell: str) -> str:
    """Which run of `cell` (a folder) is there: a digest of its final.json. A race GIF carries the
    stamp of the run it shows, so a clone can tell a GIF of its cells from one of an earlier run."""
    with open(os.path.join(cell, "final.json"), "rb") as f:
        return f"race of run sha256:{hashlib.sha256(f.read()).hexdigest()[:RUN_DIGEST_CHARS]}"


def race_gif(out: str, final: CellResult) -> str:
    """A GIF (in `out`) of the best seed of `final`'s cell racing its rivals: its path, or why there is none."""
    from mjx_race.render import gif_comment
    from ppo.checkpoint import NoCheckpoint
    from sweeps.render import render_cell  # MuJoCo's renderer: imported where a video is made

    path = os.path.join(out, f"race_{final.task}__{final.variant}.gif")
    cell = final.folder
    stamp = run_stamp(cell)
    if gif_comment(path) == stamp:
        return path  # made from this very run of the cell
    try:
        render_cell(cell, steps=VIDEO_STEPS, out=path, gif=False, width=VIDEO_SIZE[0], height=VIDEO_SIZE[1], comment=stamp)
    except NoCheckpoint as err:  # a cell read back without checkpoints (a clone), its GIF of another run
        stale = f"{os.path.basename(path)} is of another run of the cell; " if os.path.exists(path) else ""
        return f"no video: {stale}{err}"
    except RuntimeError as err:  # no OpenGL here: the report says so instead of failing the grid
        return f"no video: {err}"
    return path


def _drop_other_races(out: str, cell: CellResult) -> None:
    """Deletes the task's race GIFs in `out` of cells other than `cell`, its best one now: the
    report shows one race per task, and a GIF it no longer shows would stay in results/ for good."""
    keep = f"race_{cell.task}__{cell.variant}.gif"
    for name in os.listdir(out):
        if name.startswith(f"race_{cell.task}__") and name.endswith(".gif") and name != keep:
            os.remove(os.path.join(out, name))


def _races(out: str, finals: list[CellResult]) -> tuple[list[str], list[str]]:
    """(GIF paths, markdown paragraphs): a race of each task's best cell of the paper's method."""
    gifs, races = [], []
    for task in dict.fromkeys(f.task for f in finals):
        cell = proposed_cell(finals, task)
        if cell:
            _drop_other_races(out, cell)
            gif = race_gif(out, cell)
            ok = gif.endswith(".gif")
            gifs += [gif] if ok else []
            shown = f"![race]({os.path.basename(gif)})" if ok else gif
            races.append(
                f"**{task}, {cell.variant}** (best seed; until every racer is out, at most {VIDEO_STEPS} steps):\n\n{shown}\n"
            )
    return gifs, races


def write_report(
    out: str, grid_name: str, finals: list[CellResult], videos: bool = True, cells_done: tuple[int, int] | None = None
) -> dict:
    """Writes every output of the grid (`cells_done`: (done, total) of the whole grid, shown);
    returns their paths."""
    write_summary(out, finals)
    table = table_markdown(finals)
    write_atomic(os.path.join(out, "table.md"), table + "\n")
    plots = []
    for task in dict.fromkeys(f.task for f in finals):
        curves = {f.variant: evaluations(f.folder) for f in finals if f.task == task}
        plots += plot_curves(out, task, curves)
    links = "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in plots)
    gifs, races = _races(out, finals) if videos else ([], [])
    race_md = "\n## Races\n\n" + "\n".join(races) if races else ""
    from sweeps import stats  # scipy, statsmodels, rliable: imported where a report is written

    numbers = stats.stats_markdown(finals)
    write_atomic(os.path.join(out, "stats.md"), numbers + "\n")
    stats_md = f"\n## Statistics\n\n{stats_note(finals)}\n\n{numbers}\n" if numbers else ""
    progress = f"Cells done: {cells_done[0]} of the grid's {cells_done[1]}. " if cells_done else ""
    report = (
        f"# Grid `{grid_name}`\n\n{progress}{TABLE_NOTE}[summary.csv](summary.csv)\n\n{table}\n\n"
        f"## Learning curves\n\n{links}\n{stats_md}{race_md}"
    )
    write_atomic(os.path.join(out, "report.md"), report)
    return {"table": os.path.join(out, "table.md"), "report": os.path.join(out, "report.md"), "plots": plots, "videos": gifs}


# the paper's table gives two settings per racer count N (SA at N = 1 for both): its lines here
RACER_SETTINGS = {"Sh-Decent": ("C0", -0.05), "Sh-Decent-Comp": ("C3", 0.05)}  # colour, x shift apart
RACERS_FILE = "racers.png"
PAPER_MAX_RACERS = 5  # the paper's table: N = 1 (SA) to 5
PANEL_SIZE = (3.2, 3.4)  # inches, one task's panel
LEGEND_SPACE = 0.1  # the figure's bottom share, under the panels, for the legend
OURS_STYLE = dict(linestyle="-", marker="o")
PAPER_STYLE = dict(linestyle=":", marker="o", markerfacecolor="none")


def racer_points(finals: dict[str, CellResult], setting: str) -> list[tuple[int, float, float]]:
    """(N, mean, std) of a task's cells of `setting` (the paper's CSV's, as "Sh-Decent"), SA as
    N = 1, in N's order; `finals`: {variant: its cell} of one task."""
    return sorted(
        (f.num_racers, f.eval_return_mean, f.eval_return_std)
        for v, f in finals.items()
        if v == "SA" or paper_setting(v) == setting
    )


def paper_racer_points(task: str, setting: str) -> list[tuple[int, float, float]]:
    """(N, mean, std) of the paper's table for `task` ("MultiAnt") and `setting`, SA as N = 1; a
    std the paper does not give is nan (no error bar drawn)."""
    paper, points = paper_numbers(), []
    for n in range(1, PAPER_MAX_RACERS + 1):
        mean, std = paper.get((task.removeprefix("Multi"), "SA" if n == 1 else setting, n), ("", ""))
        if mean:
            points.append((n, float(mean), float(std) if std else float("nan")))
    return points


def plot_racers(path: str, by_task: dict[str, dict[str, CellResult]]) -> str:
    """One panel per task of `by_task` ({task: {variant: its cell}}): final return alone against the
    racer count N, ours (solid, ± std over seeds) and the paper's table (dotted, hollow), per setting."""
    fig, axes = plt.subplots(1, len(by_task), figsize=(PANEL_SIZE[0] * len(by_task), PANEL_SIZE[1]), squeeze=False)
    for ax, (task, finals) in zip(axes[0], by_task.items()):
        for setting, (colour, shift) in RACER_SETTINGS.items():
            for source, points, style in (
                ("ours", racer_points(finals, setting), OURS_STYLE),
                ("the paper", paper_racer_points(task, setting), PAPER_STYLE),
            ):
                if points:
                    n, mean, std = map(np.asarray, zip(*points))
                    ax.errorbar(n + shift, mean, yerr=std, color=colour, capsize=3, label=f"{setting} ({source})", **style)
        ax.set(title=task.removeprefix("Multi"), xlabel="racers N (1: SA)", xticks=range(1, PAPER_MAX_RACERS + 1))
    axes[0][0].set_ylabel("evaluation return (alone)")
    entries = {label: handle for ax in axes[0] for handle, label in zip(*ax.get_legend_handles_labels())}
    fig.legend(entries.values(), entries.keys(), loc="lower center", ncol=len(entries), fontsize="small")
    fig.tight_layout(rect=(0, LEGEND_SPACE, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return path
