"""Your own machine: identification against a known truth, recorded-data files, reference
helpers, studies that describe any system, and results that reload."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import fsmc
from fsmc.app import cli
from fsmc.app import examples
from fsmc.model import references
from fsmc.studies import study as fstudy
from fsmc.identification.records import read_record, record_bytes
from fsmc.identification.identify import identify, load_identification
from fsmc.tuning.result import TuneResult, load_gains, load_result, save_gains

TRUTH = fsmc.paper_plant().replace(**examples.TRUE_PLANT)


@pytest.fixture(scope="module")
def fit():
    return identify(fsmc.paper_plant(), read_record(examples.example_path()), progress=False)


def test_identification_recovers_the_shipped_stage(fit):
    """The shipped record (10 nm quantiser, 2 nm noise) of a stage that is not the paper
    plant: masses to 1 %, friction and gravity load to 5 %, and the truth inside the fit's
    99 % confidence region (chi-squared with 12 degrees of freedom)."""
    tol = {"mass": 0.01, "viscous": 0.05, "coulomb": 0.05, "gravity_load": 0.05}
    start = fsmc.paper_plant()
    for p, t in tol.items():
        est, true = np.asarray(getattr(fit.plant, p)), np.asarray(getattr(TRUTH, p))
        np.testing.assert_array_less(np.abs(est / true - 1), t, err_msg=p)
        # and the start was far enough away for this to mean something
        assert np.max(np.abs(np.asarray(getattr(start, p)) / true - 1)) > 0.07, p
    d2 = fit.mahalanobis(TRUTH)
    assert d2 < stats.chi2.ppf(0.99, 12), d2
    # the residual is the sensor's noise: quantisation q/sqrt(12) and 2 nm, nothing else
    floor = math.sqrt(1e-8**2 / 12 + 2e-9**2)
    np.testing.assert_allclose(fit.validation_rms, floor, rtol=0.05)
    assert fit.converged and fit.samples == (7500, 2500)


def test_a_wrong_model_shows_in_the_residual_and_the_coverage(fit):
    """The check can fail: with the Coulomb level pinned 20 % off, the fit is worse."""
    pinned = identify(fsmc.paper_plant().replace(coulomb=TRUTH.coulomb * 1.2),
                      read_record(examples.example_path()), ("mass", "viscous", "gravity_load"),
                      progress=False)
    assert np.all(pinned.validation_rms > 3 * fit.validation_rms)


def test_shipped_record_is_the_generator_output():
    shipped = read_record(examples.example_path())
    fresh = examples.example_record()
    for k in ("q_meas", "force", "q_ref"):
        np.testing.assert_allclose(shipped[k], fresh[k], rtol=1e-9, atol=1e-15, err_msg=k)


def test_identification_report_and_fragment_reload(fit, tmp_path):
    (tmp_path / "identify.json").write_text(json.dumps(fit.report(), allow_nan=False))
    again = load_identification(tmp_path / "identify.json")
    for p in fit.params:
        np.testing.assert_array_equal(np.asarray(getattr(again.plant, p)), np.asarray(getattr(fit.plant, p)))
        np.testing.assert_array_equal(again.std[p], fit.std[p])
    (tmp_path / "plant.toml").write_text(fit.plant_toml())
    (tmp_path / "s.toml").write_text('[plant]\nfile = "plant.toml"\nspread = 0.0\n'
                                     '[scenario]\nhorizon = 0.01\n')
    st = fstudy.load(tmp_path / "s.toml")
    np.testing.assert_allclose(np.asarray(st.plant().mass), np.asarray(fit.plant.mass), rtol=1e-15)


def test_closed_loop_replay_recovers_the_masses():
    rec = examples.example_record(0.3)
    cl = identify(fsmc.paper_plant(), rec, ("mass",), mode="closed_loop", holdout=0.2,
                  gains=fsmc.paper_gains(), controller=fsmc.Controller(), progress=False)
    np.testing.assert_array_less(np.abs(np.asarray(cl.plant.mass) / np.asarray(TRUTH.mass) - 1), 0.01)


@pytest.mark.parametrize("text, match", [
    ("t,q1,q3\n0,1,2\n", r"'q2' is missing \(q1..q3 go together\)"),
    ("t,q1,q2,q3,F1,F2\n0,0,0,0,1,1\n", r"different numbers of axes: q1..q3 \(3\), F1..F2 \(2\)"),
    ("t,q1,q2\n0,1,2\n", "1 rows; a record needs at least 3 samples"),
    ("t,q1,q2,q3,F1,F2,F3\n0,0,0,0,1,1,1\n1e-4,0,x,0,1,1,1\n2e-4,0,0,0,1,1,1\n",
     "column 'q2', row 3: 'x' is not a number"),
    ("t,q1,q2,q3\n0,0,0,0\n1e-4,0,0,0\n3e-4,0,0,0\n4e-4,0,0,0\n", "row 4: sample times must be equally"),
    ("t,q1,q2,q3,z\n0,0,0,0,1\n1e-4,0,0,0,1\n2e-4,0,0,0,1\n", "unknown column 'z'"),
    ("t,q1,q2,q3\n0,0,0,0\n1e-4,0,0\n", "row 3 has 3 values"),
    ("t,q1,q2,q3\n0,0,0,nan\n1e-4,0,0,0\n2e-4,0,0,0\n", "column 'q3', row 2"),
    ("a,b\n", "no known signal"),
])
def test_bad_records_name_the_column_and_row(tmp_path, text, match):
    p = tmp_path / "run.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_record(p)


def test_records_round_trip_csv_and_npz(tmp_path):
    rng = np.random.default_rng(0)
    sig = {"q_meas": rng.normal(size=(20, 3)), "force": rng.normal(size=(20, 3))}
    for fmt in ("csv", "npz"):
        p = tmp_path / f"r.{fmt}"
        p.write_bytes(record_bytes(sig, 2e-4, fmt))
        rec = read_record(p)
        assert rec["dt"] == pytest.approx(2e-4) and rec["n"] == 20
        for k in sig:
            np.testing.assert_array_equal(rec[k], sig[k])
    np.savez(tmp_path / "a.npz", q_meas=np.zeros(5))
    with pytest.raises(ValueError, match=r"'q_meas' must have shape \(N, n\)"):
        read_record(tmp_path / "a.npz", dt=1e-4)
    np.savez(tmp_path / "b.npz", q_meas=np.zeros((5, 2)))
    assert read_record(tmp_path / "b.npz", dt=1e-4)["axes"] == 2


def test_references_have_their_exact_derivatives():
    dt = 1e-5
    for ref in (references.sine(0.05, dt, [1e-6, 2e-6, 3e-6], 40.0, [0.0, 0.5, 1.0]),
                references.multisine(0.05, dt, [1e-6, 5e-7], [20.0, 90.0]),
                references.min_jerk(0.05, dt, start=0.0, end=[1e-6, -2e-6, 0.5e-6], duration=0.03,
                                    t0=0.01)):
        for x, xd in ((ref.q, ref.qd), (ref.qd, ref.qdd)):
            fd = np.gradient(x, dt, axis=0)[2:-2]
            assert np.max(np.abs(fd - xd[2:-2])) < 1e-3 * np.max(np.abs(xd))
    ramp = references.ramp(0.05, dt, 1e-4, start=0.01, stop=0.03)
    inside = slice(1005, 2995)  # away from the ramp's two kinks
    np.testing.assert_allclose(np.gradient(ramp.q, dt, axis=0)[inside], ramp.qd[inside], rtol=1e-9)
    np.testing.assert_allclose(ramp.q[-1], 2e-6, rtol=1e-12)
    mj = references.min_jerk(0.05, dt, start=1e-6, end=3e-6, duration=0.02, t0=0.01)
    np.testing.assert_allclose(mj.q[0], 1e-6)
    np.testing.assert_allclose(mj.q[-1], 3e-6)
    np.testing.assert_allclose(mj.qd[[0, -1]], 0.0, atol=1e-15)
    st = references.step(0.01, 1e-4, [1e-6, 0, 0], time=0.005)
    assert st.q[49, 0] == 0.0 and st.q[50, 0] == 1e-6
    assert references.sine(0.01, 1e-4, [1.0, 2.0]).q.shape == (100, 2)  # two axes
    with pytest.raises(ValueError, match="amplitude must be a finite number or 3 of them"):
        references.sine(0.01, 1e-4, [1.0, 2.0], n=3)
    with pytest.raises(ValueError, match="horizon"):
        references.sine(1.5e-4, 1e-4)


def test_from_reference_finite_differences_match_exact():
    ref = references.sine(0.02, 1e-4, 2e-6, 30.0)
    exact = fsmc.Scenario.from_reference(ref, 1e-4)
    fd = fsmc.Scenario.from_reference(ref.q, 1e-4)
    np.testing.assert_allclose(np.asarray(fd.qd_ref), np.asarray(exact.qd_ref), rtol=0, atol=2e-9)
    np.testing.assert_array_equal(np.asarray(exact.qdd_ref), ref.qdd)


# --- studies that describe any system --------------------------------------------------------

def _study(tmp_path, text, name="s.toml", **over):
    p = tmp_path / name
    p.write_text(text)
    return fstudy.load(p, **over)


GOOD = '''
[plant]
mass = [900.0, 1000.0, 1100.0]
coulomb = 3.0
quantum = 2e-8
spread = 0.2
[controller]
estimator = "dob_robot"
function_map = [[1, 1, 1], [1, -1, 0], [0, 1, -1]]
dob_discretisation = "exact"
[scenario]
dt = 2e-4
horizon = 0.02
q0 = [1e-6, 0.0, 0.0]
force_reference = [1.0, 0.0, 0.0]
[scenario.reference]
kind = "min_jerk"
start = 0.0
end = [2e-6, 1e-6, 0.0]
duration = 0.01
[[scenario.disturbance]]
kind = "white"
std = [0.5, 1.0, 1.5]
hold_time = 6e-4
[[scenario.disturbance]]
kind = "step"
magnitude = 2.0
time = 0.01
space = "function"
[environment]
position = 5e-6
stiffness = 1e5
damping = 10.0
mode = "smooth"
width = 1e-8
[gains]
C = 40.0
g = [600, 500, 400]
[tune]
steps = 2
'''


def test_a_study_describes_another_machine(tmp_path):
    st = _study(tmp_path, GOOD)
    p, sc, ctrl, env, g = st.plant(), st.scenario(), st.controller(), st.environment(), st.gains0()
    np.testing.assert_allclose(np.asarray(p.mass), [900.0, 1000.0, 1100.0])
    assert float(p.quantum) == 2e-8 and st.spread == 0.2
    assert ctrl.estimator == "dob_robot" and ctrl.dob_discretisation == "exact"
    assert ctrl.function_map.matrix[2] == (0.0, 1.0, -1.0)
    assert sc.n_steps == 100 and sc.dis_hold == 3 and float(sc.dt) == 2e-4
    np.testing.assert_allclose(np.asarray(sc.q_ref[-1]), [2e-6, 1e-6, 0.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.dis_mix), np.diag([0.5, 1.0, 1.5]))
    step = np.asarray(fsmc.function_disturbance(p, jnp.asarray([2.0, 2.0, 2.0]), ctrl.function_map))
    np.testing.assert_allclose(np.asarray(sc.f_dis[50]), step, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.f_dis[49]), 0.0)
    assert env.mode == "smooth" and float(env.stiffness[0]) == 1e5
    assert float(g.C[0]) == 40.0 and float(g.g[2]) == 400.0 and float(g.D[0]) == 50.0
    traj = fsmc.simulate(p, g, sc, controller=ctrl, environment=env)
    assert not bool(traj.diverged)
    # the same machine through the tuner and the sweep (tiny sizes)
    kw = {**st.tune_kwargs(progress=False), "simulations": 150, "ensemble": 2, "holdout": 2}
    res = fsmc.tune(**kw)
    assert 0 < res.simulations <= 150 and np.isfinite(res.holdout_after["rms_error"])
    code = cli.main(["sweep", str(tmp_path / "s.toml"), "--grid", "C=10:100:2", "--grid",
                     "D=10:100:2", "--keys", "1", "--out", str(tmp_path / "sweep"), "--no-progress"])
    assert code == 0 and (tmp_path / "sweep" / "sweep.json").stat().st_size > 0


@pytest.mark.parametrize("text, match", [
    ("[plant]\nmass = -1.0\n", "plant.mass must be > 0"),
    ("[plant]\nmas = 1.0\n", "unknown key plant.mas"),
    ("[plant]\nmass = [1.0, 2.0]\n", "plant.mass lists 2 masses but the machine 'paper' has 3"),
    ("[plant]\nspread = 1.0\n", "plant.spread must be < 1"),
    ("[plant]\nfile = 'nope.toml'\n", "plant.file: file .* does not exist"),
    ("[controller]\nfunction_map = [[1, 1, 1], [1, 1, 1], [1, 0, -1]]\n", "has rank 2"),
    ("[controller]\nestimator = 'kalman'\n", "controller.estimator"),
    ("[controller]\ncolour = 1\n", "unknown key controller.colour"),
    ("[scenario]\nhorizon = 1.5e-4\n", "scenario.horizon"),
    ("[scenario]\ndt = 0\n", "scenario.dt must be > 0"),
    ("[scenario.reference]\nkind = 'spline'\n", "reference.kind must be one of"),
    ("[scenario.reference]\nkind = 'sine'\nspeed = 1.0\n", "unknown key scenario.reference.speed"),
    ("[scenario.reference]\nkind = 'min_jerk'\nduration = -1.0\n", "duration"),
    ("[scenario.reference]\nkind = 'file'\npath = 'x.csv'\n", "does not exist"),
    ("[[scenario.disturbance]]\nkind = 'white'\nhold_time = 1.5e-4\n", "whole number"),
    ("[[scenario.disturbance]]\nkind = 'white'\n[[scenario.disturbance]]\nkind = 'white'\n", "only one white"),
    ("[[scenario.disturbance]]\nkind = 'pink'\n", r"disturbance\[0\].kind must be one of"),
    ("[[scenario.disturbance]]\nkind = 'step'\nspace = 'joint'\n", "space must be one of"),
    ("[environment]\nstiffness = -1.0\n", "environment.stiffness must be >= 0"),
    ("[environment]\nmode = 'soft'\n", "environment.mode"),
    ("[gains]\nC = 0.0\n", "gains.C must be > 0"),
    ("[gains]\nalpha = 1.0\n", "gains.alpha must be < 1"),
    ("[gains]\nfile = 'missing.json'\n", "gains.file: file"),
    ("[gains]\nK = 1.0\n", "unknown key gains.K"),
])
def test_bad_system_tables_are_named(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        _study(tmp_path, text + "[tune]\nsteps = 1\n")


def test_gains_start_from_a_saved_file(tmp_path):
    save_gains(fsmc.paper_gains(C=77.0, D=[10.0, 20.0, 30.0]), tmp_path / "g.json")
    st = _study(tmp_path, '[gains]\nfile = "g.json"\nQ = 2.0\n')
    assert float(st.gains0().C[0]) == 77.0 and float(st.gains0().D[2]) == 30.0
    assert float(st.gains0().Q[1]) == 2.0


@pytest.mark.parametrize("name", fsmc.machines.names())
def test_saved_gains_of_every_machine_reload_with_its_number_of_coordinates(tmp_path, name):
    """A machine of one axis writes lists of one entry; they read back as n = 1, not as the
    paper's three coordinates (which broke tune, export and studies on such a machine)."""
    gains = fsmc.machines.get(name).gains
    for path in (save_gains(gains, tmp_path / "g.json"),
                 TuneResult(gains=gains, history=np.array([1.0]),
                            history_simulations=np.array([10]), gains_history={},
                            holdout_before={"rms_error": 2.0}, holdout_after={"rms_error": 1.0},
                            simulations=10, params=("C",),
                            selected=(), stages=[], warnings=()).save(tmp_path / "r.json")):
        again = load_gains(path)
        assert again.n == gains.n
        for field in ("C", "D", "g", "Gamma", "K_f"):
            np.testing.assert_array_equal(np.asarray(getattr(again, field)),
                                          np.asarray(getattr(gains, field)))


