"""The experiment grids: tasks x variants x seeds, with a budget preset per grid."""

from __future__ import annotations

import dataclasses

# The paper's budget: 30M env steps, 50M for Walker2d. A run is whole updates, so `Budget.steps_for`
# rounds these down to a multiple of its rollout_length x num_worlds: at 1000 x 15 = 15,000 steps
# per update, 30M is 2000 updates and Walker2d's 50M is 3333 updates = 49,995,000 steps.
PAPER_STEPS = {"MultiWalker2d": 50_000_000}
PAPER_DEFAULT_STEPS = 30_000_000
PAPER_TABLE_TASKS = ("MultiAnt", "MultiWalker2d", "MultiHalfCheetah", "MultiHopper")
BETA_TASKS = ("MultiHalfCheetah",)  # the paper's Beta policy


@dataclasses.dataclass(frozen=True)
class Budget:
    """Run length and batch shape of every cell of a grid."""

    total_env_steps: int
    """Environment (world) steps per run; `paper` uses PAPER_STEPS instead (see `steps_for`)."""
    rollout_length: int
    """Steps per world per update."""
    num_worlds: int
    """Worlds per seed."""
    chunk: int
    """Updates per compiled chunk (between evaluations and checkpoints). A last, shorter chunk is
    another program to compile, so `cpu` budgets come in whole chunks."""
    num_epochs: int = 15
    """PPO epochs per update."""

    @property
    def steps_per_update(self) -> int:
        return self.rollout_length * self.num_worlds

    def steps_for(self, task: str, paper: bool) -> int:
        """Env steps of a run of `task`: `total_env_steps`, or with `paper` the paper's (PAPER_STEPS)
        rounded down to whole updates of `steps_per_update` (Walker2d's 50M at 1000 x 15 is 3333
        updates, 49,995,000 steps: the paper's count is not a whole number of updates)."""
        if not paper:
            return self.total_env_steps
        paper_steps = PAPER_STEPS.get(task, PAPER_DEFAULT_STEPS)
        return paper_steps // self.steps_per_update * self.steps_per_update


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
