"""The `c` backend's physics calls as XLA FFI handlers (`ffi_step.cc`) straight into MuJoCo's C
batch API, which the mujoco wheel ships (`mujoco/include/mujoco/mjbatch.h`): no Python runs per
step, where `jax.pure_callback` costs ~0.9 ms a call (docs/physics.md).

The handlers are built once per machine, at first use, with the C++ compiler ($CXX, else g++,
c++ or clang++; ~10 s) against jaxlib's FFI headers and the wheel's libmujoco, into the cache
folder ($MJX_RACE_CACHE, else $XDG_CACHE_HOME/mjx_race, else ~/.cache/mjx_race) under a name
that hashes the source, the build command, the machine, the compiler's version and the mujoco
and jax versions: any change builds anew. Where no compiler is found or the build fails,
`library()` warns once and the backend steps through `jax.pure_callback` instead, with the same
results bit for bit. $MJX_RACE_C_CALL (`auto`, `ffi`, `callback`) chooses: `ffi` fails rather than
fall back, `callback` never builds. The handlers run on CPU devices only: where JAX's default
backend is an accelerator, `auto` is `callback`.
"""

from __future__ import annotations

import collections
import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import jax
import jaxlib
import mujoco
import numpy as np

SOURCE = Path(__file__).with_name("ffi_step.cc")
CALLS = ("auto", "ffi", "callback")
CALL_ENV = "MJX_RACE_C_CALL"
STEP_TARGET, EXACT_STEP_TARGET, FORWARD_TARGET = "mjx_race_step", "mjx_race_step_exact", "mjx_race_forward"
# no host-specific flags (-march=native), and no fused multiply-adds: the handlers compute the
# same bits on every x86-64 host (sweeps/machine.py)
FLAGS = ("-O2", "-shared", "-fPIC", "-std=c++17", "-ffp-contract=off")
BUILD_TIMEOUT_S = 600
_ERROR_LINES = 20  # of the compiler's output, in the warning

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_failure: str | None = None  # why the build or load failed (then never retried in this process)
_threads = 0  # MuJoCo threads of every call (0: each call's own), applied when the library loads
_users: collections.Counter = collections.Counter()  # live CPhysics objects per model key
# reentrant: `unregister` runs from a finalizer, which garbage collection may call anywhere,
# even in this thread while it holds the lock
_users_lock = threading.RLock()


def resolve_call(call: str | None = None) -> str:
    """`ffi` or `callback`: how the `c` backend calls MuJoCo, from `call` (default $MJX_RACE_C_CALL,
    else `auto`: the FFI handlers where they build and JAX's default backend is the CPU)."""
    call = call or os.environ.get(CALL_ENV) or "auto"
    if call not in CALLS:
        raise ValueError(f"unknown c-backend call {call!r} (argument or ${CALL_ENV}); allowed: {list(CALLS)}")
    if call == "callback":
        return call
    on_cpu = jax.default_backend() == "cpu"
    if on_cpu and library() is not None:
        return "ffi"
    if call == "ffi":
        why = _failure if on_cpu else f"they run on CPU devices, and JAX's default is {jax.default_backend()!r}"
        raise RuntimeError(f"{CALL_ENV}=ffi, but the FFI handlers cannot be used: {why}")
    return "callback"


def library() -> ctypes.CDLL | None:
    """The loaded handlers (built first if this machine has none yet, and registered with XLA), or
    None, with a warning the first time, where they cannot be built or loaded."""
    global _library, _failure
    with _lock:
        if _library is None and _failure is None:
            try:
                _library = _load_or_rebuild()
                _library.mjx_race_set_threads(_threads)  # a `threads` block opened while it loaded
            except (OSError, RuntimeError, subprocess.SubprocessError) as err:
                _failure = str(err)
                warnings.warn(
                    f"mjx_race: the c backend's FFI handlers could not be built ({_failure}); "
                    "it steps through jax.pure_callback instead (the same results, slower)",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return _library


def _load_or_rebuild() -> ctypes.CDLL:
    """The cached library, loaded; built anew once where the cached file does not load (the new
    one replaces it atomically: a process that loaded the old one keeps its mapping)."""
    cxx = compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set $CXX)")
    target = _target(cxx)
    try:
        return _load(_built(target, cxx))
    except OSError:
        return _load(_built(target, cxx, force=True))


def compiler() -> list[str] | None:
    """The C++ compiler command the build uses: $CXX (which may carry arguments, as `ccache g++`),
    else the first of g++, c++ and clang++ found."""
    if os.environ.get("CXX"):
        return shlex.split(os.environ["CXX"])
    found = next(filter(None, map(shutil.which, ("g++", "c++", "clang++"))), None)
    return [found] if found else None


