"""The layers import one way: mjx_race < ppo < sweeps (a lower one never imports a higher one)."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
HIGHER = {"mjx_race": {"ppo", "sweeps", "sweep"}, "ppo": {"sweeps", "sweep"}}


def _imported(path: pathlib.Path) -> set[str]:
    """Top-level package of every import in a file, wherever it is (function-level ones too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("layer", sorted(HIGHER))
def test_a_layer_never_imports_a_higher_one(layer):
    files = sorted((ROOT / layer).glob("*.py"))
    assert files
    wrong = {str(f.relative_to(ROOT)): sorted(_imported(f) & HIGHER[layer]) for f in files}
    assert not {f: w for f, w in wrong.items() if w}
