"""Probe: when a tuning job's setup (tuning.train.setup, what `fatjax-tune CONFIG` runs first) traces and
compiles what, in which thread:

    FATJAX_CACHE_DIR=off python docs/probes/setup_timeline.py configs/tune_proposed.toml [METHOD]

Takes fatjax-tune's code generation (whole-loop kernels; FATJAX_XLA_WHOLE_LOOPS=off for the thunk
runtime) and its training's stage layout (tuning.train.training_stages). Prints seconds since the
probe started: the imports, the config built, every XLA compilation of 0.1 s or more (its thread, its
start and length), and the end of the setup.
"""

import sys
import threading
import time

T0 = time.perf_counter()


def log(msg: str) -> None:
    print(f"{time.perf_counter() - T0:6.2f}  {msg}", flush=True)


def main(config: str, method: str) -> None:
    from fatjax.util.xla import codegen_summary, use_cpu_defaults

    use_cpu_defaults(whole_loops=True)
    import jax._src.compiler as compiler

    import tuning.train as train
    from fatjax.config.load import load_config

    log(f"imported ({codegen_summary()})")
    original = compiler.compile_or_get_cached

    def timed(*args, **kwargs):
        t = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            d = time.perf_counter() - t
            if d >= 0.1:
                log(f"[{threading.current_thread().name}] compiled for {d:.2f} s (from {t - T0:.2f})")

    compiler.compile_or_get_cached = timed  # the call jax makes for every backend compilation
    cfg = load_config(config, [])
    log("config loaded")
    pb = train.setup(cfg, warm=method, auto_stages=train.training_stages())
    log(f"setup done (stages {pb.static.stages})")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "lbfgsb")
