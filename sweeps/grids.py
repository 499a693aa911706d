"""The experiment grids: tasks x variants x seeds, with a budget preset per grid."""

from __future__ import annotations

import dataclasses

PAPER_STEPS = {"MultiWalker2d": 50_000_000}  # the paper's budget: 30M env steps, 50M for Walker2d
PAPER_DEFAULT_STEPS = 30_000_000
PAPER_TABLE_TASKS = ("MultiAnt", "MultiWalker2d", "MultiHalfCheetah", "MultiHopper")
BETA_TASKS = ("MultiHalfCheetah",)  # the paper's Beta policy


@dataclasses.dataclass(frozen=True)
class Budget:
    """Run length and batch shape of every cell of a grid."""

    total_env_steps: int
    """Environment (world) steps per run; `paper` uses PAPER_STEPS instead."""
    rollout_length: int
    """Steps per world per update."""
    num_worlds: int
    """Worlds per seed."""
    chunk: int
    """Updates per compiled chunk (between evaluations and checkpoints). A last, shorter chunk is
    another program to compile, so `cpu` budgets come in whole chunks."""
    num_epochs: int = 15
    """PPO epochs per update."""

    def steps_for(self, task: str, paper: bool) -> int:
        return PAPER_STEPS.get(task, PAPER_DEFAULT_STEPS) if paper else self.total_env_steps


@dataclasses.dataclass(frozen=True)
class Grid:
    name: str
    """Folder name under results/."""
    tasks: tuple[str, ...]
    variants: tuple[str, ...]
    """Paper notation, parsed by `sweeps.variants.parse`."""
    seeds: int
    budgets: dict
    """`cpu` and `paper` Budget presets."""
    description: str = ""


_PAPER = Budget(PAPER_DEFAULT_STEPS, 1000, 15, 10)
_TABLE_VARIANTS = ("SA",) + tuple(f"{x}A-Sh-Decent" for x in range(2, 6)) + ("3A-Sh-Decent-Noi",) + tuple(
    f"{x}A-Sh-Decent-Comp" for x in range(2, 6))

GRIDS = {
    "smoke": Grid(
        "smoke", ("MultiHopper",), ("2A-Sh-Decent", "2A-Sh-Decent-Comp"), 2,
        {"cpu": Budget(2 * 16 * 8, 16, 8, 1, num_epochs=2), "paper": _PAPER},
        "the tests' grid: two cells of one compiled program (competition is data)"),
    "quick": Grid(
        "quick", ("MultiHopper",), ("SA", "2A-Sh-Decent-Comp"), 2,
        {"cpu": Budget(102_400, 128, 16, 10, num_epochs=10), "paper": _PAPER},
        "minutes on 2 cores: the default of `python -m sweep`"),
    "table": Grid(
        "table", PAPER_TABLE_TASKS, _TABLE_VARIANTS, 10,
        {"cpu": Budget(1_024_000, 256, 16, 10), "paper": _PAPER},
        "the paper's table"),
    "ablation": Grid(
        "ablation", PAPER_TABLE_TASKS,
        ("3A-Sh-Decent", "3A-Sh-Cent", "3A-Sh-Cent-Comp", "3A-Sp-Decent-Comp", "3A-Sh-Decent-Comp"), 10,
        {"cpu": Budget(1_024_000, 256, 16, 10), "paper": _PAPER},
        "the paper's ablation of sharing, critic input and competition"),
}
