"""The experiment grids: tasks x variants x seeds, with a budget preset per grid."""

from __future__ import annotations

import dataclasses

from ppo.config import CPU_1M, CPU_1M_TASK_FIELDS, PAPER, PPOConfig

# The paper's budget: 30M env steps, 50M for Walker2d. A run is whole updates, so `Budget.steps_for`
# rounds these down to a multiple of its rollout_length x num_worlds: at 1000 x 15 = 15,000 steps
# per update, 30M is 2000 updates and Walker2d's 50M is 3333 updates = 49,995,000 steps.
PAPER_STEPS = {"MultiWalker2d": 50_000_000}
PAPER_DEFAULT_STEPS = 30_000_000
PAPER_TABLE_TASKS = ("MultiAnt", "MultiWalker2d", "MultiHalfCheetah", "MultiHopper")
ALL_TASKS = ("MultiHopper", "MultiWalker2d", "MultiHalfCheetah", "MultiAnt", "MultiSwimmer", "MultiHumanoid")
BETA_TASKS = ("MultiHalfCheetah",)  # the paper's Beta policy
FINDINGS_GRIDS = ("table", "ablation")  # whose cells results/README.md tests the paper's claims on


def distribution_for(task: str) -> str:
    """The policy distribution a grid's cell of `task` trains: the paper's Beta or a Gaussian."""
    return "beta" if task in BETA_TASKS else "gaussian"


@dataclasses.dataclass(frozen=True)
class Budget:
    """How every cell of a grid trains: a named PPO preset, how long, and how often it reports."""

    cfg: PPOConfig
    """The PPO configuration (a preset of `ppo.config.PRESETS`, with this grid's total steps); a
    cell overrides only its own fields (sharing, critic input, distribution)."""
    chunk: int
    """Updates per compiled chunk (between evaluations and checkpoints). A last, shorter chunk is
    another program to compile, so `cpu` budgets come in whole chunks."""
    paper_steps: bool = False
    """Run the paper's length per task (PAPER_STEPS) instead of `cfg.total_env_steps`."""
    task_fields: dict = dataclasses.field(default_factory=dict)
    """{task: {PPOConfig field: value}}: where one task's preset differs (CPU_1M_TASK_FIELDS)."""

    def steps_for(self, task: str) -> int:
        """Env steps of a run of `task`: `cfg.total_env_steps`, or with `paper_steps` the paper's
        rounded down to whole updates (Walker2d's 50M at 1000 x 15 is 3333 updates, 49,995,000
        steps: the paper's count is not a whole number of updates)."""
        if not self.paper_steps:
            return self.cfg.total_env_steps
        per_update = self.cfg.env_steps_per_update
        return PAPER_STEPS.get(task, PAPER_DEFAULT_STEPS) // per_update * per_update

    def config_for(self, task: str, **cell_fields) -> PPOConfig:
        """The cell's PPOConfig: this budget's, with the task's run length and own fields, then the
        cell's fields."""
        fields = {**self.task_fields.get(task, {}), **cell_fields}
        return self.cfg.replace(total_env_steps=self.steps_for(task), **fields)


def preset_for(task: str, budget: Budget) -> PPOConfig:
    """What `budget` trains a single-agent cell of `task` with (its distribution included)."""
    return budget.config_for(task, distribution=distribution_for(task))


@dataclasses.dataclass(frozen=True)
class Grid:
    name: str
    """Folder name under results/."""
    tasks: tuple[str, ...]
    variants: tuple[str, ...]
    """Paper notation, parsed by `sweeps.variants.parse`."""
    seeds: int
    budgets: dict
    """`cpu` and `paper` Budgets."""
    description: str = ""
    gymnasium_physics: bool = False
    """On the `c` backend, run Gymnasium's exact physics options instead of the backend's default
    (`mjx_race.gymnasium_options`): the `sa` grid, compared with PPO published on Gymnasium. MJX
    has no PGS solver (Humanoid's), so on `mjx` every grid runs the mjx profiles."""
    cells: tuple[tuple[str, str], ...] = ()
    """(task, variant) pairs in the order they run, each of `tasks` x `variants`; empty: every
    variant over every task, variant by variant (comparisons complete early)."""

    def run_order(self) -> list[tuple[str, str]]:
        """The grid's (task, variant) cells in the order they run."""
        if self.cells:
            return list(self.cells)
        return [(t, v) for v in self.variants for t in self.tasks]


