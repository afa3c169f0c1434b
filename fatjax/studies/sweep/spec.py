"""The [sweep] table: validated (parse_sweep) into a SweepSpec, with command-line overrides (sweep_spec)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from fatjax.config.load import Config, ConfigError
from fatjax.config.owned import SWEEP
from fatjax.controllers.registry import REGISTRY as KINDS
from fatjax.studies.sweep.distributions import Distribution, check_shapes, parse_distributions
from fatjax.util.schema import check_table, check_value


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    samples: int
    seed: int
    chunk: int | None
    controllers: tuple[str, ...]
    dists: Mapping[str, Distribution]


def parse_sweep(table: Mapping[str, Any], default_controller: str) -> SweepSpec:
    """Validate a [sweep] table (see the module docstring)."""
    t = check_table("sweep", SWEEP, table)
    ctrls = t["controllers"] or [default_controller]
    if not t["dist"]:
        raise ConfigError('sweep.dist: no distributions; add e.g. [sweep.dist."payload.mass"] kind = "uniform", low = 0.0, high = 4.0')
    dists = parse_distributions(t["dist"], "sweep.dist")
    for key in dists:
        table_name = key.split(".")[0]
        if table_name in KINDS and table_name not in ctrls:
            raise ConfigError(f"sweep.dist.{key}: a gain of {table_name}, which is not in sweep.controllers {ctrls!r}")
    return SweepSpec(t["samples"], t["seed"], t["chunk"], tuple(ctrls), dists)


def sweep_spec(cfg: Config, samples: int | None = None, seed: int | None = None, chunk: int | None = None) -> SweepSpec:
    """The config's [sweep] table, with command-line overrides applied."""
    if "sweep" not in cfg.tables:
        raise ConfigError(f"sweep: {cfg.source} has no [sweep] table (see configs/sweep.toml)")
    spec = parse_sweep(cfg["sweep"], cfg["controller"]["kind"])
    check_shapes(spec.dists, cfg, "sweep.dist")
    over = {k: v for k, v in (("samples", samples), ("seed", seed), ("chunk", chunk)) if v is not None}
    for k, v in over.items():
        check_value(f"--{k}", SWEEP[k], v)
    return dataclasses.replace(spec, **over)
