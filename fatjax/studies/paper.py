"""What the paper reports (docs/model.md §16.1): its two controllers, its table of errors and the weight
matrices it claims. Data only; fatjax.studies.reproduce and fatjax.studies.scaling compare against it.
"""

from __future__ import annotations

# The paper compares these two registered controllers; any other (the nominal baseline) runs
# beside them in the studies, without paper values.
PAPER_CONTROLLERS: tuple[str, ...] = ("proposed", "standard")

# Section 5: None where the paper gives no number.
PAPER: dict[tuple[str, str], dict[str, float | None]] = {
    ("circle", "proposed"): {"mse_task": 0.001534, "mse_current": 0.001317},
    ("circle", "standard"): {"mse_task": 0.003209, "mse_current": 0.0005312},
    ("circle_payload", "proposed"): {"mse_task": 0.001855, "mse_current": None},
    ("circle_payload", "standard"): {"mse_task": 0.01531, "mse_current": None},
    ("square", "proposed"): {"mse_task": 0.001696, "mse_current": 0.0005917},
    ("square", "standard"): {"mse_task": 0.005455, "mse_current": 0.0005364},
    ("square_payload", "proposed"): {"mse_task": 0.003487, "mse_current": None},
    ("square_payload", "standard"): {"mse_task": 0.02476, "mse_current": None},
}


def paper_matrices(kind: str, n: int, beta: int) -> list[tuple[str, int, int]]:
    """The weight matrices (name, rows, cols) the paper claims (Section 1) for n joints and beta
    basis terms each; [] for a controller the paper does not discuss."""
    if kind == "proposed":
        return [("W_xi", n * beta, n), ("W_f", n * beta, n)]
    if kind == "standard":
        return [("W_D", n * n * beta, n), ("W_C", n * n * beta, n), ("W_g", n * beta, n), ("W_f", n * beta, n)]
    return []


def paper_entries(kind: str, n: int, beta: int) -> int:
    """Total entries of the paper's matrices: 2 n^2 beta (proposed), 2 n^3 beta + 2 n^2 beta (standard)."""
    return sum(r * c for _, r, c in paper_matrices(kind, n, beta))
