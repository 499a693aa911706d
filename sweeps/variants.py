"""The paper's variant names (`SA`, `3A-Sh-Decent-Comp`, ...) parsed to the axes they set."""

from __future__ import annotations

import dataclasses
import re

SHARING = {"Sh": "shared", "Sp": "separate"}
CRITIC = {"Decent": "local", "Cent": "global"}
COMPETITION = {"": "none", "Comp": "relative", "Noi": "noise"}
_NAME = re.compile(r"^(?P<n>\d+)A-(?P<share>[A-Za-z]+)-(?P<critic>[A-Za-z]+)(?:-(?P<comp>[A-Za-z]+))?$")
GRAMMAR = ("SA, or <X>A-<Sh|Sp>-<Decent|Cent>[-<Comp|Noi>] with X >= 1 racers "
           "(e.g. 3A-Sh-Decent-Comp)")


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

    @property
    def name(self) -> str:
        if self.num_racers == 1 and self.competition == "none":
            return "SA"
        share = {v: k for k, v in SHARING.items()}[self.policy_sharing]
        critic = {v: k for k, v in CRITIC.items()}[self.critic_input]
        comp = {v: k for k, v in COMPETITION.items()}[self.competition]
        return "-".join(p for p in (f"{self.num_racers}A", share, critic, comp) if p)

    @property
    def is_method(self) -> bool:
        """The paper's method: a shared policy, a local critic input, relative competition."""
        return (self.competition, self.policy_sharing, self.critic_input) == ("relative", "shared", "local")


def parse(name: str) -> Variant:
    """`3A-Sh-Decent-Comp` -> Variant(3, "relative", "shared", "local"); `SA` is one racer alone."""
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
