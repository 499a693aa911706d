"""XLA's persistent compilation cache for the sweeps' programs: a rerun loads what it compiled."""

from __future__ import annotations

import os

import jax

COMPILE_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "mjx_race", "xla")


def use_compile_cache() -> None:
    """The sweeps' persistent compilation cache, COMPILE_CACHE (JAX_COMPILATION_CACHE_DIR wins where set)."""
    # jax's Config defines its options as attributes at run time, which its type does not declare
    if not jax.config.jax_compilation_cache_dir:  # type: ignore[attr-defined]
        jax.config.update("jax_compilation_cache_dir", COMPILE_CACHE)
