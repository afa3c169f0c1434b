"""XLA:CPU code generation for the command lines and the test suite.

The command lines (fatjax.util.interrupt.run_entry) and tests/conftest.py ask XLA:CPU for its loop
emitters instead of its newer fusion emitters (`--xla_cpu_use_fusion_emitters=false`): on the
rollout's many small scalar fusions they compile in less CPU time and the vmapped batches run
faster (docs/performance.md, "XLA:CPU code generation", prints the measurement and its command).
Results differ from the fusion emitters' in the last bits only. A library import changes nothing:
call `use_cpu_defaults()` yourself, before your first JAX computation, to get the same code.

Whole-loop kernels (`whole_loops=True`, or FATJAX_XLA_WHOLE_LOOPS=on for any command): XLA:CPU's
thunk runtime runs a while loop's body as one task per kernel, about half a microsecond each
(a rollout step is 70 to 600 kernels), unless the body moves fewer than 1,024 bytes an iteration;
raising that threshold (`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000`)
compiles every loop body into one function. Small programs then run 2-3x faster (one rollout,
the tuner's 8-scenario value-and-gradient) and compile 1.5-3x longer (docs/performance.md,
"Whole-loop kernels", prints both and their commands). `fatjax-tune` takes them, every subcommand
but grad-cost: the race (its methods' clocks exclude compilation) and the training, whose gradient then
compiles with rolled stages (tuning.train.training_stages; with inline stages the shipped tuning job
took 61.8 s with them against 52.8 s without, with rolled stages 23.0-24.6 s against 33.7-35.5 s:
docs/performance.md, "Rolled stages"); the other commands do not unless the variable says so.

The user's own XLA_FLAGS win: if they name an option (for the loops, any
`xla_backend_extra_options`), it is not added; FATJAX_XLA_DEFAULTS=off adds nothing either (whole-loop
kernels included; a bad FATJAX_XLA_WHOLE_LOOPS is still refused).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping

from fatjax.util.env import is_off, is_on, switched_off

OPTION = "xla_cpu_use_fusion_emitters"
FLAG = f"--{OPTION}=false"


LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
LOOP_FLAG = f"--xla_backend_extra_options={LOOP_OPTION}=1000000000"
WHOLE_LOOPS_ENV = "FATJAX_XLA_WHOLE_LOOPS"


def whole_loops_wanted(default: bool, environ: Mapping[str, str] | None = None) -> bool:
    """The command's default for whole-loop kernels, unless FATJAX_XLA_WHOLE_LOOPS says on or off.

    Raises ValueError (naming the variable) for any other value."""
    env = os.environ if environ is None else environ
    value = env.get(WHOLE_LOOPS_ENV)
    if value is None:
        return default
    if is_off(value):
        return False
    if is_on(value):
        return True
    raise ValueError(f"{WHOLE_LOOPS_ENV}: expected on or off, got {value!r}")


def use_cpu_defaults(environ: MutableMapping[str, str] | None = None, whole_loops: bool = False) -> bool:
    """Append FLAG (and LOOP_FLAG when whole_loops) to environ["XLA_FLAGS"] (default os.environ);
    True if anything was added. whole_loops is the caller's default; FATJAX_XLA_WHOLE_LOOPS
    (on / off) overrides it (`whole_loops_wanted`).

    XLA reads XLA_FLAGS once, when JAX creates its CPU backend (the first computation, not the
    import): call this before that; later it changes nothing in the running process (its
    subprocesses inherit it).
    """
    env = os.environ if environ is None else environ
    loops = whole_loops_wanted(whole_loops, env)  # a bad FATJAX_XLA_WHOLE_LOOPS is refused whatever else is set
    if switched_off("FATJAX_XLA_DEFAULTS", env):  # nothing added, whole-loop kernels included
        return False
    added = []
    flags = env.get("XLA_FLAGS", "")
    if OPTION not in flags:
        added.append(FLAG)
    if loops and "xla_backend_extra_options" not in flags:
        added.append(LOOP_FLAG)
    if not added:
        return False
    env["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    return True


def other_loop_flags(flags: str) -> str | None:
    """XLA_FLAGS with the whole-loop setting switched to the other one (LOOP_FLAG removed or added),
    or None where the flags hold the user's own `xla_backend_extra_options` (not ours to change)."""
    tokens = flags.split()
    if LOOP_FLAG in tokens:
        return " ".join(t for t in tokens if t != LOOP_FLAG)
    if "xla_backend_extra_options" in flags:
        return None
    return " ".join([*tokens, LOOP_FLAG])


def whole_loops_active(environ: Mapping[str, str] | None = None) -> bool:
    """Whether this process's XLA_FLAGS compile every loop body into one function: LOOP_FLAG, or the
    user's own LOOP_OPTION at 10^7 bytes or more (what takes every loop of the tuning programs,
    docs/performance.md). What a command reads to choose what suits that code generation (the
    training's stage layout, tuning.train.training_stages)."""
    flags = (os.environ if environ is None else environ).get("XLA_FLAGS", "")
    for token in flags.replace(",", " ").split():  # LOOP_FLAG is such a token, at 10^9
        key, _, value = token.rpartition("=")
        if key.endswith(LOOP_OPTION):
            try:
                return int(value) >= 10**7
            except ValueError:
                return False
    return False


def codegen_summary(environ: Mapping[str, str] | None = None) -> str:
    """One line saying which of the two XLA:CPU settings above this process's XLA_FLAGS hold."""
    flags = (os.environ if environ is None else environ).get("XLA_FLAGS", "")
    emitters = "loop emitters" if FLAG in flags else "XLA's default emitters"
    if LOOP_FLAG in flags:
        loops = "whole-loop kernels"
    elif LOOP_OPTION in flags:
        loops = f"the user's own {LOOP_OPTION}"
    else:
        loops = "a task per kernel in loops (whole-loop kernels off)"
    return f"XLA:CPU {emitters}, {loops}"