def cache_dir() -> Path:
    if os.environ.get("MJX_RACE_CACHE"):
        return Path(os.environ["MJX_RACE_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mjx_race"


def _wheel() -> Path:
    return Path(mujoco.__file__).parent


def _command(cxx: list[str], output: str) -> list[str]:
    libmujoco = sorted(_wheel().glob("libmujoco.so*"))
    if not libmujoco:
        raise RuntimeError(f"no libmujoco.so* in {_wheel()}")
    return [
        *cxx,
        *FLAGS,
        f"-I{jax.ffi.include_dir()}",
        f"-I{_wheel() / 'include'}",
        str(SOURCE),
        f"-L{_wheel()}",
        f"-l:{libmujoco[-1].name}",
        f"-Wl,-rpath,{_wheel()}",
        "-o",
        output,
    ]


def _target(cxx: list[str]) -> Path:
    """Where this source, build (by the compiler command cxx) and machine's library lives in the
    cache."""
    try:
        version = subprocess.run([*cxx, "--version"], capture_output=True, text=True, timeout=60).stdout
    except OSError as err:
        raise RuntimeError(f"the C++ compiler {shlex.join(cxx)} does not run: {err}") from err
    key = "\n".join(
        [
            SOURCE.read_text(),
            shlex.join(_command(cxx, "")),
            platform.machine(),
            version,
            mujoco.__version__,
            jax.__version__,
            jaxlib.__version__,
        ]
    )
    return cache_dir() / f"ffi-{hashlib.sha256(key.encode()).hexdigest()[:16]}" / "libmjx_race_ffi.so"


def _built(target: Path, cxx: list[str], force: bool = False) -> Path:
    """target, compiled by cxx first where it is not there (or `force`): into a file of its own, renamed
    into place (parallel builds, as pytest's workers may start, each publish a whole library)."""
    if target.exists() and not force:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, partial = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    os.close(handle)
    try:
        command = _command(cxx, partial)
        done = subprocess.run(command, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
        if done.returncode != 0:
            tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-_ERROR_LINES:])
            raise RuntimeError(f"{shlex.join(command[:1])} ... failed ({done.returncode}): {tail}")
        os.replace(partial, target)
    finally:
        Path(partial).unlink(missing_ok=True)
    return target


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.mjx_race_calls.restype = lib.mjx_race_batches.restype = ctypes.c_int64
    lib.mjx_race_calls.argtypes = lib.mjx_race_set_threads.argtypes = [ctypes.c_int]
    lib.mjx_race_batches.argtypes = lib.mjx_race_release.argtypes = [ctypes.c_int64]
    lib.mjx_race_register.argtypes = [ctypes.c_int64, ctypes.c_void_p]
    for target, handler in (
        (STEP_TARGET, lib.MjxRaceStep),
        (EXACT_STEP_TARGET, lib.MjxRaceStepExact),
        (FORWARD_TARGET, lib.MjxRaceForward),
    ):
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(handler), platform="cpu")
    return lib


def model_key(model: mujoco.MjModel) -> int:
    """The int64 that names a model in the handlers' calls: a hash of its contents, so that a
    program that XLA's persistent cache keeps names the same model in another process."""
    contents = np.empty(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, contents)
    return int.from_bytes(hashlib.sha256(contents.tobytes()).digest()[:8], "little") >> 1


def register(model: mujoco.MjModel) -> int:
    """model's key, after making it name a copy of model for the handlers; `unregister` it when
    its user is gone."""
    key, lib = model_key(model), library()
    if lib is None:  # `resolve_call` picks `ffi` only where the handlers loaded
        raise RuntimeError(f"mjx_race: the c backend's FFI handlers are not loaded ({_failure}); call='ffi' needs them")
    with _users_lock:
        lib.mjx_race_register(key, model._address)
        _users[key] += 1
    return key


def unregister(key: int) -> None:
    """One user of the key is gone; with the last, the handlers free its MuJoCo batches."""
    with _users_lock:
        if _users.get(key, 0) > 1:
            _users[key] -= 1
            return
        _users.pop(key, None)
        if _library is not None:
            _library.mjx_race_release(key)


def set_threads(n: int) -> None:
    """MuJoCo threads of every FFI call from now on (0: each call's own; `c_host.threads`)."""
    global _threads
    with _lock:  # not between library()'s load and its applying _threads
        _threads = n
        if _library is not None:
            _library.mjx_race_set_threads(n)


def calls(nthread: int) -> int:
    """FFI calls so far in this process that ran on nthread MuJoCo threads."""
    return _library.mjx_race_calls(nthread) if _library is not None else 0


def batches(key: int) -> int:
    """Free MuJoCo batches that the handlers keep for a model key."""
    return _library.mjx_race_batches(key) if _library is not None else 0
