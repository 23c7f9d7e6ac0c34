"""Identification on records that cannot determine every field, on heavy axes, and on hostile
records and settings: the fit says what it cannot know instead of returning a plausible number.

The records are integrated here in NumPy (RK4 of one rigid axis, eq. 1, zero-order hold on
the force), independently of fsmc's model."""

import json
import math

import numpy as np
import pytest

import fsmc
from fsmc.app import cli
from fsmc.identification.identify import identify, load_identification
from fsmc.identification.records import read_record, record_bytes

DT = 5e-4


def rigid_record(F, *, mass, viscous, coulomb, gravity_load, v_s, q0=0.0, v0=0.0):
    """Positions of one rigid axis driven by the forces ``F`` (N,), RK4 per sample."""
    def acc(v, f):
        return (f - viscous * v - coulomb * math.tanh(v / v_s) - gravity_load) / mass

    q, v, out = q0, v0, []
    for f in F:
        out.append(q)
        k1q, k1v = v, acc(v, f)
        k2q, k2v = v + 0.5 * DT * k1v, acc(v + 0.5 * DT * k1v, f)
        k3q, k3v = v + 0.5 * DT * k2v, acc(v + 0.5 * DT * k2v, f)
        k4q, k4v = v + DT * k3v, acc(v + DT * k3v, f)
        q += DT / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        v += DT / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return np.asarray(out)[:, None]


def axis(**fields):
    base = dict(mass=[2.0], force_limit=1000.0, viscous=10.0, coulomb=1.0, gravity_load=2.0,
                v_s=1e-3)
    return fsmc.Plant.create(**{**base, **fields})


def one_way_record():
    """The axis moves one way only at >= 12 v_s: tanh(v / v_s) = 1 throughout, so the record
    fixes coulomb + gravity_load, not each."""
    t = np.arange(1600) * DT
    v0 = 2e-2
    F = 10.0 * v0 + 3.0 + 0.4 * np.sin(2 * np.pi * 7 * t) + 0.3 * np.sin(2 * np.pi * 23 * t)
    q = rigid_record(F, mass=2.0, viscous=10.0, coulomb=1.0, gravity_load=2.0, v_s=1e-3, v0=v0)
    assert np.min(np.diff(q[:, 0])) / DT > 12e-3
    return {"dt": DT, "q_meas": q, "force": F[:, None]}


def test_a_confounded_pair_is_reported_undetermined_not_precise(tmp_path):
    start = axis(coulomb=[1.3], gravity_load=[1.6], mass=[2.2], viscous=[9.0])
    with pytest.warns(UserWarning, match=r"does not determine coulomb\[1\], gravity_load\[1\]"):
        fit = identify(start, one_way_record(), progress=False)
    assert fit.undetermined == ("coulomb[1]", "gravity_load[1]")
    assert np.isinf(fit.std["coulomb"]).all() and np.isinf(fit.std["gravity_load"]).all()
    # what the record does determine: the mass, the viscous term, and the sum of the two
    np.testing.assert_allclose(fit.plant.mass, [2.0], rtol=1e-3)
    np.testing.assert_allclose(fit.plant.viscous, [10.0], rtol=1e-2)
    np.testing.assert_allclose(fit.plant.coulomb + fit.plant.gravity_load, [3.0], rtol=1e-3)
    assert np.all(np.isfinite(fit.std["mass"])) and fit.std["mass"][0] < 0.01
    # the report keeps it: null in JSON, inf after reading, a note in the fragment
    path = tmp_path / "identify.json"
    path.write_text(json.dumps(fit.report(), allow_nan=False))
    again = load_identification(path)
    assert again.undetermined == fit.undetermined and np.isinf(again.std["coulomb"]).all()
    assert "not determined by the record" in fit.plant_toml()
    assert math.isfinite(fit.mahalanobis(axis()))


