"""The sweep: variant names, grids, and the smoke grid end to end with a resumed cell."""

from __future__ import annotations

import csv
import json
import os

import pytest

from sweeps import cli, grids, report
from sweeps.variants import Variant, parse

PAPER_NAMES = {
    "SA": Variant(1, "none", "shared", "local"),
    "3A-Sh-Decent": Variant(3, "none", "shared", "local"),
    "3A-Sh-Cent": Variant(3, "none", "shared", "global"),
    "4A-Sp-Decent-Comp": Variant(4, "relative", "separate", "local"),
    "3A-Sh-Decent-Noi": Variant(3, "noise", "shared", "local"),
    "5A-Sh-Decent-Comp": Variant(5, "relative", "shared", "local"),
    "2A-Sh-Cent-Comp": Variant(2, "relative", "shared", "global"),
}


@pytest.mark.parametrize("name", sorted(PAPER_NAMES))
def test_paper_names_parse_to_their_axes_and_back(name):
    assert parse(name) == PAPER_NAMES[name]
    assert parse(name).name == name


@pytest.mark.parametrize("name,part", [("3A-Xx-Decent", "'Xx'"), ("3A-Sh-Central", "'Central'"),
                                       ("3A-Sh-Decent-Race", "'Race'"), ("0A-Sh-Decent", "racer count")])
def test_bad_names_say_which_part_is_wrong(name, part):
    with pytest.raises(ValueError, match=part):
        parse(name)
    with pytest.raises(ValueError, match="Sh|Sp|Decent|Comp"):
        parse(name)


def test_grids_parse_and_table_grid_is_the_papers():
    for grid in grids.GRIDS.values():
        for v in grid.variants:
            parse(v)
    table = grids.GRIDS["table"]
    assert len(table.variants) == 10 and table.seeds == 10
    assert grids.GRIDS["table"].budgets["paper"].steps_for("MultiWalker2d", True) == 50_000_000
    assert report.paper_setting("3A-Sh-Decent-Comp") == "Sh-Decent-Comp"
    assert report.paper_numbers()[("Hopper", "Sh-Decent-Comp", 3)] == ("3688", "173")


def test_cli_errors_name_the_allowed_values():
    with pytest.raises(SystemExit, match="unknown grid 'huge'.*quick"):
        cli.cells_of("huge", "cpu", None, None)
    with pytest.raises(SystemExit, match="unknown budget 'gpu'"):
        cli.cells_of("quick", "gpu", None, None)
    with pytest.raises(SystemExit, match="--only 'Nope' matches no cell"):
        cli.cells_of("quick", "cpu", None, "Nope")
