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
    """Rollout steps of the config (its time grid's, uniform or graded)."""
    try:
        from fatjax.config.load import time_grid
    except ImportError:  # a config module without graded grids
        sim = cfg["simulation"]
        return round(sim["duration"] / sim["dt"])
    return int(time_grid(cfg).n_steps)


def trajectory_bytes(cfg: Config, save_every: int | None = None) -> int:
    """Bytes of the trajectory one rollout records (times TRAJECTORY_COPIES); 0 when save_every is 0."""
    every = cfg["simulation"]["save_every"] if save_every is None else save_every
    if not every:
        return 0
    records = n_steps(cfg) // every + 1
    n = cfg.n_links
    per_record = (1 + 15 * n) * _itemsize(cfg) + 1
    return TRAJECTORY_COPIES * records * per_record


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
