"""The fields of the tables owned by the layers above config: [sweep] and its distributions,
[identify]. Declared here, as data in the same fatjax.util.schema.Field terms as every other
table, so that docs/config.md is generated from them (fatjax.config.reference) without an
upward import; each owner checks its table with fatjax.util.schema.check_table against these
fields and then adds the checks that need the loaded config (fatjax.studies.sweep.parse_sweep,
fatjax.identify.spec.parse_identify). Pure Python: no JAX.
"""

from __future__ import annotations

from collections.abc import Sequence

from fatjax.controllers import registry
from fatjax.util.schema import REQUIRED, Field, number

# ----------------------------------------------------------------------------- distributions
_NUMBERS = "a number, or one per entry of a vector key"
DISTRIBUTIONS: dict[str, dict[str, Field]] = {
    "uniform": {"low": Field("numbers", REQUIRED, doc=_NUMBERS), "high": Field("numbers", REQUIRED, doc=_NUMBERS)},
    "normal": {"mean": Field("numbers", REQUIRED, doc=_NUMBERS), "std": Field("numbers", REQUIRED, "nonneg", doc=_NUMBERS)},
    "lognormal": {"mean": Field("numbers", REQUIRED, doc="of log x; " + _NUMBERS),
                  "std": Field("numbers", REQUIRED, "nonneg", doc="of log x; " + _NUMBERS)},
    "choice": {"values": Field("numbers", REQUIRED, length="rows", doc="the values drawn (numbers, or equal-length lists)"),
               "weights": Field("numbers", None, "nonneg", doc="one per value, positive sum (default: equal)")},
    "identified": {"report": Field("str", REQUIRED, doc="a fatjax-identify report.json (path from the working directory): "
                                   "log-normal about the fitted values with the fit's covariance, jointly with the other keys "
                                   "drawn from the same report; a key with an entry the data do not identify is refused")},
}
"""A distribution's parameters by kind (the `kind` key itself is not among them)."""

DIST_DOC = ('{dotted config key: distribution}: [TABLE."KEY"] kind = "uniform" | "normal" | "lognormal" | "choice" | "identified" '
            "and its parameters (see \"Distributions\" below); only keys that can vary per scenario")

# ----------------------------------------------------------------------------- [sweep]
SWEEP: dict[str, Field] = {
    "samples": Field("int", 256, low=1, doc="N scenarios (--samples)"),
    "seed": Field("int", 0, low=0, below=2**32, doc="the sampling seed (--seed)"),
    "chunk": Field("int", None, low=1, doc="scenarios per compiled call (--chunk; default: as many as memory allows)"),
    "controllers": Field("names", None, choices=registry.names, what="controller",
                         doc="the registered controllers every scenario runs under (default: [controller.kind])"),
    "dist": Field("table", {}, doc=DIST_DOC),
}

# ----------------------------------------------------------------------------- [identify]
CHANNELS = ("q", "qd", "current", "force")
"""Channels the fit can match. voltage is the replay's input, never matched."""
DEFAULT_NOISE = {"q": 1e-3, "qd": 1e-2, "current": 1e-2, "force": 0.1}  # rad, rad/s, A, N
VOLTAGE_MODES = ("linear", "hold")  # the voltage between recorded instants (fatjax.identify.replay)
DEFAULT_WINDOW = 0.1  # s
DEFAULT_MAX_STEP = 1e-3  # s


def _explain_channel(name: str, known: Sequence[str]) -> str | None:
    if name == "voltage":
        return f"unknown channel {name!r} (voltage is the replay's input, not a matched channel)"
    return None


_NOISE_UNITS = {"q": "rad", "qd": "rad/s", "current": "A", "force": "N"}
IDENTIFY: dict[str, Field] = {
    "fit": Field("names", REQUIRED, what="plant key",
                 doc="the [robot], [motor], [wall], [payload] constants to fit (vectors fit per entry)"),
    "channels": Field("names", ["q", "qd", "current"], choices=CHANNELS, what="channel", explain=_explain_channel,
                      doc="the recorded channels the fit matches"),
    "window": number(DEFAULT_WINDOW, "positive", "s, multiple-shooting window"),
    "max_step": number(DEFAULT_MAX_STEP, "positive", "s, the replay's largest RK4 step"),
    "noise": Field("table", {}, fields={c: Field("numbers", DEFAULT_NOISE[c], "positive", doc=f"{_NOISE_UNITS[c]}, 1-sigma; a number "
                                                 "or one per joint" if c != "force" else "N, 1-sigma") for c in CHANNELS},
                   doc="1-sigma noise per matched channel"),
    "bounds": Field("table", {}, doc='{fitted key: [lower, upper]}, numbers or one list per entry (default: config value / 10, x 10)'),
    "initial": Field("table", {}, doc="{fitted key: value}, the fit's starting values, a number or one per entry (default: the config's)"),
    "initial_scale": Field("numbers", 1.0, "positive", doc="multiplies the default initial values (a number or one per fitted entry)"),
    "free_initial": Field("bool", True, doc="fit each window's initial state too (multiple shooting)"),
    "iterations": Field("int", 50, low=1, doc="Levenberg-Marquardt iterations per stage, at most"),
    "tolerance": number(1e-7, "positive", "relative cost decrease that ends the fit"),
    "sv_threshold": Field("float", 1e-6, "positive", below=1.0, doc="relative singular value below which a combination is unidentified"),
    "rate": Field("float", None, "positive", doc="Hz, the sample rate of a data file without a time column"),
    "voltage": Field("str", "linear", choices=VOLTAGE_MODES, doc="the voltage between recorded instants"),
}

OWNED: dict[str, dict[str, Field]] = {"sweep": SWEEP, "identify": IDENTIFY}
"""The owned tables declared here (the reference renders them)."""
