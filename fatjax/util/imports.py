"""Imports that two threads may start at once, one at a time.

fatjax-tune's setup imports its plotting (fatjax.studies.plots, matplotlib) in the main thread
while a second thread builds the method, and pycma's `import cma` imports matplotlib.pyplot too.
Python's per-module import locks do not make that safe: a job of `method = "cmaes"` once died in
`matplotlib.use("Agg")` with "partially initialized module 'matplotlib.pyplot' has no attribute
'switch_backend' (most likely due to a circular import)", the main thread handed the other
thread's half-imported pyplot. Both imports go through `import_serially`, so neither starts
while the other runs.
"""

from __future__ import annotations

import importlib
import threading
from types import ModuleType

_LOCK = threading.RLock()  # re-entrant: an import under the lock may import another through it


def import_serially(name: str) -> ModuleType:
    """importlib.import_module(name), under one process-wide lock (a module already imported
    returns at once, after the lock).

    Call it at call time, never from a module's top level: Python detects deadlocks between its
    own module locks, not with this one, so a thread that took it while importing a module could
    wait forever for a thread importing that same module."""
    with _LOCK:
        return importlib.import_module(name)