_PAPER = Budget(PAPER, chunk=10, paper_steps=True)
_CPU_1M = Budget(CPU_1M, chunk=20, task_fields=CPU_1M_TASK_FIELDS)  # 500 updates of 2048 env steps: 25 evaluations
# In the order they run (a grid runs variant by variant, each over all its tasks): the paper's
# comparisons first, SA, then Decent and Comp at N = 2 and 3, Noi, then N = 4 and 5.
_TABLE_VARIANTS = (
    "SA",
    "2A-Sh-Decent",
    "2A-Sh-Decent-Comp",
    "3A-Sh-Decent",
    "3A-Sh-Decent-Comp",
    "3A-Sh-Decent-Noi",
    "4A-Sh-Decent",
    "4A-Sh-Decent-Comp",
    "5A-Sh-Decent",
    "5A-Sh-Decent-Comp",
)

# Issue 40's grids. `mechanism`: the cpu preset at 1M steps on the cells where Comp trails Decent
# most (Ant 3A, Walker2d 5A, HalfCheetah 5A), one mechanism of `sweeps.variants.MECHANISMS` per cell,
# compared with the `table` grid's plain cells of the same shape; `long`: the main claim at 5x the
# steps, the learning rate annealed over the longer run (its schedule spans `num_updates`).
# Both end on an evaluation of FINAL_EVAL_EPISODES episodes (the endpoint), the rest as `cpu`'s.
FINAL_EVAL_EPISODES = 10
_CPU_1M_ENDPOINT = dataclasses.replace(_CPU_1M, cfg=CPU_1M.replace(final_eval_episodes=FINAL_EVAL_EPISODES))
LONG_STEPS = 5_120_000  # 2500 updates of 2048 env steps: 125 evaluations at cpu's chunk of 20
_CPU_5M = dataclasses.replace(_CPU_1M, cfg=CPU_1M.replace(total_env_steps=LONG_STEPS, final_eval_episodes=FINAL_EVAL_EPISODES))
_ANT, _WALKER, _CHEETAH = "MultiAnt", "MultiWalker2d", "MultiHalfCheetah"
# Ant 3A's rival-fixed-scale and own-x first (its gap opens over training), then each mechanism on
# Walker2d and HalfCheetah 5A (Comp; Decent too where the mechanism changes Decent: own-x,
# layernorm; fallen-hidden not on HalfCheetah, which never falls), then Ant 3A's other mechanisms.
# rival-spread-scale, added after the first rival-fixed-scale cells widened the gap where the gaps
# spread to 10-20 m (Ant, HalfCheetah), runs next on those two.
_MECHANISM_CELLS = (
    (_ANT, "3A-Sh-Decent-Comp+rival-fixed-scale"),
    (_ANT, "3A-Sh-Decent-Comp+own-x"),
    (_ANT, "3A-Sh-Decent+own-x"),
    (_WALKER, "5A-Sh-Decent-Comp+rival-fixed-scale"),
    (_CHEETAH, "5A-Sh-Decent-Comp+rival-fixed-scale"),
    (_ANT, "3A-Sh-Decent-Comp+rival-spread-scale"),
    (_CHEETAH, "5A-Sh-Decent-Comp+rival-spread-scale"),
    (_WALKER, "5A-Sh-Decent-Comp+own-x"),
    (_WALKER, "5A-Sh-Decent+own-x"),
    (_CHEETAH, "5A-Sh-Decent-Comp+own-x"),
    (_CHEETAH, "5A-Sh-Decent+own-x"),
    (_WALKER, "5A-Sh-Decent-Comp+layernorm"),
    (_WALKER, "5A-Sh-Decent+layernorm"),
    (_CHEETAH, "5A-Sh-Decent-Comp+layernorm"),
    (_CHEETAH, "5A-Sh-Decent+layernorm"),
    (_WALKER, "5A-Sh-Decent-Comp+fallen-hidden"),
    (_WALKER, "5A-Sh-Decent-Noi+noise-raw-scale"),
    (_CHEETAH, "5A-Sh-Decent-Noi+noise-raw-scale"),
    (_ANT, "3A-Sh-Decent-Comp+layernorm"),
    (_ANT, "3A-Sh-Decent+layernorm"),
    (_ANT, "3A-Sh-Decent-Comp+fallen-hidden"),
    (_ANT, "3A-Sh-Decent-Noi+noise-raw-scale"),
)
_LONG_TASKS = ("MultiHopper", _WALKER, _CHEETAH, _ANT)  # Ant last: if the measured time allows
_LONG_VARIANTS = ("3A-Sh-Decent", "3A-Sh-Decent-Comp", "3A-Sh-Decent-Noi")


