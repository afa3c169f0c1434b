"""Tests run in float64 (the physics checks need it); the command lines they start share one
compilation cache per run.

Every command line (fatjax.util.cache.enable_persistent_cache) caches its compiled programs in
$FATJAX_CACHE_DIR, by default ~/.cache/fatjax: the subprocess tests ran warm on a machine that had
run the commands, and filled the user's cache. Here one folder per `pytest` run, made by the first
process (the xdist controller, or the only process under -p no:xdist), reached by the workers and
their subprocesses through the environment they inherit, removed when that process ends: every run
starts empty, as on a fresh clone. FATJAX_TEST_JAX_CACHE=<folder> keeps and reuses a folder;
FATJAX_TEST_JAX_CACHE=off runs the commands without a cache. The test processes themselves do not
switch JAX's persistent cache on: measured, it saved nothing (docs/testing.md), their compiles
being nearly all distinct programs.
"""

import os
import shutil
import tempfile

from fatjax.util.env import is_off

_OWNED = None  # the folder this process made (and removes at the end), if it made one
if "FATJAX_TEST_JAX_CACHE" not in os.environ:
    _OWNED = tempfile.mkdtemp(prefix="fatjax-test-jax-cache-")
    os.environ["FATJAX_TEST_JAX_CACHE"] = _OWNED
_CACHE = os.environ["FATJAX_TEST_JAX_CACHE"]
# The command lines' setting (fatjax.util.cache reads "off" as no cache).
os.environ["FATJAX_CACHE_DIR"] = "off" if is_off(_CACHE) else _CACHE

# The command lines' XLA:CPU code generation (fatjax.util.xla), so that the suite checks the code
# they run and the in-process main(argv) calls match their subprocesses; before JAX's first computation.
from fatjax.util.xla import use_cpu_defaults  # noqa: E402

use_cpu_defaults()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# FATJAX_TEST_PROCESS_CACHE=1: the run's cache in the test processes too, to measure what it saves
# (tests/compile_times.py prints the compile time its hits saved: 10.2 s in a full run, docs/testing.md).
if not is_off(os.environ.get("FATJAX_TEST_PROCESS_CACHE", "off")):
    from fatjax.util.cache import enable_persistent_cache  # noqa: E402

    enable_persistent_cache()

import pytest  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402

# The files that cost the most in the full run (docs/testing.md), dearest first. xdist's loadfile
# hands whole files to the two workers in collection order (with --no-loadscope-reorder, set in
# pyproject.toml; its default puts the files with the most tests first, which left few-test heavy
# files such as test_convergence.py for last, alone on one worker). Dearest first is the classic
# longest-job-first balance: the cheap files fill the gaps at the end. A stale list only costs
# balance, never a test.
HEAVY_FIRST = (  # CPU seconds per file in a full run (tests/cpu_times.py), 2026-12-17
    "test_exponential.py", "test_race.py", "test_sweep.py", "test_grid.py", "test_tuning.py",
    "test_nlink.py", "test_batch.py", "test_reproduce.py", "test_registry.py", "test_hostile.py", "test_rollout.py",
    "test_unchanged.py", "test_identify.py", "test_convergence.py", "test_performance_guards.py",
    "test_peers.py", "test_gradients.py", "test_standard.py", "test_reference_crosscheck.py",
    "test_simulate.py",
)


def pytest_addoption(parser):
    parser.addoption("--exhaustive", action="store_true", help="also run the tests marked exhaustive (docs/testing.md)")


def pytest_collection_modifyitems(session, config, items):
    """Dearest files first (HEAVY_FIRST), the rest in their usual order; a file's tests stay together, in order.

    Tests marked `exhaustive` repeat, on a second integrator, controller or method, a property that
    the full run checks elsewhere; they keep the full run inside its 10 minutes and run with
    --exhaustive (or FATJAX_EXHAUSTIVE=1), reported as skipped otherwise, never silently dropped."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable sort
    if config.getoption("--exhaustive") or not is_off(os.environ.get("FATJAX_EXHAUSTIVE", "")):
        return
    skip = pytest.mark.skip(reason="exhaustive: run with --exhaustive (docs/testing.md)")
    for item in items:
        if "exhaustive" in item.keywords:
            item.add_marker(skip)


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
