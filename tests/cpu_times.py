"""pytest plugin: CPU seconds per test, for a machine too loaded for --durations' wall times.

    PYTHONPATH=tests python -m pytest -q -m "not slow" -p cpu_times

prints, after the run, each worker's total CPU seconds and the dearest tests: the CPU time of the
test's process (setup, call and teardown, so a module fixture counts in its first test) and of the
subprocesses it waited for. Works with and without xdist (the workers append rows to one file in
a folder the controller makes and removes).
"""

from __future__ import annotations

import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import pytest

_KEY = "FATJAX_CPU_TIMES_DIR"
_rows: list[tuple[str, float, float]] = []
_start = time.process_time()


def pytest_configure(config):
    if _KEY not in os.environ:  # the controller (or the only process): one folder for all
        os.environ[_KEY] = tempfile.mkdtemp(prefix="fatjax-cpu-times-")
        config._cpu_times_owner = True


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    cpu0 = time.process_time()
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    yield
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    kids = (kids1.ru_utime + kids1.ru_stime) - (kids0.ru_utime + kids0.ru_stime)
    _rows.append((item.nodeid, time.process_time() - cpu0, kids))


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    folder = Path(os.environ[_KEY])
    lines = [f"{worker}\t{nodeid}\t{cpu:.3f}\t{kids:.3f}" for nodeid, cpu, kids in _rows]
    lines.append(f"{worker}\t(process total, collection and imports included)\t{time.process_time() - _start:.3f}\t0")
    (folder / f"{worker}.tsv").write_text("\n".join(lines) + "\n")


def pytest_terminal_summary(terminalreporter, config):
    if not getattr(config, "_cpu_times_owner", False):
        return
    folder = Path(os.environ[_KEY])
    rows = []
    for path in sorted(folder.glob("*.tsv")):
        for line in path.read_text().splitlines():
            worker, nodeid, cpu, kids = line.split("\t")
            rows.append((worker, nodeid, float(cpu), float(kids)))
    shutil.rmtree(folder, ignore_errors=True)
    tr = terminalreporter
    tr.write_sep("=", "CPU seconds (tests/cpu_times.py)")
    for worker in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == worker]
        total = next((r[2] for r in mine if r[1].startswith("(process")), 0.0)
        kids = sum(r[3] for r in mine)
        tr.write_line(f"{worker}: {total:.1f} s in its process, {kids:.1f} s in the subprocesses it ran")
    procs = sum(r[2] for r in rows if r[1].startswith("(process")) + sum(r[3] for r in rows)
    tr.write_line(f"all: {procs:.1f} s of CPU (every process above and their subprocesses)")
    tests = sorted((r for r in rows if not r[1].startswith("(process")), key=lambda r: -(r[2] + r[3]))
    for worker, nodeid, cpu, kids in tests[:30]:
        tr.write_line(f"{cpu + kids:7.1f} s  ({kids:5.1f} in subprocesses)  {worker}  {nodeid}")
