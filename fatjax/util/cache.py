"""JAX's persistent compilation cache for the command line: a second run of the same command
finds its compiled programs on disk instead of compiling them again.

The folder is $FATJAX_CACHE_DIR, or ~/.cache/fatjax/jax; FATJAX_CACHE_DIR=off turns the cache
off. Only the command-line entry points switch it on (a library import changes no global
JAX setting); programs that compile in under 0.5 s are not cached.
"""

from __future__ import annotations

import os
from pathlib import Path

from fatjax.util.env import is_off


def cache_dir() -> Path | None:
    """The cache folder, or None when FATJAX_CACHE_DIR is an off word (fatjax.util.env.is_off: off, 0, empty, ...)."""
    value = os.environ.get("FATJAX_CACHE_DIR")
    if value is None:
        return Path.home() / ".cache" / "fatjax" / "jax"
    return None if is_off(value) else Path(value)


def enable_persistent_cache() -> Path | None:
    """Point JAX's compilation cache at cache_dir(); returns the folder (None: off or unusable)."""
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache rather than fail
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