def test_an_axis_at_rest_determines_neither_its_mass_nor_its_friction():
    F = np.full(400, 2.0)  # holds the gravity load: no motion
    q = rigid_record(F, mass=2.0, viscous=10.0, coulomb=1.0, gravity_load=2.0, v_s=1e-3)
    with pytest.warns(UserWarning, match="does not determine"):
        fit = identify(axis(gravity_load=[1.5]), {"dt": DT, "q_meas": q, "force": F[:, None]},
                       progress=False)
    assert {"mass[1]", "viscous[1]", "coulomb[1]"} <= set(fit.undetermined)
    for p in ("mass", "viscous", "coulomb"):
        assert np.isinf(fit.std[p]).all(), p


def test_a_heavy_hanging_axis_is_reached_from_a_start_without_its_load():
    """5 kg hanging at 49 N, started at 0 N with the other fields 10-15 % off."""
    t = np.arange(3000) * DT
    F = 49.05 + 30 * np.sin(2 * np.pi * 3 * t) + 10 * np.sin(2 * np.pi * 17 * t)
    truth = dict(mass=5.0, viscous=20.0, coulomb=3.0, gravity_load=49.05, v_s=1e-3)
    q = rigid_record(F, **truth) + np.random.default_rng(0).normal(0.0, 1e-9, (3000, 1))
    start = axis(mass=[5.6], viscous=[23.0], coulomb=[2.6], gravity_load=[0.0])
    fit = identify(start, {"dt": DT, "q_meas": q, "force": F[:, None]}, progress=False)
    assert fit.converged and fit.undetermined == ()
    for p in ("mass", "viscous", "coulomb", "gravity_load"):
        est = float(np.asarray(getattr(fit.plant, p))[0])
        assert abs(est - truth[p]) < max(4 * float(fit.std[p][0]), 1e-6 * truth[p]), (p, est)
        assert abs(est / truth[p] - 1) < 1e-3, (p, est)


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf"), True, "1e-3"])
def test_a_bad_sample_time_is_refused(tmp_path, dt):
    p = tmp_path / "r.csv"
    p.write_text("q1,F1\n0,1\n0,1\n0,1\n")
    with pytest.raises(ValueError, match="dt must be a positive, finite"):
        read_record(p, dt=dt)
    rec = {"dt": dt, "q_meas": np.zeros((40, 1)), "force": np.ones((40, 1))}
    with pytest.raises(ValueError, match=r"data\['dt'\] must be a positive, finite"):
        identify(axis(), rec, progress=False)


def test_non_finite_signals_given_as_arrays_name_the_sample_and_axis():
    q = np.zeros((40, 2))
    q[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"data\['q_meas'\]\[7, 1\] \(sample 7, axis 2\) is nan"):
        identify(axis(mass=[2.0, 2.0]), {"dt": DT, "q_meas": q, "force": np.ones((40, 2))},
                 progress=False)


@pytest.mark.parametrize("kw, match", [
    (dict(n_sub=0), "n_sub must be an integer"), (dict(iterations=1.5), "iterations must be"),
    (dict(segment=float("nan")), "segment must be a positive"),
])
def test_bad_fit_settings_are_refused(kw, match):
    rec = {"dt": DT, "q_meas": np.zeros((40, 1)), "force": np.ones((40, 1))}
    with pytest.raises(ValueError, match=match):
        identify(axis(), rec, progress=False, **kw)


