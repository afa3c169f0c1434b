"""Batched scenarios (fatjax.runs.batch): vmap vs a loop, chunking, devices, divergence, model mismatch."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from fatjax import build, load_config, rollout, simulate_batch
from fatjax.config.load import ConfigError
from fatjax.runs.batch import batch_function, batchable, check_keys, chunk_size, replace
from fatjax.sim.metrics import METRIC_NAMES

ROOT = Path(__file__).resolve().parents[1]
# 0.03 s; the payload is on from t = 0 and the walls 0.5 mm beyond the start (h(0) = (0.8, 0.75) m)
# are touched within the run, so every batched key changes the result. (A start inside the wall
# is implausible input: fatjax.config.plausible.)
OVERRIDES = {"simulation.duration": 0.03, "simulation.save_every": 10, "payload.t_on": 0.0}
SCEN = {
    "payload.mass": [0.0, 2.5, 1.0],
    "wall.position": [0.8005, 0.7905, 0.95],
    "wall.stiffness": [1e3, 2e4, 5e3],
    "robot.link_masses": [[0.5, 0.5], [0.7, 0.4], [0.6, 0.6]],
    "motor.resistance": [1.0, 1.3, 0.8],
    "proposed.Kc": [100.0, 100.0, 80.0],
    "trajectory.start": [[0.8, 0.75], [0.79, 0.74], [0.8, 0.75]],
}
B = 3
# Ten scenarios with the same keys and shapes (chunks of 8 reuse the fixture's compile); rows
# 8, 9 and 5 are SCEN's three scenarios, so they land in other chunks and lanes than in SCEN.
_rng = np.random.default_rng(0)
SCEN10 = {
    "payload.mass": _rng.uniform(0.0, 3.0, 10),
    "wall.position": _rng.uniform(0.0005, 0.15, 10),  # beyond the start's x, added below
    "wall.stiffness": _rng.uniform(1e3, 2e4, 10),
    "robot.link_masses": _rng.uniform(0.4, 0.7, (10, 2)),
    "motor.resistance": _rng.uniform(0.8, 1.3, 10),
    "proposed.Kc": _rng.uniform(70.0, 120.0, 10),
    "trajectory.start": np.stack([_rng.uniform(0.79, 0.81, 10), np.full(10, 0.75)], axis=1),
}
SCEN10["wall.position"] += SCEN10["trajectory.start"][:, 0]
SCEN_ROWS = [8, 9, 5]
for _k, _v in SCEN.items():
    SCEN10[_k][SCEN_ROWS] = _v


def _cfg():
    return load_config(ROOT / "configs/circle.toml", OVERRIDES)


@pytest.fixture(scope="module")
def batch():
    return simulate_batch(_cfg(), SCEN)


def _row(i, cfg):
    """Scenario i as config values (a scalar broadcast over a vector key's entries, as in the batch)."""
    out = {}
    for k, v in SCEN.items():
        nominal = cfg.get(k)
        out[k] = [v[i]] * len(nominal) if isinstance(nominal, list) and not isinstance(v[i], list) else v[i]
    return out


def _assert_same(a, b, rtol, rows=slice(None)):
    for name in METRIC_NAMES:
        np.testing.assert_allclose(np.asarray(a[name], float)[rows], np.asarray(b[name], float)[rows], rtol=rtol, atol=0, err_msg=name)


@pytest.mark.slow
def test_vmap_equals_a_loop_of_single_rollouts(batch):
    # The loop builds each scenario from its own config (none of these keys is in the controller's model).
    for i in range(B):
        cfg = _cfg()
        params, static = build(cfg.with_values(_row(i, cfg)), save_every=0)
        m = rollout(params, static).metrics
        for name in METRIC_NAMES:
            np.testing.assert_allclose(float(batch[name][i]), float(getattr(m, name)), rtol=1e-10, atol=0, err_msg=f"{name}[{i}]")
    assert batch["diverged"].dtype == bool and not batch["diverged"].any()
    # the scenarios really differ (contact in two of them, a payload in two)
    assert batch["peak_force"][0] > 0 and batch["peak_force"][1] > batch["peak_force"][0] and batch["peak_force"][2] == 0
    assert len(set(batch["mse_task"].tolist())) == B


@pytest.mark.slow
def test_second_call_with_same_shapes_does_not_recompile(batch):
    fn = batch_function()
    size = fn._cache_size()
    out = simulate_batch(_cfg(), {**SCEN, "payload.mass": [3.0, 0.5, 2.0]})
    assert fn._cache_size() == size
    assert not np.allclose(out["mse_task"], batch["mse_task"], rtol=1e-9, atol=0)


@pytest.mark.slow
def test_unstable_scenario_is_flagged_and_the_others_unchanged(batch):
    # Kc = 1e6 V/A puts the current loop at (Kc + R)/L = 4e7 1/s, far beyond RK4's limit at dt = 1e-4 s.
    scen = {**SCEN, "proposed.Kc": [100.0, 1e6, 80.0]}
    out = simulate_batch(_cfg(), scen)
    assert out["diverged"].tolist() == [False, True, False]
    assert 0.0 <= out["divergence_time"][1] < OVERRIDES["simulation.duration"]
    assert np.all(np.isinf(out["divergence_time"][[0, 2]]))
    for name in ("mse_task", "peak_voltage", "energy", "rms_voltage"):
        assert np.all(np.isfinite(out[name])), name
    _assert_same(out, batch, 0.0, rows=[0, 2])


@pytest.mark.slow
def test_chunked_equals_unchunked(batch):
    # The fixture ran SCEN's 3 scenarios in one chunk (lanes 0-2, 5 padding copies); here they
    # sit at rows 8, 9 (second chunk of 8, padded) and 5 (first chunk): bit for bit the same,
    # since every device width is a multiple of LANES.
    size = batch_function()._cache_size()
    chunked = simulate_batch(_cfg(), SCEN10, chunk=8)
    assert batch_function()._cache_size() == size
    assert chunked["mse_task"].shape == (10,) and chunk_size(10, 8, 1) == 8 and chunk_size(3, None, 1) == 8
    _assert_same({k: v[SCEN_ROWS] for k, v in chunked.items()}, batch, 0.0)
    assert len(set(chunked["mse_task"].tolist())) == 10


@pytest.mark.slow
def test_two_forced_host_devices_equal_one(tmp_path):
    script = textwrap.dedent(
        """
        import json, sys
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        import fatjax.runs.batch as fb
        from fatjax import load_config, simulate_batch
        assert len(jax.devices()) == 2, jax.devices()
        spans = []
        host = fb._to_host
        fb._to_host = lambda x: (spans.append(len(x.sharding.device_set)), host(x))[1]
        over, scen, out = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
        res = simulate_batch(load_config("configs/circle.toml", over), scen, chunk=8)
        assert fb.chunk_size(10, 8, 2) == 16 and set(spans) == {2}, spans
        np.savez(out, **res)
        """
    )
    # The device count added to this process's flags (the suite's code generation, tests/conftest.py), so that
    # both sides run the same XLA:CPU emitters: the loop and fusion emitters differ in the last bit.
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    out = tmp_path / "two.npz"
    scen = json.dumps({k: v.tolist() for k, v in SCEN10.items()})
    proc = subprocess.run(
        [sys.executable, "-c", script, json.dumps(OVERRIDES), scen, str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    two = dict(np.load(out))
    assert two["diverged"].dtype == bool
    one = simulate_batch(_cfg(), SCEN10, chunk=8)  # compiled already (chunks of 8)
    # 2 devices x 8 lanes against 1 device x 8 lanes: the same per-scenario code, but XLA's
    # partitioned program may finish a derived metric in another order: 1 ulp (rms_voltage under
    # XLA's fusion emitters; mse_task too under the loop emitters the suite runs, tests/conftest.py).
    _assert_same(two, one, 1e-14)
    np.testing.assert_array_max_ulp(two["mse_task"], one["mse_task"], maxulp=1)


def test_plant_keys_leave_the_controller_model_alone():
    params, _ = build(_cfg(), save_every=0)
    new = replace(params, {
        "robot.link_lengths": jnp.array([0.7, 0.8]),
        "motor.torque_constant": 12.0,
        "proposed.Kp": 900.0,
        "impedance.stiffness": jnp.array([1000.0, 2000.0]),
        "trajectory.start": jnp.array([0.81, 0.74]),
        "wall.stiffness": 2e4,
    })
    np.testing.assert_array_equal(new.plant.arm.link_lengths, [0.7, 0.8])
    np.testing.assert_array_equal(new.plant.motor.torque_constant, [12.0, 12.0])
    np.testing.assert_array_equal(new.controller.model.link_lengths, params.controller.model.link_lengths)
    np.testing.assert_array_equal(new.controller.model.torque_constant, params.controller.model.torque_constant)
    np.testing.assert_array_equal(new.controller.gains.Kp, [900.0, 900.0])
    np.testing.assert_array_equal(new.controller.gains.Kd, params.controller.gains.Kd)
    np.testing.assert_array_equal(new.controller.impedance.stiffness, [1000.0, 2000.0])
    np.testing.assert_array_equal(new.trajectory.start, [0.81, 0.74])
    assert float(new.plant.wall.stiffness) == 2e4 and new.plant.wall.stiffness.shape == ()
    np.testing.assert_array_equal(new.plant.arm.link_masses, params.plant.arm.link_masses)


@pytest.mark.parametrize(
    "key, kind, msg",
    [
        ("robot.link_mass", "proposed", "robot.link_mass: is not a config key; did you mean 'robot.link_masses'?"),
        ("trajectory.kind", "proposed", "trajectory.kind: cannot vary"),
        ("proposed.basis_terms", "proposed", "proposed.basis_terms: cannot vary"),
        ("standard.Kd", "proposed", "standard.Kd: not a gain of the controller being run (proposed)"),
    ],
)
def test_bad_keys_are_one_line_config_errors(key, kind, msg):
    with pytest.raises(ConfigError) as err:
        check_keys([key], kind)
    assert str(err.value).startswith(msg) and "\n" not in str(err.value)


def test_bad_scenario_values_are_rejected_before_compiling():
    cfg = _cfg()
    cases = [
        ({"payload.mass": [0.0, -1.0]}, "payload.mass: scenario 1"),
        ({"payload.mass": [0.0, 1.0], "wall.stiffness": [1e3]}, "wall.stiffness: 1 scenarios"),
        ({"robot.link_masses": [[0.5, 0.5, 0.5]]}, "robot.link_masses: scenario values have shape (1, 3)"),
        ({"motor.inductance": [0.0]}, "motor.inductance: scenario 0"),
        ({"proposed.Kp": []}, "scenarios:"),
    ]
    for scen, msg in cases:
        with pytest.raises(ConfigError, match=None) as err:
            simulate_batch(cfg, scen)
        assert str(err.value).startswith(msg), str(err.value)


def test_batchable_keys_and_chunk_rounding():
    assert {"payload.mass", "wall.stiffness", "robot.link_inertias", "motor.back_emf", "trajectory.start", "standard.qf", "impedance.damping"} <= batchable()
    assert not {"trajectory.center", "proposed.basis_terms", "simulation.dt", "controller.kind"} & batchable()
    assert chunk_size(1000, 128, 3) == 144 and chunk_size(5, None, 2) == 16 and chunk_size(7, None, 1) == 8
    assert chunk_size(1, None, 1) == 1 and chunk_size(1, None, 2) == 2 and chunk_size(64, 64, 1) == 64
    with pytest.raises(ConfigError, match="chunk"):
        chunk_size(5, 0, 1)


@pytest.mark.slow
def test_infeasible_scenarios_are_flagged_not_clipped():
    """An unreachable trajectory.start (which the inverse kinematics would clip), a start at a
    singular pose, link lengths whose arm cannot follow h_d, and payload.t_off before payload.t_on
    are flagged per scenario as infeasible, with NaN metrics, and the others are unchanged; nothing is silently clipped."""
    from fatjax.runs.batch import infeasible_scenarios

    scen = {
        "trajectory.start": [[0.8, 0.75], [3.0, 0.0], [0.8, 0.75], [0.8, 0.75], [1.5, 0.0]],
        "payload.t_off": [1.5, 1.5, 1.5, -0.0, 1.5],
        "robot.link_lengths": [[0.75, 0.75], [0.75, 0.75], [0.56, 0.56], [0.75, 0.75], [0.75, 0.75]],  # reach 1.12 m: the start (1.097 m) yes, h_d (from 1.13 m) no
    }
    # Forward Euler: the flagging is under test, not the integrator (a quarter of the compile).
    cfg = load_config(ROOT / "configs/circle.toml", {**OVERRIDES, "payload.t_on": 0.01, "simulation.integrator": "euler"})
    bad, reasons = infeasible_scenarios(cfg, {k: np.asarray(v, float) for k, v in scen.items()}, 5)
    assert bad.tolist() == [False, True, True, True, True], reasons
    assert reasons == {"trajectory.start out of the arm's reach": 1, "h_d out of the arm's reach": 1, "payload.t_off before payload.t_on": 1,
                       "trajectory.start within simulation.singularity_margin of a singular pose": 1}, reasons
    m = simulate_batch(cfg, scen)
    assert m["infeasible"].tolist() == [False, True, True, True, True]
    assert np.isfinite(m["mse_task"][0]) and np.all(np.isnan(m["mse_task"][1:])) and not m["diverged"].any()
    alone = simulate_batch(cfg, {k: v[:1] for k, v in scen.items()})
    assert alone["mse_task"][0] == m["mse_task"][0] and not alone["infeasible"][0]


def test_chunk_is_capped_at_the_number_of_scenarios():
    """A chunk far wider than the batch compiles only the batch's width (no allocation for the whole chunk)."""
    assert chunk_size(8, 10**8, 1) == 8 and chunk_size(3, 10**8, 1) == 8 and chunk_size(20, 10**8, 2) == 32
    assert chunk_size(1, 10**8, 1) == 1


def test_batch_memory_estimate_refuses_what_cannot_fit():
    """fatjax.runs.memory: a chunk or a batch beyond the machine's memory is a ConfigError naming the key to change."""
    from fatjax.runs.memory import check_batch, check_trajectory

    cfg = _cfg()
    check_batch(cfg, 10**4, 4096, 3, available=10**9)  # fits
    with pytest.raises(ConfigError, match="^chunk: a chunk of 4096 scenarios"):
        check_batch(cfg, 10**4, 4096, 3, available=10**6)
    with pytest.raises(ConfigError, match=r"^sweep.samples \(--samples\): 1000000000 scenarios"):
        check_batch(cfg, 10**9, 64, 3, keys=("sweep.samples (--samples)", "sweep.chunk (--chunk)"), available=10**9)
    check_trajectory(cfg, available=10**8)
    with pytest.raises(ConfigError, match="^simulation.duration: .*simulation.save_every"):
        check_trajectory(cfg, available=10**3)


def _stacked(params, masses, kp=None):
    """Params stacked over scenarios (every leaf with a leading axis), as a user's jnp.stack makes."""
    import jax

    def one(i):
        vals = {"payload.mass": masses[i]}
        if kp is not None:
            vals["proposed.Kp"] = kp[i]
        return replace(params, vals)

    rows = [one(i) for i in range(len(masses))]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *rows)


@pytest.mark.slow  # 12-16 s: compiles (docs/testing.md, the nineteenth session's fast-tier row)
def test_share_equal_takes_the_shared_leaves_once_and_keeps_the_results():
    import jax

    from fatjax import share_equal

    params, static = build(_cfg(), save_every=0)
    masses = [0.0, 2.5, 1.0]
    stacked = _stacked(params, masses, kp=[[900.0, 900.0], [900.0, 1000.0], [900.0, 900.0]])
    shared, axes = share_equal(stacked)
    ax = {jax.tree_util.keystr(p): a for p, a in jax.tree_util.tree_flatten_with_path(axes, is_leaf=lambda a: a is None)[0]}
    varied = sorted(k for k, a in ax.items() if a == 0)
    assert varied == [".controller.gains.Kp", ".plant.payload.mass"], varied  # Kp varies in one entry only: still batched
    assert sum(a is None for a in ax.values()) == len(ax) - 2
    assert shared.plant.payload.mass.shape == (3,) and shared.trajectory.center.shape == params.trajectory.center.shape
    for got, want in zip(jax.tree_util.tree_leaves(shared.plant.arm), jax.tree_util.tree_leaves(params.plant.arm), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))  # a shared leaf is the scenarios' common value

    def f(p):
        return rollout(p, static).metrics.mse_task

    a = np.asarray(jax.jit(jax.vmap(f, in_axes=(axes,)))(shared))
    b = np.asarray(jax.jit(jax.vmap(f))(stacked))
    # to rounding: unbatched sines are libm's, batched ones fatjax.physics.trig's polynomials
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
    assert len(set(a.tolist())) == 3


def test_share_equal_refuses_what_it_cannot_compare():
    import jax

    from fatjax import share_equal

    params, _ = build(_cfg(), save_every=0)
    with pytest.raises(TypeError, match="stacked Params"):
        share_equal({"payload.mass": jnp.zeros(3)})
    with pytest.raises(ValueError, match=r"leading batch axis"):
        share_equal(params)  # not stacked: 0-d leaves
    stacked = _stacked(params, [0.0, 1.0])
    bad = stacked._replace(trajectory=stacked.trajectory._replace(radius=jnp.zeros(3)))
    with pytest.raises(ValueError, match=r"\.trajectory\.radius.*of size 2"):
        share_equal(bad)
    with pytest.raises(TypeError, match="outside jit"):
        jax.jit(lambda p: share_equal(p)[0].plant.payload.mass)(stacked)
    signed = stacked._replace(trajectory=stacked.trajectory._replace(radius=jnp.asarray([0.0, -0.0])))
    assert share_equal(signed)[1].trajectory.radius == 0  # bit for bit: -0.0 is not 0.0
    empty = jax.tree_util.tree_map(lambda a: a[:0], stacked)
    with pytest.raises(ValueError, match="at least one scenario"):
        share_equal(empty)


def test_share_equal_keeps_the_batch_of_identical_scenarios():
    import jax

    from fatjax import share_equal

    params, static = build(_cfg(), save_every=0)
    stacked = _stacked(params, [1.0, 1.0, 1.0])
    shared, axes = share_equal(stacked)
    batched = [a for a in jax.tree_util.tree_leaves(axes, is_leaf=lambda a: a is None) if a == 0]
    assert batched == [0]  # one leaf keeps the batch axis, so that vmap knows B
    out = jax.vmap(lambda p: rollout(p, static).metrics.mse_task, in_axes=(axes,))(shared)
    assert out.shape == (3,) and len(set(np.asarray(out).tolist())) == 1
