"""The reproduction study through its command line, and the quantisation-kick formula.

The kick is checked against a plain one-sample implementation of the docs/model.md sec. 4 control law
written here (not the package's), fed two measurement histories that differ by one
quantum on one leg.
"""

import json
import math

import jax
import numpy as np
import pytest

import fsmc
from fsmc.app import cli
from fsmc.app import reproduce

ESTIMATORS = ("previous", "dob_function", "dob_robot", "none")
SENSORS = ("quantised", "ideal")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    code = cli.main(["reproduce", "--out", str(out), "--horizon", "0.2", "--key", "3",
                     "--no-progress"])
    return code, out


def test_cli_writes_figures_and_metrics(short_run):
    code, out = short_run
    assert code == 0
    for est in ("dob_robot", "dob_function"):
        for stem in reproduce.FIGURE_NAMES.values():
            png = out / f"{stem}_{est}.png"
            assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    for sensor in SENSORS:
        assert (out / f"comparison_{sensor}.png").stat().st_size > 10_000


def test_metrics_json_has_every_run_with_finite_values(short_run):
    _, out = short_run
    data = json.loads((out / "metrics.json").read_text())
    s = data["settings"]
    assert s["horizon"] == 0.2 and s["key"] == 3 and s["n_steps"] == 2000
    assert s["dtype"] == "float64"
    runs = data["runs"]
    assert sorted((r["estimator"], r["sensor"]) for r in runs) == sorted(
        (e, s) for e in ESTIMATORS for s in SENSORS)
    for r in runs:
        assert r["diverged"] is False
        for name in ("rms_error", "max_error", "rms_force", "chattering", "rms_error_z",
                     "rms_error_rot_AM3", "rms_error_rot_BM2", "wall_time_s"):
            assert math.isfinite(r[name]) and r[name] >= 0, (r["estimator"], name, r[name])
        # RMS over coordinates is the quadratic mean of the per-coordinate RMS
        per = [r[f"rms_error_{c}"] for c in ("z", "rot_AM3", "rot_BM2")]
        assert r["rms_error"] == pytest.approx(math.sqrt(sum(v * v for v in per) / 3), rel=1e-9)
        assert r["max_error"] >= r["rms_error"]
    assert math.isfinite(data["wall_time_s"]) and data["wall_time_s"] > 0
    for sensor in SENSORS:
        d = data["dob_placement"][sensor]
        for name in ("q", "phi", "force", "d_hat"):
            assert math.isfinite(d[f"max_abs_diff_{name}"])


def test_metrics_json_matches_a_direct_simulation(short_run):
    """One run's summary equals fsmc.metrics.summary of the same simulation done by hand."""
    _, out = short_run
    data = json.loads((out / "metrics.json").read_text())
    rec = next(r for r in data["runs"] if (r["estimator"], r["sensor"]) == ("none", "ideal"))
    import jax

    traj = fsmc.simulate(fsmc.paper_plant(), fsmc.paper_gains(), fsmc.paper_scenario(0.2),
                         controller=fsmc.Controller(estimator="none", ideal_sensor=True),
                         key=jax.random.key(3))
    ref = fsmc.metrics.summary(traj)
    for name, v in ref.items():
        assert rec[name] == pytest.approx(v, rel=1e-12, abs=0), name


def test_metrics_md_has_the_table(short_run):
    _, out = short_run
    md = (out / "metrics.md").read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    header = lines[0]
    for col in ("estimator", "sensor", "RMS error", "RMS z", "RMS AM3", "RMS BM2",
                "max error", "RMS force", "chattering"):
        assert col in header
    body = [ln for ln in lines if ln.split("|")[1].strip() in ESTIMATORS]
    assert sorted((ln.split("|")[1].strip(), ln.split("|")[2].strip()) for ln in body) == sorted(
        (e, s) for e in ESTIMATORS for s in SENSORS)
    data = json.loads((out / "metrics.json").read_text())
    rec = next(r for r in data["runs"] if (r["estimator"], r["sensor"]) == ("previous", "quantised"))
    row = next(ln for ln in body if ln.startswith("| previous | quantised"))
    assert float(row.split("|")[3]) == pytest.approx(1e9 * rec["rms_error"], rel=5e-3)
    assert "dob_robot" in md and "dob_function" in md and "q [m]" in md


