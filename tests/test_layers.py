"""The code's shape: layers import one way (mjx_race < ppo < sweeps), functions stay short, nothing
points outside the repository."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
HIGHER = {"mjx_race": {"ppo", "sweeps", "sweep"}, "ppo": {"sweeps", "sweep"}}
CODE = ("mjx_race", "ppo", "sweeps", "benchmarks", "tests")
MAX_FUNCTION_LINES = (
    48  # "about 40", docstring included, as ruff format lays a call out (an argument a line where it does not fit)
)
OUTSIDE = ("../" + "shared", "SPEC" + ".md")  # notes beside the repository (split: not a hit here)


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


def _module(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_imports(path: pathlib.Path, modules: set[str]) -> set[str]:
    """The repository's modules a file imports, anywhere in it (`from pkg import sub`: pkg.sub)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            named = {f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module for a in node.names}
            found |= named & modules
    return found - {_module(path)}


def import_cycles() -> list[list[str]]:
    """Every cycle of imports among the packages' modules (function-level imports too), as the
    modules of each strongly connected component of the import graph."""
    files = {_module(f): f for layer in (*HIGHER, "sweeps") for f in (ROOT / layer).glob("*.py")}
    graph = {m: _module_imports(f, set(files)) for m, f in files.items()}
    reach = {m: set() for m in graph}
    for m in graph:  # transitive closure: the graph has tens of modules
        todo = list(graph[m])
        while todo:
            n = todo.pop()
            if n not in reach[m]:
                reach[m].add(n)
                todo += graph[n]
    cycles = {tuple(sorted({m} | {n for n in reach[m] if m in reach[n]})) for m in graph if m in reach[m]}
    return sorted(map(list, cycles))


def test_no_import_cycles():
    """A cycle makes an import's order matter, and a module drag in what it never uses."""
    assert import_cycles() == []


def test_the_cycle_finder_finds_a_cycle(tmp_path, monkeypatch):
    for name, imports in (("a", "from sweeps import b"), ("b", "import sweeps.a"), ("c", "from sweeps import a")):
        (tmp_path / "sweeps").mkdir(exist_ok=True)
        (tmp_path / "sweeps" / f"{name}.py").write_text(imports + "\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    assert import_cycles() == [["sweeps.a", "sweeps.b"]]


def _sources() -> list[pathlib.Path]:
    return [f for d in CODE for f in sorted((ROOT / d).glob("*.py"))] + [ROOT / "sweep.py"]


def test_no_function_is_long():
    long = [
        f"{f.relative_to(ROOT)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
        for f in _sources()
        for n in ast.walk(ast.parse(f.read_text()))
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long


def test_nothing_points_outside_the_repository():
    texts = _sources() + sorted(ROOT.glob("*.md")) + sorted(ROOT.glob("*.toml")) + [ROOT / ".ci" / "run"]
    hits = [f"{f.relative_to(ROOT)}: {word}" for f in texts for word in OUTSIDE if word in f.read_text()]
    assert not hits


def _top_level_bindings(tree: ast.Module) -> list[str]:
    """Names a module's top-level statements define (functions, classes, plain assignments), in
    order; imports, conditional and annotated-only bindings are left out."""
    names = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and getattr(node, "value", None) is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names += [t.id for t in targets if isinstance(t, ast.Name)]
    return names


def test_no_module_defines_a_name_twice():
    """A second top-level definition silently replaces the first (a note, a helper), for every use
    in the module, the earlier ones' too."""
    twice = {}
    for f in _sources():
        names = _top_level_bindings(ast.parse(f.read_text()))
        if repeated := sorted({n for n in names if names.count(n) > 1}):
            twice[str(f.relative_to(ROOT))] = repeated
    assert not twice
