"""Tests run in float64 (the physics checks need it), with one JAX compilation cache per run.

The cache: most of the suite's CPU time is XLA compiling, and some programs come back: in the
other xdist worker, in a later test that builds an equal closure, in command-line subprocesses (fresh
interpreters). It saves little (docs/testing.md), but it also keeps the suite off the user's cache
and so measures what a fresh clone costs. One folder per `pytest` run, created by the first process (the xdist controller, or
the only process under -p no:xdist) before JAX is imported, reached by the workers and by the
subprocesses through the environment they inherit, and removed when that process ends: every run
starts from an empty cache, and ~/.cache/fatjax (what the command lines use) is not touched.
FATJAX_TEST_JAX_CACHE=<folder> reuses a folder across runs (kept); FATJAX_TEST_JAX_CACHE=off runs
without one (docs/testing.md says what it was measured to save).
"""

import os
import shutil
import tempfile

_OWNED = None  # the folder this process made (and removes at the end), if it made one
if "FATJAX_TEST_JAX_CACHE" not in os.environ:
    _OWNED = tempfile.mkdtemp(prefix="fatjax-test-jax-cache-")
    os.environ["FATJAX_TEST_JAX_CACHE"] = _OWNED
_CACHE = os.environ["FATJAX_TEST_JAX_CACHE"]
if _CACHE.strip().lower() in ("", "0", "off", "none"):
    _CACHE = None
    os.environ["FATJAX_CACHE_DIR"] = "off"  # the command-line subprocesses too
else:
    # fatjax.util.cache.enable_persistent_cache, what every command line calls, reads this one.
    os.environ["FATJAX_CACHE_DIR"] = _CACHE

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
if _CACHE is not None:
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    # JAX caches only programs that took over 1 s to compile by default; here every one, since the
    # eager-vs-jit tests compile hundreds of sub-second single ops that the other worker needs too.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import pytest  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402

# The files that cost the most in the full run (docs/testing.md), dearest first. xdist's loadfile
# hands whole files to the two workers in collection order (with --no-loadscope-reorder, set in
# pyproject.toml; its default puts the files with the most tests first, which left few-test heavy
# files such as test_convergence.py for last, alone on one worker). Dearest first is the classic
# longest-job-first balance: the cheap files fill the gaps at the end. A stale list only costs
# balance, never a test.
HEAVY_FIRST = (
    "test_race.py", "test_exponential.py", "test_sweep.py", "test_reproduce.py", "test_registry.py",
    "test_rollout.py", "test_performance_guards.py", "test_hostile.py", "test_reference_crosscheck.py",
    "test_convergence.py", "test_tuning.py", "test_batch.py", "test_grid.py", "test_nlink.py",
    "test_peers.py", "test_identify.py", "test_gradients.py",
)


def pytest_collection_modifyitems(session, config, items):
    """Dearest files first (HEAVY_FIRST), the rest in their usual order; a file's tests stay together, in order."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable sort


def pytest_unconfigure(config):
    """The process that made the run's cache folder removes it (workers never made one)."""
    if _OWNED is not None:
        shutil.rmtree(_OWNED, ignore_errors=True)


@pytest.fixture
def short_cfg():
    """The paper's circle, truncated to 0.2 s (before the wall contact at 0.27-0.33 s)."""

    def make(**over):
        base = {"simulation.duration": 0.2, "simulation.save_every": 10}
        base.update(over)
        return load_config("configs/circle.toml", base)

    return make
