"""Identification of machines of any number of axes: records of n columns per signal, the fit
through the axis interface, the closed-loop replay with the machine's own map, the job's
files and the figures' rows. The records are simulated here (closed loop, multisine
reference, position noise) from known `Plant.create` plants, so the truth is known."""

from __future__ import annotations

import json
import tomllib

import jax
import numpy as np
import pytest
from scipy import stats

import fsmc
from fsmc.app import identify_job
from fsmc.identification.identify import PARAMS, identify, load_identification
from fsmc.identification.records import read_record, record_bytes
from fsmc.viz import identify_plots

DT = 5e-4
NOISE = 1e-7  # m, position noise of the simulated sensor (no quantiser)


def _multisine(N: int, n: int, rng) -> tuple:
    """A multisine per axis (three tones near 0.9, 2.7, 7.3 Hz, random amplitudes about 1 mm
    and phases) with its exact derivatives, (N, n) each."""
    t = np.arange(N)[:, None] * DT
    q, qd, qdd = (np.zeros((N, n)) for _ in range(3))
    for f0, a0 in ((0.9, 1e-3), (2.7, 5e-4), (7.3, 2.5e-4)):
        a = a0 * rng.uniform(0.5, 1.5, n)
        w = 2 * np.pi * f0 * rng.uniform(0.8, 1.25, n)
        p = rng.uniform(0, 2 * np.pi, n)
        q += a * np.sin(w * t + p)
        qd += a * w * np.cos(w * t + p)
        qdd -= a * w * w * np.sin(w * t + p)
    return q, qd, qdd


def _machine(n: int, seed: int):
    """A stage of n axes unlike the paper's (kg-scale masses, mm travel); the controller
    knows the masses only to 10 %."""
    rng = np.random.default_rng(seed)
    mass = rng.uniform(1.0, 4.0, n)
    return fsmc.Plant.create(mass=mass, mass_nominal=mass * rng.uniform(0.9, 1.1, n),
                             force_limit=500.0, viscous=rng.uniform(5.0, 30.0, n),
                             coulomb=rng.uniform(0.3, 2.0, n), gravity_load=rng.uniform(-3.0, 3.0, n),
                             v_s=1e-3, pos_noise=NOISE)


def _record(truth, function_map, N: int, seed: int, tmp_path, fmt: str = "csv"):
    """Simulate the closed loop on ``truth`` and log it as a user would (a CSV of q1..qn,
    F1..Fn, q_ref1..q_refn), then read it back."""
    n = truth.n
    q, qd, qdd = _multisine(N, n, np.random.default_rng(seed + 1000))
    sc = fsmc.Scenario.from_arrays(DT, q, qd, qdd, np.zeros((N, n)))
    ctrl = fsmc.Controller(function_map=function_map)
    traj = fsmc.simulate(truth, fsmc.Gains.create(n), sc, controller=ctrl, key=jax.random.key(seed))
    assert not bool(traj.diverged)
    path = tmp_path / f"run{n}.{fmt}"
    path.write_bytes(record_bytes({"q_meas": traj.q_meas, "force": traj.force, "q_ref": q,
                                   "qd_ref": qd, "qdd_ref": qdd}, DT, fmt))
    return path, ctrl


def _start(truth, seed: int, spread: float = 0.2):
    """The truth moved 10-20 % (either sign) in every fitted field of every axis."""
    rng = np.random.default_rng(seed)
    n = truth.n
    off = lambda: rng.choice([-1.0, 1.0], n) * rng.uniform(0.5 * spread, spread, n)
    fields = {p: np.asarray(getattr(truth, p)) * (1 + off()) for p in ("mass", "viscous", "coulomb")}
    g = np.asarray(truth.gravity_load)
    fields["gravity_load"] = g + off() * np.maximum(np.abs(g), 0.5)
    return truth.replace(**fields)


def _check_recovery(est_plant, std, truth, start, *, sigmas=4.5):
    """Every fitted field of every axis within ``sigmas`` of its reported standard error of
    the truth, to tight relative tolerances, the errors far below the start's."""
    rel = {"mass": 1e-3, "viscous": 2e-2, "coulomb": 3e-3, "gravity_load": 1e-2}
    for p in PARAMS:
        est, true, s = (np.asarray(getattr(est_plant, p)), np.asarray(getattr(truth, p)),
                        np.asarray(std[p]))
        assert est.shape == true.shape == s.shape == (truth.n,), p
        z = (est - true) / s
        assert np.all(np.abs(z) < sigmas), (p, z)
        size = np.maximum(np.abs(true), 0.5) if p == "gravity_load" else np.abs(true)
        np.testing.assert_array_less(np.abs(est - true) / size, rel[p], err_msg=p)
        start_err = np.abs(np.asarray(getattr(start, p)) - true) / size
        assert np.all(start_err > 0.05) and np.all(np.abs(est - true) / size < 0.1 * start_err), p


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    """A six-axis stage under a random full-rank function map, 0.6 s recorded."""
    tmp = tmp_path_factory.mktemp("six")
    truth = _machine(6, 6)
    J = np.eye(6) + 0.25 * np.random.default_rng(60).normal(size=(6, 6))
    path, _ = _record(truth, fsmc.FunctionMap.linear(J), 1200, 6, tmp)
    return truth, read_record(path)


