"""Probe: does a call of one compiled program slow the next call of another? The bench's case (the paper's
circle with the 4 kg payload, proposed controller), one rollout by fatjax's fast formulation (f), its
straightforward one (s) and diffrax Tsit5 rtol 1e-4 (d), each compiled first, then ROUNDS rounds of:

    f f f | d f | s f | f d | d d d | sleep 50 ms, f

    FATJAX_CACHE_DIR=off python docs/probes/call_order.py [ROUNDS]

Prints the median and the fastest wall ms of each kind of call ("f after d": a call of f right after one
of d; "f after f": the second and third of three calls in a row). If a program's time depended on what
ran before it (caches, the thread pool's state), `fatjax bench`'s ratios of programs called in turn
(fatjax.util.timing.alternated) would carry that; equal rows say they do not.
"""

import statistics
import sys
import time

import jax

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation
jax.config.update("jax_enable_x64", True)

from fatjax.sim.rollout import rollout, rollout_reference  # noqa: E402
from fatjax.studies.bench import _problem  # noqa: E402
from fatjax.studies.peers import diffrax_solve  # noqa: E402
from fatjax.util.timing import once  # noqa: E402


def main(rounds: int) -> None:
    params, static = _problem()
    progs = {"f": jax.jit(lambda p: rollout(p, static).metrics),
             "s": jax.jit(lambda p: rollout_reference(p, static).metrics),
             "d": jax.jit(lambda p: diffrax_solve(p, static, 1e-4, 1e-7, "tsit5"))}
    for fn in progs.values():
        once(lambda fn=fn: fn(params))  # compile

    def t(name: str) -> float:
        return 1e3 * once(lambda: progs[name](params))[0]

    rows: dict[str, list[float]] = {}
    for _ in range(rounds):
        rows.setdefault("f after f", []).extend([t("f") for _ in range(3)][1:])
        t("d")
        rows.setdefault("f after d", []).append(t("f"))
        t("s")
        rows.setdefault("f after s", []).append(t("f"))
        t("f")
        rows.setdefault("d after f", []).append(t("d"))
        rows.setdefault("d after d", []).extend([t("d") for _ in range(3)][1:])
        time.sleep(0.05)
        rows.setdefault("f after a 50 ms sleep", []).append(t("f"))
    for name, xs in rows.items():
        print(f"{name:<24} median {statistics.median(xs):7.1f} ms   fastest {min(xs):7.1f} ms   ({len(xs)} calls)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
