"""`python -m sweep [COMMAND] ...` (sweeps/cli.py): every command listed and with a complete --help,
the command lines before there were commands (a bare grid name, `--plan`) still `run`, and a bad
command, grid or evaluation an error naming the allowed ones. Nothing here trains."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from sweeps import cli
from sweeps.grids import GRIDS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 300  # a start imports JAX and MuJoCo (seconds, more on a busy machine)
REQUIRED = {"run", "plan", "report", "reproduce", "eval", "render", "export", "tensorboard"}
SHOWS = {  # an argument each command's --help must show (a new command must add its own)
    "run": "--only",
    "plan": "--reuse",
    "report": "--no-video",
    "reproduce": "--missing",
    "eval": "racers",
    "render": "--seed-index",
    "export": "--onnx",
    "tensorboard": "--logdir",
    "tuning": "ROOT",
    "compact": "results",
}
ARGUMENT_LINE = re.compile(r"^  (\S+(?:,? \S+)*)(?: {2,}\S.*)?$")  # "  --out OUT   results root; ..."


def help_of(argv: list[str], capsys) -> str:
    """What `python -m sweep ARGV` prints (ARGV ends in --help), after checking it exits 0."""
    with pytest.raises(SystemExit) as done:
        cli.main(argv)
    assert done.value.code in (0, None), argv
    return capsys.readouterr().out


def undocumented(text: str) -> list[str]:
    """The arguments of an argparse --help text that have no help of their own: an argument line
    (two spaces in) with nothing beside it and no deeper-indented line under it."""
    lines = text.splitlines()
    sections = False  # argparse lists arguments after the first "options:"-like heading
    missing = []
    for i, line in enumerate(lines):
        sections = sections or (bool(re.match(r"^\S.*:$", line)) and not line.startswith("usage:"))
        match = ARGUMENT_LINE.match(line) if sections else None
        if match and line.strip() == match.group(1):  # nothing beside it: its help must follow
            following = lines[i + 1] if i + 1 < len(lines) else ""
            if not following.startswith("   "):
                missing.append(match.group(1))
    return missing


def test_every_command_is_listed_and_no_grid_shadows_one(capsys):
    assert REQUIRED <= set(cli.COMMANDS)
    assert not set(cli.COMMANDS) & set(GRIDS)  # `python -m sweep NAME` must mean one thing
    assert set(cli.COMMANDS) == set(cli.OWN_COMMANDS) | {path[0] for path in cli.FORWARDS}  # each one runs
    assert set(cli.EVALUATIONS) == {path[1] for path in cli.FORWARDS if path[0] == "eval"}
    text = help_of(["--help"], capsys)
    for name, summary in cli.COMMANDS.items():
        assert re.search(rf"^    {name}\b", text, re.MULTILINE), name
        assert summary.split()[0] in text
    assert "a grid name or nothing means run" in text and "`python -m sweep table --budget cpu` is" in text


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_has_a_complete_help(command, capsys):
    assert set(SHOWS) == set(cli.COMMANDS)  # a new command says here what its help must show
    text = help_of([command, "--help"], capsys)
    assert text.startswith(f"usage: python -m sweep {command} "), text[:200]
    assert SHOWS[command] in text
    assert undocumented(text) == []


@pytest.mark.parametrize("kind", sorted(cli.EVALUATIONS))
def test_every_evaluation_has_a_complete_help(kind, capsys):
    assert ("eval", kind) in cli.FORWARDS
    text = help_of(["eval", kind, "--help"], capsys)
    assert text.startswith(f"usage: python -m sweep eval {kind} ") and "cells" in text
    assert undocumented(text) == []


def test_the_help_check_finds_an_argument_without_help():
    text = "usage: x\n\noptions:\n  -h, --help  show this\n  --steps STEPS\n  --out OUT   where\n  --a A\n      its help\n"
    assert undocumented(text) == ["--steps STEPS"]


def test_a_bare_grid_name_or_option_or_nothing_is_run():
    assert cli._command_line([]) == ["run"]
    assert cli._command_line(["--plan"]) == ["run", "--plan"]
    for grid in GRIDS:
        assert cli._command_line([grid, "--only", "X*"]) == ["run", grid, "--only", "X*"]
    assert cli._command_line(["plan", "smoke"]) == ["plan", "smoke"]
    args = cli._command_parser().parse_args(cli._command_line(["mechanism", "--only", "X*"]))
    assert (args.command, args.grid, args.only) == ("run", "mechanism", "X*")
    assert cli._command_parser().parse_args(cli._command_line([])).grid == "quick"


def test_plan_and_report_are_the_run_flags(tmp_path, capsys):
    by_command = cli.main(["plan", "smoke", "--out", str(tmp_path)])["plan"]
    assert cli.main(["smoke", "--plan", "--out", str(tmp_path)])["plan"] == by_command
    assert cli.main(["run", "smoke", "--plan", "--out", str(tmp_path)])["plan"] == by_command
    assert by_command.startswith("grid smoke: 0 of 2 cells done")
    for argv in (["report", "smoke"], ["smoke", "--report-only"]):  # nothing finished: nothing to report
        with pytest.raises(SystemExit, match="--report-only: no finished cell of grid 'smoke'"):
            cli.main([*argv, "--out", str(tmp_path)])
    assert not (tmp_path / "smoke").exists()  # neither wrote anything


def test_a_bad_command_grid_or_evaluation_names_the_allowed_ones(tmp_path, capsys):
    with pytest.raises(SystemExit) as bad:
        cli.main(["reprodcue", "results/table/X"])
    message = str(bad.value)
    assert "'reprodcue'" in message and all(name in message for name in [*cli.COMMANDS, *GRIDS])
    with pytest.raises(SystemExit, match=r"unknown grid 'nope'; known grids: \['ablation'"):
        cli.main(["plan", "nope", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as bad:
        cli.main(["eval", "gymnasium", "CELL"])
    assert bad.value.code == 2
    assert "invalid choice: 'gymnasium' (choose from 'gym', 'race', 'racers')" in capsys.readouterr().err


def run_sweep(*args: str) -> subprocess.CompletedProcess:
    """`python -m sweep ARGS` in a fresh Python from the repository root, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "sweep", *args], cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)


@pytest.mark.slow
def test_python_m_sweep_lists_its_commands_and_plans_a_grid(tmp_path):
    listed = run_sweep("--help")
    assert listed.returncode == 0, listed.stderr
    assert all(re.search(rf"^    {name}\b", listed.stdout, re.MULTILINE) for name in cli.COMMANDS)
    planned = run_sweep("plan", "smoke", "--out", str(tmp_path))
    assert planned.returncode == 0, planned.stderr
    assert planned.stdout.startswith("grid smoke: 0 of 2 cells done")
    assert "| MultiHopper__2A-Sh-Decent " in planned.stdout and "| to do " in planned.stdout
