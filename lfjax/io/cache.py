"""The command lines' persistent compilation cache.

A rerun of a program already compiled on this machine loads XLA's executable from
disk instead of compiling it again: on 2 cores a short Breakout run's compile is
about 11 s of its 22.5 (``python -m lfjax.train env=breakout total_steps=6992``,
2026-12-17: 11.3 s on the rerun).
The numbers are the same: it is the same executable.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "LFJAX_COMPILE_CACHE"  # a directory, or off
OFF = ("", "0", "off", "false", "none")


def default_dir(environ=os.environ) -> Path:
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lfjax" / "xla"


def enable_compile_cache(environ=os.environ) -> str | None:
    """Point jax's persistent cache at ``$LFJAX_COMPILE_CACHE`` (unset: :func:`default_dir`;
    ``off``: none) before the first compile; returns the directory, or None. A cache
    directory already given to jax (``JAX_COMPILATION_CACHE_DIR``) stands."""
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    where = environ.get(ENV)
    if where is not None and where.strip().lower() in OFF:
        return None
    path = str(Path(where) if where else default_dir(environ))
    jax.config.update("jax_compilation_cache_dir", path)
    return path
