"""`fatjax sweep CONFIG [--samples N] [--seed S] [--chunk C] [--out DIR] [--set TABLE.KEY=VALUE ...]`.

Runs the Monte Carlo sweep of the config's [sweep] table for each controller listed
there and writes DIR/scenarios.csv, DIR/summary.json and figures (default out/sweep).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fatjax.cli.simulate import add_config_args
from fatjax.config.load import check_running_gains, load_config, parse_override


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo robustness sweep over the config's [sweep] distributions")
    add_config_args(p)
    p.add_argument("--samples", type=int, help="number of scenarios N (default: sweep.samples)")
    p.add_argument("--seed", type=int, help="random seed (default: sweep.seed)")
    p.add_argument("--chunk", type=int, help="scenarios per compiled call, bounds memory (default: sweep.chunk)")
    p.add_argument("--out", default="out/sweep", help="output directory (default out/sweep)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument(
        "--throughput", type=int, nargs="+", metavar="B",
        help="instead of sweeping, time the batched rollout at these batch sizes (scenario-steps/s)",
    )
    p.add_argument("--repeats", type=int, default=2, help="timed runs per batch size for --throughput (best kept)")
    d = p.add_argument_group("multi-host (jax.distributed; see the README)")
    d.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() (cluster auto-detection or JAX_COORDINATOR_ADDRESS)")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="coordinator address of process 0 (implies --distributed)")
    d.add_argument("--num-processes", type=int, help="number of processes (with --coordinator)")
    d.add_argument("--process-id", type=int, help="this process's index (with --coordinator)")
    p.set_defaults(func=run)


def _init_distributed(args: argparse.Namespace) -> None:
    from fatjax.cli.main import UsageError

    if args.coordinator is None and (args.num_processes is not None or args.process_id is not None):
        raise UsageError("--num-processes/--process-id need --coordinator HOST:PORT")
    if not (args.distributed or args.coordinator):
        return
    import jax

    kw = {}
    if args.coordinator:
        if args.num_processes is None or args.process_id is None:
            raise UsageError("--coordinator needs --num-processes and --process-id")
        if args.num_processes < 1:
            raise UsageError(f"--num-processes: must be at least 1, got {args.num_processes}")
        if not 0 <= args.process_id < args.num_processes:
            raise UsageError(f"--process-id: must lie in [0, --num-processes = {args.num_processes}), got {args.process_id}")
        _check_address(args.coordinator)
        kw = {"coordinator_address": args.coordinator, "num_processes": args.num_processes, "process_id": args.process_id}
    # CPU processes gather results through gloo (GPU and TPU backends bring their own collectives).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(**kw)
    except (ValueError, RuntimeError) as e:  # no cluster detected, or the coordinator unreachable
        why = (str(e).strip().splitlines() or [type(e).__name__])[0]
        flag = "--coordinator" if args.coordinator else "--distributed"
        raise UsageError(f"{flag}: could not join the processes ({why})") from None


def _check_address(address: str) -> None:
    """HOST:PORT, a port in 1..65535 and a host without spaces (jax.distributed's own parse raises a traceback)."""
    from fatjax.cli.main import UsageError

    host, sep, port = address.rpartition(":")
    if not sep or not host or any(c.isspace() for c in host) or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise UsageError(f"--coordinator: expected HOST:PORT (a port in 1..65535), got {address!r}")


def run(args: argparse.Namespace) -> int:
    from fatjax.runs.batch import chunk_size
    from fatjax.studies.sweep import check_sweep_memory, output_names, sweep_spec
    from fatjax.util.io import check_output_dir
    from fatjax.util.rundir import run_dir

    _init_distributed(args)  # before anything touches a JAX backend
    cfg = load_config(args.config, args.overrides, running=())
    spec = sweep_spec(cfg, args.samples, args.seed, args.chunk)
    check_running_gains([parse_override(o)[0] for o in args.overrides or ()], spec.controllers)  # the sweep runs these
    import jax

    if args.throughput:
        return _throughput(args, cfg, spec)
    # Before the sweep (minutes): a bad --out must not cost the run.
    check_output_dir(args.out, "--out", output_names(spec, plots=not args.no_plots))
    check_sweep_memory(cfg, spec, chunk_size(spec.samples, spec.chunk, len(jax.devices())))  # before the folder is claimed
    # One writer (process 0) holds the folder's lock, manifest and INCOMPLETE marker for the whole run.
    with run_dir(args.out if jax.process_index() == 0 else None, "--out", f"fatjax sweep {args.config}"):
        return _run(args, cfg, spec)


def _run(args: argparse.Namespace, cfg, spec) -> int:
    import jax

    from fatjax.studies.sweep import format_summary, run_sweep, summary, write_outputs

    t0 = time.perf_counter()
    result = run_sweep(cfg, spec)
    wall = time.perf_counter() - t0
    n_dev = result.devices
    print(
        f"{Path(args.config).name}: {spec.samples} scenarios x {len(spec.controllers)} controller(s), "
        f"{cfg['simulation']['duration']} s each, seed {spec.seed}, chunks of {result.chunk} on {n_dev} device(s) "
        f"({wall:.1f} s incl. compile)"
    )
    summ = summary(result)
    print(format_summary(summ))
    if jax.process_index() == 0:  # one writer when several processes share the sweep
        files = write_outputs(result, args.out, plots=not args.no_plots)
        print(f"wrote {len(files)} files to {args.out}/")
    return 0


def _throughput(args: argparse.Namespace, cfg, spec) -> int:
    import jax

    from fatjax.cli.main import UsageError
    from fatjax.studies.sweep import check_throughput, measure_throughput

    if min(args.throughput) < 1 or args.repeats < 1:
        raise UsageError("--throughput sizes and --repeats must be positive")
    check_throughput(cfg, spec, sorted(args.throughput), args.repeats)
    dev = jax.devices()
    print(f"{Path(args.config).name}: {cfg['simulation']['duration']} s per scenario, {len(dev)} {dev[0].platform} device(s)")
    print(f"  {'controller':<10} {'B':>6} {'steps':>7} {'compile+run s':>14} {'run s':>9} {'cpu s':>9} {'scenario-steps/s':>17}")
    for r in measure_throughput(cfg, spec, sorted(args.throughput), args.repeats):
        print(f"  {r['controller']:<10} {r['B']:>6} {r['steps']:>7} {r['first_s']:>14.2f} {r['run_s']:>9.3f} {r['cpu_s']:>9.3f} {r['steps_per_s']:>17.4g}", flush=True)
    return 0
