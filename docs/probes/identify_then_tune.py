"""The identify-then-tune loop of docs/tuning.md, judged on the plant that made the record.

    python docs/probes/identify_then_tune.py out/identify_independent out/shipped out/tune_identified

Arguments: the `fatjax-identify independent` output folder (its record was made by the numpy
reference with the plant constants of TRUE below), and two `fatjax-tune` output folders: the job
tuned on the nominal plant (configs/tune_proposed.toml) and the job tuned on the identified plants
([tune.dist] kind = "identified"). Each tuned gain set is evaluated against the paper gains on
tuning.evaluate's held-out scenarios (payload and wall varied, seed 2019), on the TRUE plant and on
the nominal one, and the fitted constants are printed beside the truth.
"""

import json
import sys
import tomllib
from pathlib import Path

import jax

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
jax.config.update("jax_enable_x64", True)

from fatjax.config.load import load_config  # noqa: E402
from tuning.evaluate import held_out  # noqa: E402

# The constants the independent record was made with (docs/identification.md, "Independent record").
TRUE = {"robot.link_masses": [0.6, 0.45], "motor.resistance": [1.2, 0.9], "motor.back_emf": [1.1, 0.95]}


def main(ident: str, nominal_job: str, identified_job: str) -> None:
    rep = json.loads((Path(ident) / "report.json").read_text())
    for p in rep["parameters"]:
        key, i = p["key"], p["index"]
        truth = TRUE[key][i] if i is not None else TRUE[key]
        print(f"{p['name']:24s} truth {truth:<6g} fitted {p['fitted']:.6g} (rel. s.e. {p['relative_standard_error']:.2e})")
    for plant, over in (("true plant", TRUE), ("nominal plant", {})):
        cfg = load_config("configs/tune_proposed.toml", dict(over))
        for label, job in (("tuned on the nominal plant", nominal_job), ("tuned on the identified plants", identified_job)):
            gains = tomllib.loads((Path(job) / "best_gains.toml").read_text())["proposed"]
            h = held_out(cfg, gains, fine_scale=None)  # the finer grid's check is evaluate's, not printed here
            print(f"{plant}, {label}: held-out mse_task / paper gains' {h['mse_task_ratio']:.4f} "
                  f"(tuned {h['mse_task_tuned']:.4g}, paper gains {h['mse_task_initial']:.4g}), "
                  f"largest peak-voltage ratio {h['max_peak_voltage_ratio']:.4f}, diverged {h['diverged_tuned']}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