def test_six_axes_recover_the_truth_within_their_errors(six):
    truth, rec = six
    assert rec["axes"] == 6 and rec["q_meas"].shape == (1200, 6) and rec["force"].shape == (1200, 6)
    start = _start(truth, 106)
    fit = identify(start, rec, progress=False)
    assert fit.converged and fit.n == 6 and fit.samples == (900, 300)
    _check_recovery(fit.plant, fit.std, truth, start)
    # the 24 fitted numbers jointly: the truth inside the 99.9 % confidence region
    d2 = fit.mahalanobis(truth)
    assert d2 < stats.chi2.ppf(0.999, 4 * 6), d2
    assert fit.covariance.shape == (24, 24)
    # the held-out residual is the sensor's noise, per axis
    assert fit.validation_rms.shape == (6,)
    np.testing.assert_allclose(fit.validation_rms, NOISE, rtol=0.15)
    # the fragment for a study lists six values per axis field; the report reloads
    frag = tomllib.loads(fit.plant_toml())["plant"]
    for f, sp in fsmc.Plant.specs().items():
        assert np.shape(frag[f]) == ((6,) if sp.per_axis else ()), f
    np.testing.assert_allclose(frag["mass"], np.asarray(fit.plant.mass), rtol=1e-15)
    report = json.loads(json.dumps(fit.report(), allow_nan=False))
    assert report["axes"] == 6 and len(report["estimate"]["coulomb"]) == 6


def test_a_record_of_another_width_than_the_plant_is_refused(six):
    truth, rec = six
    with pytest.raises(ValueError, match=r"shape \(1200, 6\).* n = 2 axes needs \(1200, 2\)"):
        identify(fsmc.Plant.create(mass=[1.0, 2.0], force_limit=10.0), rec, ("mass",),
                 progress=False)


@pytest.fixture(scope="module")
def one(tmp_path_factory):
    """A one-axis stage, 0.6 s recorded (NPZ)."""
    truth = _machine(1, 1)
    path, ctrl = _record(truth, fsmc.FunctionMap.identity(1), 1200, 1,
                         tmp_path_factory.mktemp("one"), fmt="npz")
    return truth, path, ctrl


def test_one_axis_through_the_job(one, tmp_path):
    """``fsmc identify``'s job on a one-axis record: the fit recovers the truth, the
    plant.toml has arrays of length 1, one figure row, and the report reloads."""
    truth, path, _ = one
    start = _start(truth, 101)
    out = tmp_path / "out"
    report = identify_job.run_identification(path, out, plant0=start, progress=False,
                                             names=("x",))
    assert report["axes"] == 1 and report["converged"]
    fit = load_identification(out / "identify.json")
    _check_recovery(fit.plant, fit.std, truth, start)
    frag = tomllib.loads((out / "plant.toml").read_text())["plant"]
    assert np.shape(frag["mass"]) == (1,) and np.shape(frag["gravity_load"]) == (1,)
    for f in identify_job.FILES:
        assert (out / f).stat().st_size > 0, f
    with pytest.raises(ValueError, match="the record has n = 1 axes, but plant0 has n = 6"):
        identify_job.run_identification(path, tmp_path / "x", plant0=_machine(6, 6))
    with pytest.raises(ValueError, match="names has 2 entries"):
        identify_job.run_identification(path, tmp_path / "x", plant0=start, names=("x", "y"))


