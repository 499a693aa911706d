"""What a command prints before its work: no Warp notice, no false SIGILL alarm from XLA's cache,
and the one-line message of a missing OSMesa. Each runs in a fresh Python, as a user's would."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mjx_race import _startup

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 900  # a start imports JAX and MuJoCo (seconds); rendering compiles a world (minutes)

# Jits a gather, XLA:CPU's trigger of the tuning features, and prints the cache hits it got.
CACHED_GATHER = r"""
import os, sys
from mjx_race import xla_log
xla_log.drop_cache_false_alarms()
import jax, jax.numpy as jnp
hits = []
jax.monitoring.register_event_listener(
    lambda event, **_: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even tiny programs
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.jit(lambda x, i: x[i] * 2)(jnp.arange(8.0), jnp.array([1, 3])).block_until_ready()
os.write(2, sys.argv[1].encode() + b"\n")
print("cache hits", len(hits))
"""
# A real mismatch (a cache from a CPU without AVX-512), which must still print.
REAL_MISMATCH = (
    "E0000 00:00:00.000000 1 cpu_aot_loader.cc:220] Loading XLA:CPU AOT result. Target "
    "machine feature +avx512f is not  supported on the host machine. This could lead to "
    "execution errors such as SIGILL."
)


def run_python(args: list[str], **env) -> subprocess.CompletedProcess:
    """`python ARGS` from the repository root, with `env` over this environment (None unsets)."""
    environ = {**os.environ, **env}
    environ = {k: v for k, v in environ.items() if v is not None}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=environ, capture_output=True, text=True, timeout=TIMEOUT_S)


@pytest.mark.slow
def test_import_prints_no_warp_notice():
    result = run_python(["-c", "import mjx_race"])
    assert result.returncode == 0, result.stderr
    assert "Failed to import" not in result.stdout + result.stderr


def test_a_quiet_import_passes_on_all_else_it_prints(tmp_path, monkeypatch, capsys):
    other_failure = "Failed to import warp: CUDA driver version is insufficient"
    (tmp_path / "noisy_backend.py").write_text(
        "".join(f"print({line!r})\n" for line in sorted(_startup.WARP_ABSENT_LINES))
        + f"print({other_failure!r})\nprint('a different notice')\n"
    )
    (tmp_path / "broken_backend.py").write_text("print('before the error')\nraise ImportError('boom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))

    _startup._import_dropping_lines("noisy_backend", _startup.WARP_ABSENT_LINES)
    assert capsys.readouterr().out == f"{other_failure}\na different notice\n"
    with pytest.raises(ImportError, match="boom"):
        _startup._import_dropping_lines("broken_backend", _startup.WARP_ABSENT_LINES)
    assert capsys.readouterr().out == "before the error\n"


@pytest.mark.slow
def test_a_cached_program_loads_without_a_false_sigill_alarm(tmp_path):
    (tmp_path / "gather.py").write_text(CACHED_GATHER)
    cache = tmp_path / "xla"
    env = dict(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu", TF_CPP_MIN_LOG_LEVEL=None)
    first = run_python([str(tmp_path / "gather.py"), REAL_MISMATCH], **env)
    assert first.returncode == 0, first.stderr
    assert cache_hits(first) == 0 and any(cache.iterdir()), "nothing was cached"

    second = run_python([str(tmp_path / "gather.py"), REAL_MISMATCH], **env)
    assert second.returncode == 0, second.stderr
    assert cache_hits(second) > 0, "the rerun compiled afresh"
    assert [line for line in second.stderr.splitlines() if "SIGILL" in line] == [REAL_MISMATCH]


def cache_hits(result: subprocess.CompletedProcess) -> int:
    return int(result.stdout.split()[-1])  # CACHED_GATHER's last word


@pytest.mark.slow
def test_osmesa_without_its_library_fails_with_the_package_to_install(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    missing = _startup._osmesa_missing()
    out = tmp_path / "race.mp4"
    result = run_python(
        ["-m", "mjx_race.render", "--task", "MultiHopper", "--racers", "1", "--steps", "2", "--no-gif", "--out", str(out)],
        MUJOCO_GL="osmesa",
        PYOPENGL_PLATFORM=None,
    )  # this process's EGL set it
    if missing:
        last = (result.stdout + result.stderr).strip().splitlines()[-1]
        assert result.returncode != 0
        assert last.startswith("python -m mjx_race.render: MUJOCO_GL=osmesa, but the OSMesa library")
        assert "libosmesa6" in last and "Traceback" not in result.stderr
    else:  # OSMesa is here: it renders
        assert result.returncode == 0, result.stderr
        assert out.stat().st_size > 0
