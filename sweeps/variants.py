"""The paper's variant names (`SA`, `3A-Sh-Decent-Comp`, ...) parsed to the axes they set, and
issue 40's mechanisms as a suffix (`3A-Sh-Decent-Comp+rival-fixed-scale`)."""

from __future__ import annotations

import dataclasses
import re

SHARING = {"Sh": "shared", "Sp": "separate"}
CRITIC = {"Decent": "local", "Cent": "global"}
COMPETITION = {"": "none", "Comp": "relative", "Noi": "noise"}
_NAME = re.compile(r"^(?P<n>\d+)A-(?P<share>[A-Za-z]+)-(?P<critic>[A-Za-z]+)(?:-(?P<comp>[A-Za-z]+))?$")
GRAMMAR = (
    "SA, or <X>A-<Sh|Sp>-<Decent|Cent>[-<Comp|Noi>] with X >= 1 racers (e.g. 3A-Sh-Decent-Comp), then optionally +<mechanism>"
)
ALL_MODES = tuple(COMPETITION.values())


@dataclasses.dataclass(frozen=True)
class Mechanism:
    """A change to the competition channel that might explain why Comp trails Decent (issue 40):
    the settings it sets beyond the variant's axes, each default today's behaviour."""

    config: tuple = ()
    """(PPOConfig field, value) pairs."""
    env: tuple = ()
    """(`mjx_race.make` override, value) pairs: TaskConfig fields of the race."""
    competitions: tuple[str, ...] = ALL_MODES
    """The competition modes it changes anything in; on any other it would rerun the plain variant."""
    needs_falls: bool = False
    """Only on tasks whose racers can fall (a health check)."""
    by_task: tuple = ()
    """(task, ((PPOConfig field, value), ...)) pairs set after `config` on that task; where
    given, only the tasks it names have cells."""
    text: str = ""
    """What it changes, as the results pages say it."""

    def config_for(self, task: str) -> tuple:
        """(PPOConfig field, value) pairs on `task`: `config`, then `by_task`'s for it."""
        return self.config + dict(self.by_task).get(task, ())


RIVAL_SPREAD = {"MultiAnt": (10.0, 0.8), "MultiHalfCheetah": (20.0, 1.6)}
"""Per task, the std of a rival's forward gap (m) and speed difference (m/s) over a 1M-step run of
Comp, as its running normaliser tracks them (pooled with the racer's own zero slot, as it pools
them), rounded: `results/mechanism/gap.md`'s "rival inputs" table, from the first Comp mechanism
cells (Ant 3A's rival-fixed-scale and own-x, HalfCheetah 5A's rival-fixed-scale; the `table`
grid's plain Comp cells have no policy files). Walker2d's is about 1 m and 1 m/s, rival-fixed-
scale's own scale, so it has no cell of rival-spread-scale."""

MECHANISMS = {
    "rival-fixed-scale": Mechanism(
        config=(("rival_obs", "fixed_scale"),),
        competitions=("relative",),  # Decent's slots are zero either way: its cell is the plain variant's
        text="Comp's rival gaps left out of the running normaliser and divided by a fixed 1 m and 1 m/s instead",
    ),
    "rival-spread-scale": Mechanism(
        config=(("rival_obs", "fixed_scale"),),
        competitions=("relative",),
        by_task=tuple((task, (("rival_x_scale", x), ("rival_v_scale", v))) for task, (x, v) in RIVAL_SPREAD.items()),
        text=(
            "rival-fixed-scale at the spread the gaps reach in training (`sweeps.variants.RIVAL_SPREAD`): "
            "late gaps reach the networks at about the running normaliser's unit scale, an early race's "
            "centimetre gaps stay small (the normaliser's early blow-up alone)"
        ),
    ),
    "own-x": Mechanism(
        env=(("observe_own_x", True),),
        text="the racer's own absolute forward position in its observation, as the authors' envs have it; Comp and Decent",
    ),
    "layernorm": Mechanism(
        config=(("input_norm", "layernorm"), ("normalize_obs", False)),
        text="an input LayerNorm (the authors' MAPPO) instead of the running normaliser; Comp and Decent",
    ),
    "fallen-hidden": Mechanism(
        env=(("hide_fallen_rivals", True),),
        competitions=("relative",),
        needs_falls=True,
        text="a fallen rival's slot reads zero from its fall on, not its frozen, growing gap; tasks whose racers fall",
    ),
    # one compiled program serves it and rival-fixed-scale's Comp
    "noise-raw-scale": Mechanism(
        config=(("rival_obs", "fixed_scale"),),
        competitions=("noise",),
        text=(
            "Noi's N(0, 1) noise read as metres and m/s and fed at rival-fixed-scale's scale, not standardised "
            "to unit variance: the noise control of rival-fixed-scale"
        ),
    ),
}