@pytest.mark.slow
def test_closed_loop_replay_with_the_machines_map(one):
    """The closed-loop replay of a one-axis record with the recorded controller (its map for
    n = 1) recovers the mass; the default controller's map (eq. 26, three legs) is refused
    before anything compiles, naming both sizes."""
    truth, path, ctrl = one
    rec = read_record(path)
    start = truth.replace(mass=_start(truth, 102).mass)
    cl = identify(start, rec, ("mass",), mode="closed_loop", holdout=0.2, gains=fsmc.Gains.create(1),
                  controller=ctrl, progress=False)
    est, true = np.asarray(cl.plant.mass), np.asarray(truth.mass)
    np.testing.assert_array_less(np.abs(est / true - 1), 0.01)
    assert np.all(np.abs(est - true) < 4.5 * cl.std["mass"])
    assert np.all(np.abs(np.asarray(start.mass) / true - 1) > 0.09)
    with pytest.raises(ValueError, match=r"function map is \(3, 3\) but the plant has n = 1"):
        identify(start, rec, ("mass",), mode="closed_loop", gains=fsmc.Gains.create(1),
                 controller=fsmc.Controller(), progress=False)
    with pytest.raises(ValueError, match=r"\(column q_ref1\)"):
        identify(start, {k: v for k, v in rec.items() if k != "q_ref"}, ("mass",),
                 mode="closed_loop", gains=fsmc.Gains.create(1), controller=ctrl, progress=False)


# --- records of any n -------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 6])
def test_records_of_n_axes_round_trip(tmp_path, n):
    rng = np.random.default_rng(n)
    sig = {"q_meas": rng.normal(size=(7, n)), "force": rng.normal(size=(7, n)),
           "f_dis": rng.normal(size=(7, n))}
    for fmt in ("csv", "npz"):
        p = tmp_path / f"r.{fmt}"
        p.write_bytes(record_bytes(sig, 1e-3, fmt))
        rec = read_record(p)
        assert rec["axes"] == n and rec["n"] == 7 and rec["dt"] == pytest.approx(1e-3)
        for k in sig:
            np.testing.assert_array_equal(rec[k], sig[k])
    header = (tmp_path / "r.csv").read_text().splitlines()[1].split(",")
    assert header[:n + 2] == ["t"] + [f"q{i}" for i in range(1, n + 1)] + ["F1"]


@pytest.mark.parametrize("header, match", [
    ("t,q1,q2,q3,F1,F2", r"different numbers of axes: q1..q3 \(3\), F1..F2 \(2\)"),
    ("t,q1,q2,F1,F2,F3", r"different numbers of axes: q1..q2 \(2\), F1..F3 \(3\)"),
    ("t,q1,F1,q_ref1,q_ref2", r"different numbers of axes: q1 \(1\), F1 \(1\), q_ref1..q_ref2 \(2\)"),
    ("t,q1,q3,F1,F2,F3", r"column 'q2' is missing \(q1..q3 go together\)"),
    ("t,q1,q2,q0,F1,F2", "unknown column 'q0'"),
])
def test_records_with_mismatched_groups_are_refused(tmp_path, header, match):
    p = tmp_path / "bad.csv"
    p.write_text(header + "\n" + "\n".join(",".join(["0"] * len(header.split(","))) for _ in range(3)) + "\n")
    with pytest.raises(ValueError, match=match):
        read_record(p)


def test_npz_arrays_and_columns_must_agree(tmp_path):
    np.savez(tmp_path / "a.npz", t=np.arange(5) * 1e-3, q_meas=np.zeros((5, 4)), F1=np.ones(5),
             F2=np.ones(5))
    with pytest.raises(ValueError, match=r"q_meas \(4\), F1..F2 \(2\)"):
        read_record(tmp_path / "a.npz")
    with pytest.raises(ValueError, match="different numbers of axes"):
        record_bytes({"q_meas": np.zeros((5, 4)), "force": np.zeros((5, 2))}, 1e-3, "csv")


def test_figures_have_one_labelled_row_per_axis():
    t = np.arange(50) * 1e-3
    q = np.random.default_rng(0).normal(size=(50, 6)) * 1e-6
    fig = identify_plots.fit(t, q, q + 1e-8, names=[f"joint {i}" for i in range(6)], split=0.03)
    axes = [a for a in fig.axes]
    assert len(axes) == 6 and axes[5].get_ylabel() == "joint 5 [\u00b5m]"
    fig = identify_plots.residuals(t, q[:, :1], quantum=1e-8)
    assert len(fig.axes) == 1 and fig.axes[0].get_ylabel() == "axis 1 [nm]"
    with pytest.raises(ValueError, match="names has 2 entries"):
        identify_plots.fit(t, q, q, names=("a", "b"))


@pytest.mark.parametrize("argv, match", [(["--params", "foo"], "params must name distinct"),
                                         (["--holdout", "1.5"], "holdout must be in"),
                                         (["--holdout", "nan"], "holdout must be in")])
def test_identify_settings_are_refused_before_the_output_folder(argv, match, tmp_path, capsys):
    from fsmc.app import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["identify", *argv, "--out", str(tmp_path / "out"), "--no-progress"])
    assert e.value.code == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
