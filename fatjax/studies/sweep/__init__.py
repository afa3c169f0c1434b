"""Monte Carlo robustness sweeps: sample scenario parameters from distributions, run them batched.

The [sweep] table of a config (kept raw by load_config and validated here, by sweep_spec, before any compilation):

    [sweep]
    samples = 256                            # N scenarios
    seed = 0
    chunk = 128                              # scenarios per compiled call (memory bound)
    controllers = ["proposed", "standard"]   # default: [controller.kind]
    [sweep.dist."payload.mass"]
    kind = "uniform"                         # uniform(low, high) | normal(mean, std)
    low = 0.0                                # | lognormal(mean, std) of log | choice(values[, weights])
    high = 4.0

A parameter may be a list (one entry per joint, or x and y) to draw each entry
independently; with scalar parameters one draw is broadcast over a vector key.
`parse_distributions` and `sample` hold no sweep-only state, so other tables (the
tuner's [tune]) reuse them with their own `where` and seeds.
"""

from fatjax.studies.sweep.distributions import Distribution as Distribution
from fatjax.studies.sweep.distributions import check_shapes as check_shapes
from fatjax.studies.sweep.distributions import parse_distributions as parse_distributions
from fatjax.studies.sweep.distributions import sample as sample
from fatjax.studies.sweep.outputs import SUMMARY_METRICS as SUMMARY_METRICS
from fatjax.studies.sweep.outputs import format_summary as format_summary
from fatjax.studies.sweep.outputs import output_names as output_names
from fatjax.studies.sweep.outputs import summarize as summarize
from fatjax.studies.sweep.outputs import summary as summary
from fatjax.studies.sweep.outputs import value_columns as value_columns
from fatjax.studies.sweep.outputs import write_csv as write_csv
from fatjax.studies.sweep.outputs import write_outputs as write_outputs
from fatjax.studies.sweep.outputs import write_plots as write_plots
from fatjax.studies.sweep.run import SweepResult as SweepResult
from fatjax.studies.sweep.run import check_sweep_memory as check_sweep_memory
from fatjax.studies.sweep.run import check_throughput as check_throughput
from fatjax.studies.sweep.run import extreme_warnings as extreme_warnings
from fatjax.studies.sweep.run import keys_for as keys_for
from fatjax.studies.sweep.run import measure_throughput as measure_throughput
from fatjax.studies.sweep.run import run_sweep as run_sweep
from fatjax.studies.sweep.spec import SweepSpec as SweepSpec
from fatjax.studies.sweep.spec import parse_sweep as parse_sweep
from fatjax.studies.sweep.spec import sweep_spec as sweep_spec
