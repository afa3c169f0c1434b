"""Memory estimates made before a run, so that what cannot fit is refused (exit 2) instead of
sitting for minutes and then failing in XLA (RESOURCE_EXHAUSTED) or in the kernel's OOM killer.

`check_trajectory(cfg)`: the recorded trajectory of one rollout (simulate, reproduce).
`check_batch(cfg, scenarios, chunk, values_per_scenario)`: a batch of scenarios (simulate_batch,
sweeps). Both raise ConfigError naming the keys to change. The estimates are deliberately
generous upper bounds (documented factors below); `available_bytes()` is what the machine
offers now (MemAvailable, bounded by a cgroup limit).
"""

from __future__ import annotations

import math
from pathlib import Path

from fatjax.config.load import Config, ConfigError

# Arrays of one recorded sample (fatjax.sim.rollout.Sample): t, 14 vectors of n entries, payload_on;
# simulate adds f_true (n). Held up to TRAJECTORY_COPIES times at once: the device buffer, the
# host arrays, and the temporaries of the finite-difference current derivative.
TRAJECTORY_COPIES = 3
# Per scenario in a compiled batch: the state (plant 3n, the adaptive weights, filters and
# metric accumulators), its RK4 stages and XLA's temporaries, taken as BATCH_STATE_COPIES
# copies of (state + parameters).
BATCH_STATE_COPIES = 16
_PARAM_FLOATS = 64  # parameter leaves of one scenario (robot, motor, wall, payload, gains, ...)


def available_bytes() -> int:
    """Memory this process can still use: MemAvailable, or less under a cgroup limit."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            import os

            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            return 1 << 62  # unknown: do not refuse
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_file).read_text().strip()
            if limit != "max" and int(limit) < 1 << 60:
                avail = min(avail, max(0, int(limit) - int(Path(usage_file).read_text().strip())))
            break
        except (OSError, ValueError):
            continue
    return avail


def _itemsize(cfg: Config) -> int:
    return 4 if cfg["simulation"]["precision"] == "float32" else 8


def n_steps(cfg: Config) -> int:
    """Rollout steps of the config (its time grid's, uniform or graded). With simulation.tolerance:
    the most its fit may take (the default grid at fatjax.sim.tolerance.MIN_SCALE), a bound known
    before the pilot rollouts run."""
    try:
        from fatjax.config.load import time_grid
    except ImportError:  # a config module without graded grids
        sim = cfg["simulation"]
        return round(sim["duration"] / sim["dt"])
    sim = cfg["simulation"]
    if sim.get("tolerance") is None and sim.get("events", "none") == "none":
        return int(time_grid(cfg).n_steps)
    # Fitted grids: a bound known before any pilot runs. Contact events add at most MAX_EVENTS
    # anchors, each a ramp from dt_min as long as the one after t = 0; a tolerance at most 1/MIN_SCALE
    # times the steps.
    from fatjax.sim.events import MAX_EVENTS
    from fatjax.sim.tolerance import MIN_SCALE

    grid = time_grid(cfg, fitted=False)
    if sim.get("tolerance") is not None:
        grid = grid.scaled(MIN_SCALE)
    # + 2: an anchor also splits a uniform stretch in two, whose step counts round up
    ramp = grid.steps_after_anchor() + 2 if sim.get("events", "none") != "none" else 0
    return int(grid.n_steps + MAX_EVENTS * ramp)


def trajectory_bytes(cfg: Config, save_every: int | None = None, steps: int | None = None) -> int:
    """Bytes of the trajectory one rollout records (times TRAJECTORY_COPIES); 0 when save_every is 0.
    steps: the rollout's steps (default the config's, n_steps)."""
    every = cfg["simulation"]["save_every"] if save_every is None else save_every
    if not every:
        return 0
    records = (n_steps(cfg) if steps is None else steps) // every + 1
    return TRAJECTORY_COPIES * records * ((1 + 15 * cfg.n_links) * _itemsize(cfg) + 1)


def scenario_bytes(cfg: Config) -> int:
    """Working memory of one scenario inside a compiled batch (an upper estimate)."""
    from fatjax.controllers import make_controller, spec

    kind = cfg["controller"]["kind"]
    n = cfg.n_links
    weights = make_controller(kind, n, {k: cfg[kind][k] for k in spec(kind).options}).num_weights
    state = 3 * n + weights + 8 * n + 16
    return BATCH_STATE_COPIES * (state + _PARAM_FLOATS) * _itemsize(cfg)


def _gb(b: float) -> str:
    return f"{b / 1e9:.3g} GB"


def check_trajectory(cfg: Config, save_every: int | None = None, available: int | None = None) -> None:
    """ConfigError (naming simulation.duration and simulation.save_every) if the trajectory will not fit."""
    every = cfg["simulation"]["save_every"] if save_every is None else save_every
    if every and every > n_steps(cfg):
        raise ConfigError(f"simulation.save_every: {every} exceeds the run's {n_steps(cfg)} steps, so no sample after t = 0 "
                          "would be recorded; lower it")
    need = trajectory_bytes(cfg, save_every)
    have = available_bytes() if available is None else available
    if need > have:
        every = cfg["simulation"]["save_every"] if save_every is None else save_every
        records = n_steps(cfg) // every
        fit = max(1, math.ceil(every * need / have))
        raise ConfigError(
            f"simulation.duration: recording {records:.4g} samples ({n_steps(cfg):.4g} steps every "
            f"simulation.save_every = {every}) needs about {_gb(need)}, more than the {_gb(have)} of memory available; "
            f"shorten simulation.duration or raise simulation.save_every (to at least {fit})"
        )


def batch_bytes(cfg: Config, scenarios: int, chunk: int, values_per_scenario: int, controllers: int = 1) -> int:
    """Bytes of a batch run: the compiled chunk plus the host arrays of every scenario's values and metrics."""
    from fatjax.sim.metrics import METRIC_NAMES

    host = scenarios * 8 * (2 * values_per_scenario + controllers * len(METRIC_NAMES))
    return chunk * scenario_bytes(cfg) + host


