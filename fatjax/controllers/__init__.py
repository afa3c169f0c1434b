"""Controllers: each an (init, step) pair over its own state (see base)."""

from fatjax.controllers.base import (
    Controller,
    ControllerInputs,
    ControllerParams,
    ControlOutput,
    Measurement,
    ModelParams,
    Reference,
)
from fatjax.controllers.proposed import ProposedGains, ProposedState, make_proposed
from fatjax.controllers.standard import StandardGains, StandardState, make_standard

KINDS = ("proposed", "standard")


def make_controller(kind: str, n: int, basis_terms: int, reference: str = "filtered") -> Controller:
    """The controller of static `kind` ("proposed" or "standard")."""
    if kind == "proposed":
        return make_proposed(n, basis_terms, reference)
    if kind == "standard":
        return make_standard(n, basis_terms)
    raise ValueError(f"controller.kind: unknown controller {kind!r}; expected one of {KINDS}")


__all__ = [
    "KINDS",
    "ControlOutput",
    "Controller",
    "ControllerInputs",
    "ControllerParams",
    "Measurement",
    "ModelParams",
    "ProposedGains",
    "ProposedState",
    "Reference",
    "StandardGains",
    "StandardState",
    "make_controller",
    "make_proposed",
    "make_standard",
]