def test_results_save_and_reload_to_equal_objects(tmp_path):
    res = TuneResult(gains=fsmc.paper_gains(C=41.0), history=np.array([1.0, 0.5]),
                     history_simulations=np.array([60, 120]), gains_history={"C": np.ones((2, 3))},
                     holdout_before={"rms_error": 2e-8}, holdout_after={"rms_error": 1e-8},
                     simulations=120, params=("C",), selected=("polyak",),
                     stages=[{"stage": "cma", "simulations": 60}], warnings=("a warning",))
    path = res.save(tmp_path / "r.json")
    assert json.loads(path.read_text())["format"] == "fsmc.TuneResult/2"
    again = load_result(path)
    assert again == res and again.selected == ("polyak",) and again.warnings == ("a warning",)
    np.testing.assert_array_equal(np.asarray(load_gains(path).C), np.asarray(res.gains.C))
    path.write_text(path.read_text().replace('"simulations": 120', '"simulations": -1'))
    with pytest.raises(ValueError, match="simulations"):
        load_result(path)
    (tmp_path / "x.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="no gains found"):
        load_gains(tmp_path / "x.json")


def _fields(g):
    return {f: np.asarray(getattr(g, f)).tolist() for f in g.specs()}


def test_a_study_file_gives_its_machines_gains_under_its_table(tmp_path):
    """`load_gains` of a study is the study's start gains: its machine's gains (here the
    bilateral pair's and the Stewart platform's, from the catalogue) with the [gains] table
    applied, not the paper's defaults; a study without a table gives its machine's gains. The
    same holds for a study named by another study's ``[gains] file``."""
    pair = fsmc.machines.get("bilateral").gains
    p = tmp_path / "pair.toml"
    p.write_text('[machine]\nname = "bilateral"\n[gains]\nC = [300.0, 300.0]\nK_f = [0.0, 4.0]\n')
    assert _fields(load_gains(p)) == _fields(pair.replace(C=[300.0, 300.0], K_f=[0.0, 4.0]))
    (tmp_path / "bare.toml").write_text('[machine]\nname = "stewart"\n')
    assert _fields(load_gains(tmp_path / "bare.toml")) == _fields(fsmc.machines.get("stewart").gains)
    (tmp_path / "on_top.toml").write_text('[machine]\nname = "bilateral"\n'
                                          '[gains]\nfile = "pair.toml"\nD = 700.0\n')
    assert _fields(load_gains(tmp_path / "on_top.toml")) == _fields(
        pair.replace(C=[300.0, 300.0], K_f=[0.0, 4.0], D=[700.0, 700.0]))


def test_gains_files_in_a_cycle_or_without_gains_are_refused(tmp_path):
    (tmp_path / "self.toml").write_text('[gains]\nfile = "self.toml"\nC = 40.0\n')
    with pytest.raises(ValueError, match=r"self.toml: the gains files refer to each other in a cycle"):
        load_gains(tmp_path / "self.toml")
    (tmp_path / "a.toml").write_text('file = "b.toml"\n')
    (tmp_path / "b.toml").write_text('file = "a.toml"\nC = 40.0\n')
    with pytest.raises(ValueError, match=r"in a cycle \(.*a.toml -> .*b.toml -> .*a.toml\)"):
        load_gains(tmp_path / "a.toml")
    (tmp_path / "st.toml").write_text('[machine]\nname = "paper"\n[gains]\nfile = "st.toml"\n')
    with pytest.raises(ValueError, match=r"in a cycle"):
        fstudy.load(tmp_path / "st.toml")
    (tmp_path / "empty.toml").write_text("")
    (tmp_path / "empty.json").write_text("{}")
    with pytest.raises(ValueError, match=r"empty.toml: no gains in the file"):
        load_gains(tmp_path / "empty.toml")
    with pytest.raises(ValueError, match=r"empty.json: no gains found"):
        load_gains(tmp_path / "empty.json")
    (tmp_path / "old.json").write_text('{"format": "fsmc.TuneResult/1", "gains": {"C": [1, 1, 1]}}')
    with pytest.raises(ValueError, match=r"format 'fsmc.TuneResult/1' is not one this version reads"):
        load_gains(tmp_path / "old.json")


def test_analyze_reads_a_saved_result_as_one_set_named_after_the_file(tmp_path):
    from fsmc.app import analyze

    res = TuneResult(gains=fsmc.paper_gains(C=41.0), history=np.array([1.0]),
                     history_simulations=np.array([10]), gains_history={},
                     holdout_before={"rms_error": 2.0}, holdout_after={"rms_error": 1.0},
                     simulations=10, params=("C",), selected=(), stages=[], warnings=())
    sets = analyze.load_gains(res.save(tmp_path / "tuned.json"), 3)
    assert list(sets) == ["tuned"] and _fields(sets["tuned"]) == _fields(res.gains)
    (tmp_path / "pair.toml").write_text('[machine]\nname = "bilateral"\n')
    with pytest.raises(ValueError, match=r"pair.toml: the gains have n = 2 coordinates but the machine has n = 3 axes"):
        analyze.load_gains(tmp_path / "pair.toml", 3)


def test_a_gains_file_of_numbers_broadcasts_to_the_machines_coordinates(tmp_path):
    """Numbers only: each applies to every coordinate of the machine it is loaded for (as in
    a study's own [gains] table); lists keep their own n, checked against the machine's."""
    (tmp_path / "scalar.toml").write_text("C = 40.0\nD = 60.0\n")
    g = fsmc.load_gains(tmp_path / "scalar.toml", 2)
    np.testing.assert_array_equal(np.asarray(g.C), [40.0, 40.0])
    np.testing.assert_array_equal(np.asarray(g.D), [60.0, 60.0])
    assert fsmc.load_gains(tmp_path / "scalar.toml").n == 3  # no machine given: the paper's
    (tmp_path / "s.toml").write_text("[machine]\nname = 'gantry'\n[gains]\nfile = 'scalar.toml'\n")
    np.testing.assert_array_equal(np.asarray(fstudy.load(tmp_path / "s.toml").gains0().C), [40.0, 40.0])
    (tmp_path / "lists.toml").write_text("C = [40.0, 41.0, 42.0]\n")
    with pytest.raises(ValueError, match="the gains have n = 3 coordinates but the machine has n = 2"):
        fsmc.load_gains(tmp_path / "lists.toml", 2)
