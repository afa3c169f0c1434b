"""Tuning runs that would do nothing useful say so: no held-out set, every step skipped.

`check_validation_set` runs before any work (one line, exit 2); `all_steps_skipped` after the
run, so `fatjax-tune` can end with a non-zero status and the reason instead of exit 0 with the
gains unchanged.
"""

from __future__ import annotations

from typing import Any

from fatjax.config.load import ConfigError

__all__ = ["all_steps_skipped", "check_validation_set"]


def check_validation_set(spec: Any) -> None:
    """Without a scenario distribution every training and validation scenario is the nominal one:
    the "held-out" loss would be the training loss. Refused (ConfigError naming tune.dist)."""
    if not spec.dists:
        raise ConfigError('tune.dist: no scenario distribution, so the validation set would be the training set (every scenario '
                          'the nominal one); add at least one [tune.dist."TABLE.KEY"] table, as in configs/tune_proposed.toml')


def all_steps_skipped(result: Any) -> str | None:
    """The reason, when every step of the run was skipped (non-finite gradients: the gains never moved); else None."""
    steps = len(result.history) - 1
    if steps > 0 and result.skipped >= steps:
        return (f"every one of the {steps} steps was skipped (non-finite loss or gradient), so the gains are the initial ones; "
                "the loss is not finite at the initial gains for these scenarios (diverging runs?): check the bounds, the "
                "scenario distribution and simulation.duration")
    return None


def check_tune_budget(cfg: Any, spec: Any, methods: tuple[str, ...] | None = None) -> None:
    """The work budget and memory of a tuning run, from the config, before anything compiles
    (fatjax.runs.memory: ConfigError naming the key that drives the estimate).

    Work: steps x (training scenario-evaluations per iteration x tune.iterations + the validation
    set at each validation). Memory: the initial gains are evaluated on the whole training and
    validation sets in one batch, and a reverse-mode gradient keeps about one state per step for
    each scenario of its batch (tune.batch for adam, the whole training set for lbfgs, and for lbfgsb times its
    starts; tune.mode = "auto" counted as reverse mode); gauss_newton
    holds its residual Jacobian (training scenarios x steps x stages x links, by tuned scalar); sqp with
    candidate peaks or the Gauss-Newton matrix its Jacobian over the recorded rollout."""
    from fatjax.runs.memory import _gb, available_bytes, check_run

    methods = methods or (spec.method,)
    steps = check_run(cfg, spec.train_samples, 1, "tune.train_samples")
    for m in methods:
        o = spec.opts(m)
        per_iter = {"adam": min(spec.batch, spec.train_samples), "lbfgs": spec.train_samples * (1 + int(o.get("max_linesearch_steps", 0) or 0))}.get(
            m, spec.train_samples * int(o.get("population", 0) or 16))
        evals = per_iter * spec.iterations + spec.validation_samples * (spec.iterations // spec.validate_every + 1)
        check_run(cfg, evals, 1, "tune.iterations (with tune.train_samples, tune.batch)")
    check_scenario_sets(cfg, spec)
    n = cfg.n_links
    kind = cfg["controller"]["kind"]
    d = sum(len(v) if isinstance(v, list) else 1 for v in (cfg[kind][g] for g in spec.gains))  # tuned scalars
    if "gauss_newton" in methods:
        # The residual Jacobian (scenarios x steps x stages x links (x 2 with the current) x tuned
        # scalars), held once inside the compiled call, and once more while J^T J is formed.
        from fatjax.sim.integrator import TABLEAUS

        stages = len(TABLEAUS[cfg["simulation"]["integrator"]].b)
        rows = spec.train_samples * (steps * stages * n * (2 if spec.weight_current > 0 else 1) + 1)
        need = 2 * 8 * rows * (d + 1)
        have = available_bytes()
        if need > have:
            raise ConfigError(f"tune.train_samples: gauss_newton's Jacobian ({rows} residuals x {d} gains) needs about {_gb(need)}, more "
                              f"than the {_gb(have)} of memory available; lower tune.train_samples, shorten simulation.duration, "
                              "or use method \"lbfgsb\"")
    if "sqp" in methods and (spec.sqp_peaks() or spec.sqp_gauss_newton()):
        # The Jacobian over the recorded rollout (every step start): the trajectory's tangents (a Sample of
        # about 16 n + 2 numbers a step, by tuned scalar, forward mode) or the voltage rows pulled back, and
        # the rows the candidates and the Gauss-Newton residuals are picked from.
        rows = 2 + steps * n * ((1 if spec.sqp_peaks() else 0) + ((2 if spec.weight_current > 0 else 1) if spec.sqp_gauss_newton() else 0))
        need = 8 * spec.train_samples * (steps * (16 * n + 2) + 2 * rows) * (d + 1)
        have = available_bytes()
        if need > have:
            raise ConfigError(f"tune.train_samples: sqp's Jacobian over the recorded rollout ({spec.train_samples} scenarios x {steps} steps x "
                              f"{d} gains) needs about {_gb(need)}, more than the {_gb(have)} of memory available; lower tune.train_samples, "
                              "shorten simulation.duration, or set tune.sqp.peaks = 0 and tune.sqp.hessian = \"bfgs\"")
    # The reverse-mode gradient's batch (scenarios, times lbfgsb's lockstep starts). tune.mode = "auto" counts as
    # reverse mode: fatjax-tune's training resolves it so under rolled stages (tuning.train.setup), and inline above
    # 4 tuned scalars, which this check, made before JAX starts, cannot tell apart.
    sizes = {"adam": min(spec.batch, spec.train_samples), "lbfgs": spec.train_samples,
             "lbfgsb": spec.train_samples * int(spec.opts("lbfgsb").get("starts", 1) or 1)}
    grad = [sizes[m] for m in methods if m in sizes]
    if grad and spec.mode in ("reverse", "auto"):
        b = max(grad)
        if "adam" in methods and b == sizes["adam"]:
            key = "tune.batch"
        elif "lbfgsb" in methods and b == sizes["lbfgsb"] and b > spec.train_samples:
            key = "tune.lbfgsb.starts"
        else:
            key = "tune.train_samples"
        check_gradient_memory(cfg, b, steps, key)


def check_scenario_sets(cfg: Any, spec: Any) -> None:
    """The setup evaluates the initial gains on the whole training and the whole validation set, each in
    one batch: ConfigError naming tune.train_samples or tune.validation_samples when one will not fit."""
    from fatjax.runs.memory import check_batch

    for n, key in ((spec.train_samples, "tune.train_samples"), (spec.validation_samples, "tune.validation_samples")):
        check_batch(cfg, n, n, 1, 1, keys=(key, key))


def check_gradient_memory(cfg: Any, scenarios: int, steps: int, key: str) -> None:
    """A reverse-mode gradient over `scenarios` rollouts of `steps` steps keeps about one state a step
    for each, and its cotangent: ConfigError naming `key` when that exceeds the memory available."""
    from fatjax.runs.memory import BATCH_STATE_COPIES, _gb, available_bytes, scenario_bytes

    need = scenarios * steps * scenario_bytes(cfg) // BATCH_STATE_COPIES * 2  # the carry saved per step, and its cotangent
    have = available_bytes()
    if need > have:
        raise ConfigError(f"{key}: a reverse-mode gradient over {scenarios} scenarios of {steps} steps needs about {_gb(need)}, more than the "
                          f"{_gb(have)} of memory available; lower {key}, shorten simulation.duration, or set tune.mode = \"forward\"")