@dataclasses.dataclass(frozen=True)
class Variant:
    """One training variant of the paper's table."""

    num_racers: int
    """Racers per world (X)."""
    competition: str
    """`none`, `relative` (Comp) or `noise` (Noi)."""
    policy_sharing: str
    """`shared` (Sh) or `separate` (Sp)."""
    critic_input: str
    """`local` (Decent) or `global` (Cent)."""
    mechanism: str = ""
    """A key of MECHANISMS (the name's `+<mechanism>` suffix), or "" for the paper's variant."""

    @property
    def name(self) -> str:
        suffix = f"+{self.mechanism}" if self.mechanism else ""
        if self.num_racers == 1 and self.competition == "none":
            return "SA" + suffix
        share = {v: k for k, v in SHARING.items()}[self.policy_sharing]
        critic = {v: k for k, v in CRITIC.items()}[self.critic_input]
        comp = {v: k for k, v in COMPETITION.items()}[self.competition]
        return "-".join(p for p in (f"{self.num_racers}A", share, critic, comp) if p) + suffix

    @property
    def is_method(self) -> bool:
        """The paper's method: a shared policy, a local critic input, relative competition."""
        return (self.competition, self.policy_sharing, self.critic_input) == ("relative", "shared", "local")


def parse(name: str) -> Variant:
    """`3A-Sh-Decent-Comp` -> Variant(3, "relative", "shared", "local"); `SA` is one racer alone;
    a `+<mechanism>` suffix (a key of MECHANISMS) sets `mechanism`."""
    base, plus, mechanism = name.partition("+")
    if not plus:
        return _parse_base(name)
    if mechanism not in MECHANISMS:
        raise ValueError(f"variant {name!r}: unknown mechanism {mechanism!r}; allowed: {list(MECHANISMS)}")
    variant = dataclasses.replace(_parse_base(base), mechanism=mechanism)
    allowed = MECHANISMS[mechanism].competitions
    if variant.competition not in allowed:
        names = [k or "(none: Decent/Cent)" for k, v in COMPETITION.items() if v in allowed]
        raise ValueError(
            f"variant {name!r}: {mechanism} changes nothing under competition "
            f"{variant.competition!r} (it would rerun {base}); allowed: {names}"
        )
    return variant


def _parse_base(name: str) -> Variant:
    """A name without a mechanism suffix."""
    if name == "SA":
        return Variant(1, "none", "shared", "local")
    match = _NAME.match(name)
    if not match:
        raise ValueError(f"cannot parse variant {name!r}: expected {GRAMMAR}")
    parts = match.groupdict()
    for part, table in (("share", SHARING), ("critic", CRITIC), ("comp", COMPETITION)):
        if (parts[part] or "") not in table:
            allowed = [k for k in table if k]
            raise ValueError(f"variant {name!r}: unknown part {parts[part]!r}; allowed: {allowed} ({GRAMMAR})")
    n = int(parts["n"])
    if n < 1:
        raise ValueError(f"variant {name!r}: racer count must be >= 1 ({GRAMMAR})")
    return Variant(n, COMPETITION[parts["comp"] or ""], SHARING[parts["share"]], CRITIC[parts["critic"]])