def _unique(items) -> tuple:
    return tuple(dict.fromkeys(items))


GRIDS = {
    "smoke": Grid(
        "smoke",
        ("MultiHopper",),
        ("2A-Sh-Decent", "2A-Sh-Decent-Comp"),
        2,
        {
            "cpu": Budget(
                CPU_1M.replace(rollout_length=16, num_worlds=8, total_env_steps=2 * 16 * 8, num_epochs=2, num_minibatches=2),
                chunk=1,
            ),
            "paper": _PAPER,
        },
        "the tests' grid: two cells of one compiled program (competition is data)",
    ),
    "quick": Grid(
        "quick",
        ("MultiHopper",),
        ("SA", "2A-Sh-Decent-Comp"),
        2,
        {"cpu": Budget(CPU_1M.replace(total_env_steps=102_400), chunk=10), "paper": _PAPER},
        "minutes on 2 cores: the default of `python -m sweep`",
    ),
    "sa": Grid(
        "sa",
        ALL_TASKS,
        ("SA",),
        10,
        {"cpu": _CPU_1M, "paper": _PAPER},
        "single-agent PPO on every task, beside the published 1M-step PPO scores",
        gymnasium_physics=True,
    ),
    "table": Grid("table", PAPER_TABLE_TASKS, _TABLE_VARIANTS, 10, {"cpu": _CPU_1M, "paper": _PAPER}, "the paper's table"),
    "ablation": Grid(
        "ablation",
        PAPER_TABLE_TASKS,
        ("3A-Sh-Decent", "3A-Sh-Cent", "3A-Sh-Cent-Comp", "3A-Sp-Decent-Comp", "3A-Sh-Decent-Comp"),
        10,
        {"cpu": _CPU_1M, "paper": _PAPER},
        "the paper's ablation of sharing, critic input and competition",
    ),
    "mechanism": Grid(
        "mechanism",
        _unique(t for t, _ in _MECHANISM_CELLS),
        _unique(v for _, v in _MECHANISM_CELLS),
        10,
        {"cpu": _CPU_1M_ENDPOINT},
        "issue 40: which change to the competition channel closes Comp's gap to Decent (beside the table grid's plain cells)",
        cells=_MECHANISM_CELLS,
    ),
    "long": Grid(
        "long",
        _LONG_TASKS,
        _LONG_VARIANTS,
        10,
        {"cpu": _CPU_5M},
        "issue 40: the main claim at 5,120,000 env steps, task by task",
        cells=tuple((t, v) for t in _LONG_TASKS for v in _LONG_VARIANTS),
    ),
}