def test_rows_are_the_files_lines_and_a_byte_order_mark_is_not_a_column(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("# a comment\nt,q1,F1\n\n0,0,1\n# another\n1e-4,nan,1\n2e-4,0,1\n")
    with pytest.raises(ValueError, match=r"column 'q1', row 6: \[nan\] is not finite"):
        read_record(p)
    p.write_text("# c\nt,q1,F1\n0,0,1\n1e-4,0,1\n2e-4,0,1\n# c\n4e-4,0,1\n5e-4,0,1\n")
    with pytest.raises(ValueError, match="column 't', row 7: sample times must be equally"):
        read_record(p)
    p.write_bytes(b"\xef\xbb\xbf" + b"t,q1,F1\n0,0,1\n1e-4,0,1\n2e-4,0,1\n")
    rec = read_record(p)
    assert rec["axes"] == 1 and rec["dt"] == pytest.approx(1e-4)
    z = tmp_path / "r.npz"
    q = np.zeros((5, 1))
    q[3, 0] = np.inf
    z.write_bytes(record_bytes({"q_meas": q, "force": np.ones((5, 1))}, 1e-4, "npz"))
    with pytest.raises(ValueError, match=r"column 'q_meas', sample 3 \(from 0\)"):
        read_record(z)


def test_the_command_takes_the_studys_sensor_and_integration_step(tmp_path, monkeypatch):
    from fsmc.app import identify_job

    seen = {}

    def fake(data, out, **kw):
        seen.update(kw)
        return dict(params=["mass"], wall_time_s=0.0, validation_rms_m=[None], files=[],
                    converged=True, undetermined=[])

    monkeypatch.setattr(identify_job, "run_identification", fake)
    study = tmp_path / "s.toml"
    study.write_text("[machine]\nname = 'single_axis'\n[plant]\nload_mass = [1.0]\n"
                     "coupling_stiffness = [2e6]\ncoupling_damping = [100.0]\n"
                     "[controller]\nsensor_location = 'load'\n[scenario]\ndt = 1e-4\nn_sub = 3\n")
    rec = tmp_path / "r.csv"
    rec.write_bytes(record_bytes({"q_meas": np.zeros((20, 1)), "force": np.ones((20, 1))},
                                 2e-4, "csv"))
    assert cli.main(["identify", str(rec), "--start", str(study), "--out", str(tmp_path / "o"),
                     "--no-progress"]) == 0
    assert seen["sensor_location"] == "load"
    assert seen["integration_step"] == pytest.approx(1e-4 / 3) and seen["n_sub"] is None
    assert seen["plant0"].mass.dtype == np.float64  # the study's numbers as written


def test_the_job_replays_with_substeps_of_at_most_the_integration_step(tmp_path, monkeypatch):
    from fsmc.app import identify_job

    seen = {}

    class Stop(Exception):
        pass

    def fake(plant0, record, params, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(identify_job, "identify", fake)
    rec = tmp_path / "r.csv"
    rec.write_bytes(record_bytes({"q_meas": np.zeros((20, 1)), "force": np.ones((20, 1))},
                                 2e-4, "csv"))
    for step, n_sub in ((1e-4 / 3, 6), (2e-4, 1), (7e-5, 3), (1.0, 1)):
        with pytest.raises(Stop):
            identify_job.run_identification(rec, tmp_path / f"o{n_sub}", integration_step=step,
                                            progress=False)
        assert seen["n_sub"] == n_sub, step


def test_the_command_refuses_a_record_before_it_makes_a_folder_and_flags_a_bad_fit(tmp_path, capsys):
    rec = tmp_path / "r.csv"
    rec.write_bytes(record_bytes({"q_meas": np.zeros((30, 1))}, DT, "csv"))
    out = tmp_path / "o"
    with pytest.raises(SystemExit):
        cli.main(["identify", str(rec), "--out", str(out), "--no-progress"])
    assert "open-loop replay needs the recorded axis forces (column F1)" in capsys.readouterr().err
    assert not out.exists()
    F = np.full(400, 2.0)
    q = rigid_record(F, mass=2.0, viscous=10.0, coulomb=1.0, gravity_load=2.0, v_s=1e-3)
    rec.write_bytes(record_bytes({"q_meas": q, "force": F[:, None]}, DT, "csv"))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the command says it once, as its own line
        code = cli.main(["identify", str(rec), "--out", str(out), "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    assert "does not determine mass[1], viscous[1], coulomb[1]" in err
    assert err.count("does not determine") == 1
    report = json.loads((out / "identify.json").read_text())
    assert report["std"]["mass"] == [None] and "mass[1]" in report["undetermined"]