def test_dob_placements_agree_to_rounding(short_run):
    """docs/model.md sec. 4: with equal g the robot and function DOB are the same law; in float64
    the trajectories differ by rounding only (positions ~1e-6 m, so far below 1e-15 m)."""
    _, out = short_run
    data = json.loads((out / "metrics.json").read_text())
    for sensor in SENSORS:
        d = data["dob_placement"][sensor]
        assert d["max_abs_diff_q"] < 1e-15
        assert d["max_abs_diff_force"] < 1e-9  # forces are O(1-10) N


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "abc", "1e-6"])
def test_bad_horizon_is_rejected_before_simulating(value, tmp_path, capsys, monkeypatch):
    def no_run(*a, **k):
        raise AssertionError("simulation started")

    monkeypatch.setattr(reproduce, "run_reproduction", no_run)
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--out", str(tmp_path / "x"), "--horizon", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--horizon" in err and (value in err or "1e-06" in err), err
    assert not (tmp_path / "x").exists()


def test_bad_key_and_missing_command(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--key", "-4"])
    assert exc.value.code == 2 and "-4" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main([])
    assert exc.value.code == 2


def test_run_reproduction_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="horizon.*-0.5"):
        reproduce.run_reproduction(tmp_path, horizon=-0.5)
    with pytest.raises(ValueError, match="key.*1.5"):
        reproduce.run_reproduction(tmp_path, key=1.5)


# --- quantisation kick against an independent one-sample control law ---------------------

TM = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 0.0, -1.0]])


def _force_one_sample(est, q_m, qd_m, *, qd_m_dob, sigma_prev, u_prev, z, p):
    """docs/model.md sec. 4 steps 1-5 at one sample, zero reference, linear reaching, no saturation."""
    phi, phid = TM @ q_m, TM @ qd_m
    sigma = p["C"] * phi + p["Q"] * phid
    psi = p["D"] * sigma
    if est == "previous":
        u = u_prev - ((sigma - sigma_prev) / p["dt"] + psi) / p["Q"]
    else:
        des = -(p["C"] * phid + psi) / p["Q"]
        if est == "dob_function":
            u = des + (z - p["g"] * (TM @ qd_m_dob))
        elif est == "dob_robot":
            u = des + TM @ ((z - p["g"] * p["mn"] * qd_m_dob) / p["mn"])
        else:
            u = des
    return p["mn"] * np.linalg.solve(TM, u)


@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("leg", [0, 2])
def test_quantisation_kick_matches_a_plain_control_law(estimator, leg):
    rng = np.random.default_rng(leg)
    C, Q, D, g, g_v = (rng.uniform(lo, hi, 3) for lo, hi in
                       ((20, 40), (0.5, 2), (30, 80), (300, 700), (800, 1200)))
    plant = fsmc.paper_plant().replace(mass_nominal=rng.uniform(1000, 2000, 3))
    gains = fsmc.paper_gains().replace(C=C, Q=Q, D=D, g=g, g_v=g_v)
    dt, qs = 1e-4, float(plant.quantum)
    p = dict(C=C, Q=Q, D=D, g=g, dt=dt, mn=np.asarray(plant.mass_nominal))
    # an arbitrary loop state; the step changes only leg `leg`'s measurement at this sample
    q_prev, qd_prev = rng.normal(0, 1e-6, 3), rng.normal(0, 1e-5, 3)
    q_m = q_prev + rng.normal(0, 1e-8, 3)
    a_v = np.exp(-g_v * dt)
    common = dict(sigma_prev=rng.normal(0, 1e-5, 3), u_prev=rng.normal(0, 1e-3, 3),
                  z=rng.normal(0, 1e-3, 3), p=p)

    def force(q_meas):
        qd_meas = a_v * qd_prev + (1 - a_v) * (q_meas - q_prev) / dt  # docs/model.md sec. 2
        return _force_one_sample(estimator, q_meas, qd_meas, qd_m_dob=qd_meas, **common)

    step = np.zeros(3)
    step[leg] = qs
    expected = force(q_m + step) - force(q_m)
    kick = reproduce.quantisation_kick(plant, gains, dt, estimator)
    np.testing.assert_allclose(kick[:, leg], expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())