def check_batch(
    cfg: Config,
    scenarios: int,
    chunk: int,
    values_per_scenario: int,
    controllers: int = 1,
    keys: tuple[str, str] = ("scenarios", "chunk"),
    available: int | None = None,
) -> None:
    """ConfigError if `scenarios` scenarios in chunks of `chunk` will not fit in memory.

    keys: how the caller names the number of scenarios and the chunk (e.g. "--samples (sweep.samples)")."""
    need = batch_bytes(cfg, scenarios, chunk, values_per_scenario, controllers)
    have = available_bytes() if available is None else available
    if need <= have:
        return
    compiled = chunk * scenario_bytes(cfg)
    if compiled > have / 2:
        per = scenario_bytes(cfg)
        raise ConfigError(
            f"{keys[1]}: a chunk of {chunk} scenarios needs about {_gb(compiled)} ({per} bytes each), more than the "
            f"{_gb(have)} of memory available allows; lower {keys[1]} (to at most {max(1, int(have / 2 // per))})"
        )
    raise ConfigError(
        f"{keys[0]}: {scenarios} scenarios need about {_gb(need)} for their values and metrics, more than the "
        f"{_gb(have)} of memory available; lower {keys[0]} or run the sweep in parts (different seeds)"
    )


# ----------------------------------------------------------------------------- the work budget
# Limits on the work a command may start, checked from the config before anything compiles or
# runs. Each can be raised for one run with the environment variable FATJAX_MAX_<NAME> (for
# example FATJAX_MAX_STEPS=1e9 fatjax simulate ...): they catch a typo's order of magnitude,
# not a deliberate large job.
LIMITS: dict[str, float] = {
    "steps": 2e7,  # rollout steps of one scenario (a 2 s paper case on its default grid: a few 1e4)
    "scenario_steps": 2e10,  # steps x scenarios x evaluations of a sweep or a tuning run
    "basis_terms": 1000,  # harmonics of a controller's basis (the paper's: a handful)
    "substeps": 1000,  # identify: RK4 sub-steps per recorded interval, unrolled when traced
    "samples": 2e7,  # samples of a generated record (fatjax-identify independent --rate)
}


def limit(name: str) -> float:
    """LIMITS[name], or FATJAX_MAX_<NAME> from the environment (a number) when set."""
    import os

    text = os.environ.get(f"FATJAX_MAX_{name.upper()}")
    if text is None:
        return LIMITS[name]
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"FATJAX_MAX_{name.upper()}: expected a number, got {text!r}") from None
    if not value > 0:
        raise ConfigError(f"FATJAX_MAX_{name.upper()}: must be positive, got {text!r}")
    return value


def check_limit(name: str, value: float, key: str, what: str) -> None:
    """ConfigError naming `key` (the input that drives `value`) when value exceeds limit(name)."""
    lim = limit(name)
    if value > lim:
        raise ConfigError(f"{key}: {what} {value:.4g}, beyond the limit {lim:.4g} on {name.replace('_', ' ')} "
                          f"(raise it with FATJAX_MAX_{name.upper()}=N if you mean it)")


def _steps_key(cfg: Config) -> str:
    sim = cfg["simulation"]
    if sim["grid"] == "uniform":
        return "simulation.duration (with simulation.dt)"
    if sim.get("tolerance") is not None:
        return "simulation.duration (with simulation.tolerance: the finest grid its fit may take)"
    if sim.get("events", "none") != "none":
        return "simulation.duration (with simulation.events: the most anchors its pilot may add)"
    return "simulation.duration (with simulation.dt_min, dt_max, growth)"


def check_run(cfg: Config, scenarios: int = 1, evaluations: int = 1, scenarios_key: str = "scenarios") -> int:
    """The budget of `evaluations` passes over `scenarios` rollouts of cfg: steps per rollout, the
    controller's basis terms, and scenario-steps in all. Returns the steps per rollout."""
    kind = cfg["controller"]["kind"]
    terms = cfg[kind].get("basis_terms") if kind in cfg.tables else None
    if terms is not None:
        check_limit("basis_terms", terms, f"{kind}.basis_terms", "a basis of")
    steps = n_steps(cfg)
    check_limit("steps", steps, _steps_key(cfg), "a rollout of")
    if cfg["simulation"].get("events", "none") != "none":  # the contact pilot records every step of the unfitted grid
        from fatjax.config.load import time_grid

        pilot = time_grid(cfg, fitted=False).n_steps
        need, have = trajectory_bytes(cfg, 1, pilot), available_bytes()
        if need > have:
            raise ConfigError(f"simulation.events: locating the contacts records every step of a pilot run ({pilot:.4g} steps, "
                              f"about {_gb(need)}), more than the {_gb(have)} of memory available; shorten simulation.duration "
                              "or set events = \"none\"")
    check_limit("scenario_steps", float(steps) * scenarios * evaluations, scenarios_key,
                f"{scenarios} scenario(s) x {evaluations} evaluation(s) x {steps} steps =")
    return steps
