"""The calling thread's floating-point environment, set through C's <fenv.h> (libm via ctypes).

XLA runs a program, its callbacks included, with denormals flushed to zero (FTZ and DAZ on x86;
seen in a callback), which MuJoCo and Gymnasium do not, so the `c` backend's host side
(`mjx_race.c_host`) steps MuJoCo under the default environment. Kept in its own module because it
is C-library plumbing (glibc's FE_DFL_ENV, the size of fenv_t), not physics; the FFI handlers do
the same in C (`mjx_race/ffi_step.cc`).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util

_LIBM = ctypes.CDLL(ctypes.util.find_library("m"))
_FENV_BYTES = 64  # >= sizeof(fenv_t): 32 on x86-64, 8 on aarch64
_FE_DFL_ENV = ctypes.c_void_p(-1)  # glibc's FE_DFL_ENV


@contextlib.contextmanager
def default_float_mode():
    """Within the block, this thread computes under the default floating-point environment. XLA
    runs a program, its callbacks included, with denormals flushed to zero (FTZ and DAZ on x86;
    seen in a callback), which MuJoCo and Gymnasium do not; threads started within the block (a
    Batch's, the exact loop's) keep the default for their lives. The FFI handlers do the same."""
    saved = ctypes.create_string_buffer(_FENV_BYTES)
    _LIBM.fegetenv(saved)
    _LIBM.fesetenv(_FE_DFL_ENV)
    try:
        yield
    finally:
        _LIBM.fesetenv(saved)
