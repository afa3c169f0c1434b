"""Probe: what a fatjax command pays for its imports, each module in fresh processes (medians, s):

    python docs/probes/import_times.py [ROUNDS]

Prints the installed ml_dtypes version beside it. To time another version without installing it,
put it first on the path: `pip install --no-deps --target /tmp/mld ml_dtypes==0.7.0 &&
PYTHONPATH=/tmp/mld python docs/probes/import_times.py` (pyproject.toml pins ml_dtypes < 0.7: docs/performance.md,
"The gradient in two programs").
"""

import statistics
import subprocess
import sys

MODULES = ["ml_dtypes", "jax", "tuning.cli", "matplotlib.pyplot", "scipy.optimize"]


def once(module: str) -> float:
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def main(rounds: int) -> None:
    version = subprocess.run([sys.executable, "-c", "import ml_dtypes; print(ml_dtypes.__version__)"],
                             capture_output=True, text=True, check=True).stdout.strip()
    times: dict[str, list[float]] = {m: [] for m in MODULES}
    for _ in range(rounds):
        for m in MODULES:
            times[m].append(once(m))
    print(f"ml_dtypes {version}; import times, median of {rounds} fresh processes (each with what it imports):")
    for m, ts in times.items():
        print(f"  {m:18s} {statistics.median(ts):.3f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