def test_quantisation_kick_sizes_at_the_paper_gains():
    """Closed form at equal gains: eq. 8 moves the stepped leg's force by
    mn*(C/Q + (1 - a_v)/dt)*(1/dt + D)*quantum, the function DOB by
    mn*((C/Q + g)(1 - a_v)/dt + D*(C/Q + (1 - a_v)/dt))*quantum."""
    plant, gains, dt = fsmc.paper_plant(), fsmc.paper_gains(), 1e-4
    mn, qs, c, d, g = 1e-5 * (2 * np.pi / 0.5e-3) ** 2, 10e-9, 30.0, 50.0, 500.0
    w = (1 - np.exp(-1000.0 * dt)) / dt
    prev = reproduce.quantisation_kick(plant, gains, dt, "previous")
    dob = reproduce.quantisation_kick(plant, gains, dt, "dob_function")
    np.testing.assert_allclose(np.diag(prev), -mn * (c + w) * (1 / dt + d) * qs, rtol=1e-5)
    np.testing.assert_allclose(np.diag(dob), -mn * ((c + g) * w + d * (c + w)) * qs, rtol=1e-5)
    off = ~np.eye(3, dtype=bool)
    assert np.all(np.abs(prev[off]) < 1e-9) and np.all(np.abs(dob[off]) < 1e-9)


def test_a_study_of_another_machine_gets_its_names_and_map(tmp_path):
    """fsmc reproduce on a study of n != 3 axes (it crashed in the figures after simulating):
    per-coordinate metrics named after the machine, figures of n rows; the function-space
    control output is the machine's J @ F."""
    from fsmc import plots

    (tmp_path / "g.toml").write_text("[machine]\nname = 'gantry'\n[scenario]\nhorizon = 0.02\n")
    assert cli.main(["reproduce", str(tmp_path / "g.toml"), "--out", str(tmp_path / "o"),
                     "--no-progress"]) == 0
    res = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert res["settings"]["machine"] == "gantry" and res["settings"]["n"] == 2
    assert {"rms_error_position", "rms_error_skew"} <= set(res["runs"][0])
    assert "RMS skew [nm]" in (tmp_path / "o" / "metrics.md").read_text()
    m = fsmc.machines.get("gantry")
    sc = m.scenario.replace(**{k: np.asarray(getattr(m.scenario, k))[:200]
                               for k in ("q_ref", "qd_ref", "qdd_ref", "f_dis", "f_ref")})
    traj = fsmc.simulate(m.plant, m.gains, sc, controller=m.controller(), key=jax.random.key(0))
    fig = plots.function_error_force(traj, machine=m, stride=1)
    want = np.asarray(traj.force) @ np.asarray(m.function_map.matrix).T
    for i in range(2):  # row i: error (left), control output per sample (right)
        np.testing.assert_allclose(fig.axes[2 * i + 1].lines[0].get_ydata(), want[:, i], rtol=1e-12)
    assert fig.axes[3].get_ylabel() == "skew\nJ F [N]"
    with pytest.raises(ValueError, match="n = 2 axes need its names and role map"):
        plots.function_error_force(traj)
