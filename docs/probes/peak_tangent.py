"""Probe: forward-mode tangent of peak_voltage through the straightforward rollout, compiled and op
by op (an open question, docs/testing.md):

    python docs/probes/peak_tangent.py
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python docs/probes/peak_tangent.py

Two steps of configs/tune_proposed.toml cut to tests/cases.py's TUNE_SHORT, the tangent along
log Kp (Kp = exp(b), as the tuner parametrises it) and along Kp b (b = 1): the same number,
480 V, by the chain rule. Prints each compiled whole (jax.jit), op by op (jax.disable_jit()),
and through the public fatjax.rollout (its derivatives come from the same straightforward
formulation).
"""

import sys

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, "tests")

from cases import short_tune  # noqa: E402

from fatjax import build, rollout  # noqa: E402
from fatjax.sim.reference import rollout_straightforward  # noqa: E402


def main() -> None:
    params, static = build(short_tune(), save_every=0)
    two_steps = static.truncated(2)
    gains = params.controller.gains

    def peak(kp, fn):
        p = params._replace(controller=params.controller._replace(gains=gains._replace(Kp=kp)))
        return fn(p, two_steps).metrics.peak_voltage

    log_kp, ones = jnp.log(gains.Kp), jnp.ones_like(gains.Kp)
    for fn_name, fn in (("straightforward", rollout_straightforward), ("fatjax.rollout", rollout)):
        for how, (f, x) in {"log Kp": (lambda b, fn=fn: peak(jnp.exp(b), fn), log_kp),
                            "Kp b": (lambda b, fn=fn: peak(gains.Kp * b, fn), ones)}.items():
            compiled = float(jax.jit(lambda b, f=f: jax.jvp(f, (b,), (ones,))[1])(x))
            with jax.disable_jit():
                eager = float(jax.jvp(f, (x,), (ones,))[1])
            print(f"{fn_name:16s} along {how:6s}: compiled {compiled:.17g}, op by op {eager:.17g}")


if __name__ == "__main__":
    main()
