"""XLA:CPU code generation for the command lines and the test suite.

The command lines (fatjax.util.interrupt.run_entry) and tests/conftest.py ask XLA:CPU for its loop
emitters instead of its newer fusion emitters (`--xla_cpu_use_fusion_emitters=false`): on the
rollout's many small scalar fusions they compile in less CPU time and the vmapped batches run
faster (docs/performance.md, "XLA:CPU code generation", prints the measurement and its command).
Results differ from the fusion emitters' in the last bits only. A library import changes nothing:
call `use_cpu_defaults()` yourself, before your first JAX computation, to get the same code.

The user's own XLA_FLAGS win: if they name the option, nothing is added; FATJAX_XLA_DEFAULTS=off
adds nothing either.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

from fatjax.util.env import switched_off

OPTION = "xla_cpu_use_fusion_emitters"
FLAG = f"--{OPTION}=false"


def use_cpu_defaults(environ: MutableMapping[str, str] | None = None) -> bool:
    """Append FLAG to environ["XLA_FLAGS"] (default os.environ); True if it was added.

    XLA reads XLA_FLAGS once, when JAX creates its CPU backend (the first computation, not the
    import): call this before that; later it changes nothing in the running process (its
    subprocesses inherit it).
    """
    env = os.environ if environ is None else environ
    if switched_off("FATJAX_XLA_DEFAULTS", env):
        return False
    flags = env.get("XLA_FLAGS", "")
    if OPTION in flags:
        return False
    env["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True
