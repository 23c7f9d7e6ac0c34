"""The benchmark: its NumPy peer against fsmc, and its quick path end to end (no timings
are asserted)."""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np
import pytest

import fsmc
from fsmc.app import bench
from fsmc.app.numpy_peer import numpy_metrics

METRICS = ("rms_error", "max_error", "rms_force", "chattering")


def _signals(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-4
    amp, phase = np.array([2e-6, 1.5e-6, 2.5e-6]), np.array([0.0, 0.7, -1.1])
    w = 2 * np.pi * 3.0
    q = amp * np.sin(w * t[:, None] + phase)
    qd = amp * w * np.cos(w * t[:, None] + phase)
    f_dis = np.repeat(rng.normal(0.0, 2.0, (-(-n // 10), 3)), 10, axis=0)[:n]
    return q, qd, -w * w * q, f_dis


@pytest.mark.parametrize("n_sub", [1, 2])
def test_numpy_peer_matches_fsmc_float64(n_sub):
    n = 400
    q, qd, qdd, f_dis = _signals(n)
    sc = fsmc.Scenario.from_arrays(1e-4, q, qd, qdd, f_dis, n_sub=n_sub,
                                   q0=q[0] + np.array([1e-6, -0.5e-6, 0.3e-6]))
    plant = fsmc.paper_plant()
    gains = fsmc.batch_gains(C=[20.0, 30.0, 55.0], D=[35.0, 50.0, 80.0], g=[300.0, 500.0, 800.0],
                             g_v=[700.0, 1000.0, 1500.0])
    ref = numpy_metrics(plant, gains, sc, f_dis, dtype=np.float64)
    out = fsmc.sweep(plant, gains, sc, controller=fsmc.Controller(estimator="dob_function"),
                     keys=jax.random.split(jax.random.key(0), 1), metrics=METRICS,
                     progress=False)
    for m in METRICS:
        np.testing.assert_allclose(out[m][:, 0], ref[m], rtol=1e-10, err_msg=m)
    assert not ref["diverged"].any()
    # the peer is sensitive to what it models: a 1% nominal-mass error shows
    ref2 = numpy_metrics(plant.replace(mass_nominal=plant.mass_nominal * 1.01), gains, sc,
                               f_dis, dtype=np.float64)
    assert np.max(np.abs(ref2["rms_force"] / ref["rms_force"] - 1)) > 1e-6


@pytest.mark.parametrize("n_axes", [1, 5])
def test_numpy_peer_matches_fsmc_for_other_machines_float64(n_axes):
    """A dense map of n axes, unequal axes and a disturbance on every axis."""
    from fsmc.app.bench_axes import machine_of

    plant, fm, _ = machine_of(n_axes, 10)
    rng = np.random.default_rng(n_axes)
    n = 300
    t = np.arange(n) * 1e-4
    amp = rng.uniform(0.5e-6, 2e-6, n_axes)
    q = np.sin(7.0 * t)[:, None] * amp
    qd, qdd = (7.0 * np.cos(7.0 * t))[:, None] * amp, (-49.0 * np.sin(7.0 * t))[:, None] * amp
    f_dis = rng.normal(0.0, 2.0, (n, n_axes))
    sc = fsmc.Scenario.from_arrays(1e-4, q, qd, qdd, f_dis, n_sub=2)
    gains = fsmc.batch_gains(fsmc.Gains.create(n_axes), C=[20.0, 45.0], D=[35.0, 70.0],
                             g=[300.0, 800.0])
    ref = numpy_metrics(plant, gains, sc, f_dis, dtype=np.float64, matrix=fm.matrix)
    out = fsmc.sweep(plant, gains, sc, controller=fsmc.Controller(function_map=fm),
                     keys=jax.random.split(jax.random.key(0), 1), metrics=METRICS,
                     progress=False)
    for m in METRICS:
        np.testing.assert_allclose(out[m][:, 0], ref[m], rtol=1e-10, err_msg=m)


def test_numpy_peer_on_paper_noise_matches_fsmc():
    plant, gains, sc, ctrl, key = bench.problem(4, 300)
    keys = jax.random.split(key, 1)
    f_dis = bench.scenario_disturbance(sc, keys[0])
    assert np.std(f_dis) > 1.0  # the held white noise of std 2 N is there
    ref = numpy_metrics(plant, gains, sc, f_dis, dtype=np.float64)
    out = fsmc.sweep(plant, gains, sc, controller=ctrl, keys=keys, metrics=METRICS,
                     progress=False)
    for m in METRICS:
        np.testing.assert_allclose(out[m][:, 0], ref[m], rtol=1e-10, err_msg=m)


TINY = dict(
    forward_batch=8, forward_steps=60, numpy_steps=20, repeats=1,
    config_batch=4, config_steps=20, tuner_batch=2,
    grad_batch=2, grad_steps=50,
    memory_batch=2, memory_horizons=(0.002, 0.005), rss=True,
    batch_sizes=(2, 4), batch_steps=30, batch_numpy_steps=10,
    workers=False,  # the fresh processes are tested below, once each
    axes_batch=2, axes_steps=10, real_axis_rows="combined",
    axes=(1, 3),  # n = 2, 6, 12 take the same path (and n = 12 compiles for 13 s); n = 12's
                  # dense-dot map is checked against the NumPy reference in test_reference_n_axes
    compile_steps=(20, 23), compile_repeats=1,  # 23 is prime: no divisor near sqrt(23), padded
)


def test_quick_path_tiny(tmp_path):
    r = bench.run_benchmarks(TINY, out=str(tmp_path))
    f = r["forward"]
    assert f["jax_config_steps_per_s"] > 0 and f["numpy_config_steps_per_s"] > 0
    assert f["numpy_agreement_rms_error"] < 1e-10  # float64 in the test suite
    assert set(r["configurations"]["relative_to_paper"]) >= {"force observer", "nonlinear function map",
                                                           "two-inertia + lag + delay of 2"}
    c = r["configurations"]
    assert c["paper_rate_after_over_before"] > 0
    # each configuration against the geometric mean of the paper rate before and after
    base = c["config_steps_per_s"]["paper (dob_function)"] * c["paper_rate_after_over_before"] ** 0.5
    for name, rel in c["relative_to_paper"].items():
        assert rel == pytest.approx(c["config_steps_per_s"][name] / base, rel=1e-12), name
    for g in r["gradient"].values():
        assert g["reverse_vs_jacfwd_max_rel_diff"] < 1e-8
    assert [row["steps"] for row in r["memory"]["horizons"]] == [20, 50]
    for row in r["memory"]["horizons"]:
        assert row["reverse"]["peak_bytes"] > 0
    assert [row["batch"] for row in r["batch_sizes"]["rows"]] == [2, 4]
    assert set(r["axes"]["rows"]) == {"1", "3"}
    comp = r["compile"]["rows"]
    assert [(c["steps"], c["segment"], c["padded_steps"]) for c in comp] == [(20, 4, 0), (23, 4, 1)]
    for c in comp:
        assert c["forward_seconds"] > 0 and c["reverse_seconds"] > 0 and c["forward_fusions"] > 10
    assert (tmp_path / "throughput.png").stat().st_size > 1000
    assert json.loads((tmp_path / "bench.json").read_text())["dtype"] == "float64"
    table = bench.format_table(r)
    assert "this process / NumPy" in table and "throughput.png" in table


def test_fresh_process_workers():
    """The one-core and two-device forward runs and the RSS run, each in a fresh process."""
    spec = dict(task="forward", batch=4, steps=40, numpy_steps=10, repeats=1)
    one = bench.worker_call(spec, devices=1, cores=1)
    two = bench.worker_call(spec, devices=2)
    assert (one["cores"], one["devices"], two["devices"]) == (1, 1, 2)
    np.testing.assert_allclose(two["rms_error"], one["rms_error"], rtol=1e-12)
    rss = bench.worker_call({"task": "rss", "batch": 2, "steps": 30})
    assert rss["peak_rss_mb"] >= rss["rss_before_run_mb"] > 0


def test_add_parser_registers_bench():
    parser = argparse.ArgumentParser(prog="fsmc")
    sub = parser.add_subparsers(dest="command", required=True)
    bench.add_parser(sub)
    args = parser.parse_args(["bench", "--quick", "--json", "--out", "d"])
    assert (args.quick, args.json, args.out, args.func) == (True, True, "d", bench._run_bench)
    args = parser.parse_args(["bench"])
    assert (args.quick, args.json, args.out) == (False, False, None)
