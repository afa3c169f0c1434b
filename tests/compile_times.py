"""pytest plugin: how much of each test is JAX tracing, lowering and XLA compilation.

    PYTHONPATH=tests python -m pytest -q -p compile_times [-m "not slow"]

Listens to JAX's own duration events (jax.monitoring: /jax/core/compile/jaxpr_trace_duration,
jaxpr_to_mlir_module_duration, backend_compile_duration) and prints, after the run, the totals
of every worker and the tests that spend most in them, beside each test's CPU seconds. The
durations are wall seconds of the compiling thread, so on a loaded machine they can exceed the
CPU time. Works with and without xdist (as tests/cpu_times.py: the workers write one file each
to a folder the controller makes and removes).
"""

from __future__ import annotations

import collections
import os
import shutil
import tempfile
import time
from pathlib import Path

import jax.monitoring
import pytest

_KEY = "FATJAX_COMPILE_TIMES_DIR"
_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/compilation_cache/compile_time_saved_sec": "saved",  # a persistent-cache hit, where one is on
}
_acc: collections.Counter = collections.Counter()
_rows: list[tuple[str, float, float, float, float, int, float]] = []


def _listener(event: str, duration: float, **_: object) -> None:
    name = _EVENTS.get(event)
    if name is not None:
        _acc[name] += duration
        if name == "compile":
            _acc["programs"] += 1


jax.monitoring.register_event_duration_secs_listener(_listener)


def pytest_configure(config):
    if _KEY not in os.environ:
        os.environ[_KEY] = tempfile.mkdtemp(prefix="fatjax-compile-times-")
        config._compile_times_owner = True


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before, cpu0 = collections.Counter(_acc), time.process_time()
    yield
    d = _acc - before
    _rows.append((item.nodeid, time.process_time() - cpu0, d["trace"], d["lower"], d["compile"], int(d["programs"]), d["saved"]))


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    lines = ["\t".join([worker, nodeid, *(f"{x:.3f}" for x in vals[:4]), str(vals[4]), f"{vals[5]:.3f}"]) for nodeid, *vals in _rows]
    (Path(os.environ[_KEY]) / f"{worker}.tsv").write_text("\n".join(lines) + "\n")


def pytest_terminal_summary(terminalreporter, config):
    if not getattr(config, "_compile_times_owner", False):
        return
    folder = Path(os.environ[_KEY])
    rows = []
    for path in sorted(folder.glob("*.tsv")):
        for line in path.read_text().splitlines():
            if line:
                worker, nodeid, cpu, trace, lower, comp, programs, saved = line.split("\t")
                rows.append((worker, nodeid, float(cpu), float(trace), float(lower), float(comp), int(programs), float(saved)))
    shutil.rmtree(folder, ignore_errors=True)
    w = terminalreporter
    w.section("JAX tracing, lowering and XLA compilation (tests/compile_times.py)")
    cpu, trace, lower, comp = (sum(r[i] for r in rows) for i in (2, 3, 4, 5))
    w.line(f"all tests: {cpu:.1f} s of CPU in the test processes; trace {trace:.1f} s, lower {lower:.1f} s, "
           f"XLA compile {comp:.1f} s ({sum(r[6] for r in rows)} programs); "
           f"compile time saved by persistent-cache hits {sum(r[7] for r in rows):.1f} s")
    rows.sort(key=lambda r: r[3] + r[4] + r[5], reverse=True)
    w.line("  cpu s  trace  lower compile programs")
    for worker, nodeid, c, t, lo, co, n, _ in rows[:30]:
        w.line(f"{c:7.1f} {t:6.1f} {lo:6.1f} {co:7.1f} {n:8d}  {worker}  {nodeid}")
