"""The catalogue of machines and studies of machines other than the paper's."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

import fsmc
from fsmc.app import cli
from fsmc.machines import stewart
from fsmc.studies import study

SIX_AXIS = Path(__file__).resolve().parents[1] / "tuning" / "six_axis.toml"


def test_catalogue_lists_and_refuses_by_name():
    assert fsmc.machines.names() == ("paper", "single_axis", "gantry", "stewart", "bilateral")
    with pytest.raises(ValueError, match=r"no machine 'hexapod'.*paper, single_axis, gantry, stewart, bilateral"):
        fsmc.machines.get("hexapod")


def test_paper_machine_is_the_papers_records():
    m = fsmc.machines.get("paper")
    for rec, ref in ((m.plant, fsmc.paper_plant()), (m.gains, fsmc.paper_gains())):
        for f in rec.specs():
            np.testing.assert_array_equal(np.asarray(getattr(rec, f)), np.asarray(getattr(ref, f)))
    assert m.function_map == fsmc.FunctionMap.linear(fsmc.EQ26)
    assert m.coordinate_names == ("z", "rot_AM3", "rot_BM2")


def test_stewart_role_map_is_the_inverse_of_the_leg_jacobian_by_finite_differences():
    h = 1e-6
    fd = np.stack([(stewart.leg_lengths(h * e) - stewart.leg_lengths(-h * e)) / (2 * h)
                   for e in np.eye(6)], axis=1)  # d lengths / d pose, central differences
    np.testing.assert_allclose(stewart.leg_jacobian(), fd, rtol=0, atol=1e-9)
    m = fsmc.machines.get("stewart")
    np.testing.assert_allclose(np.asarray(m.function_map.matrix) @ fd, np.eye(6), atol=1e-7)
    assert [c.unit for c in m.coordinates] == ["m", "m", "m", "rad", "rad", "rad"]


@pytest.mark.parametrize("name", ["single_axis", "gantry", "stewart"])
def test_each_machine_tracks_its_default_scenario(name):
    m = fsmc.machines.get(name)
    sc = m.scenario.replace(q_ref=m.scenario.q_ref[:3000], qd_ref=m.scenario.qd_ref[:3000],
                            qdd_ref=m.scenario.qdd_ref[:3000], f_dis=m.scenario.f_dis[:3000],
                            f_ref=m.scenario.f_ref[:3000])
    traj = fsmc.simulate(m.plant, m.gains, sc, controller=m.controller(), key=jax.random.key(1))
    assert traj.q.shape == (3000, m.n) and not bool(traj.diverged)
    amp = float(np.max(np.abs(np.asarray(m.scenario.q_ref @ np.asarray(m.function_map.matrix).T))))
    # the default gains hold every coordinate within 10 % of the reference's amplitude
    assert float(np.max(np.abs(np.asarray(traj.phi - traj.phi_ref)[1000:]))) < 0.1 * amp


def test_a_study_selects_a_machine_and_overrides_its_plant():
    st = study.from_dict({"machine": {"name": "gantry"}, "plant": {"coulomb": [1.0, 2.0]},
                          "scenario": {"horizon": 0.01}})
    assert st.plant().n == 2 and st.machine().coordinate_names == ("position", "skew")
    np.testing.assert_array_equal(np.asarray(st.plant().coulomb), [1.0, 2.0])
    np.testing.assert_array_equal(np.asarray(st.plant().mass), [12.0, 14.0])
    assert st.controller().function_map.matrix == ((0.5, 0.5), (1.0, -1.0))
    with pytest.raises(ValueError, match=r"plant\.viscous must be a number or a list of 2 numbers"):
        study.from_dict({"machine": {"name": "gantry"}, "plant": {"viscous": [1.0, 2.0, 3.0]}})


def test_a_study_of_its_own_machine_needs_a_map_of_its_size():
    own = {"plant": {"mass": [1.0, 2.0, 3.0, 4.0], "force_limit": 50.0}}
    with pytest.raises(ValueError, match=r"n = 4 axes needs a role map"):
        study.from_dict(own)
    with pytest.raises(ValueError, match=r"function_map\.matrix.*\(2, 2\) but the plant has n = 4"):
        study.from_dict(dict(own, function_map={"matrix": [[1, 0], [0, 1]]}))
    with pytest.raises(ValueError, match=r"plant\.mass lists 4 masses.*force_limit"):
        study.from_dict({"plant": {"mass": [1.0, 2.0, 3.0, 4.0]}})
    st = study.from_dict(dict(own, function_map={"matrix": np.eye(4).tolist()},
                              scenario={"horizon": 0.01}))
    assert st.scenario().q_ref.shape == (100, 4) and st.gains0().C.shape == (4,)


def _short_six_axis(tmp_path: Path) -> Path:
    text = SIX_AXIS.read_text().replace("horizon = 0.5 ", "horizon = 0.01")
    text = text.replace('params = ["C", "D", "g"]', 'params = ["C", "D"]\nestimator = "spsa"\n'
                        "ensemble = 2\nholdout = 2")
    assert "horizon = 0.01" in text
    path = tmp_path / "six.toml"
    path.write_text(text)
    return path


def test_commands_run_on_a_six_axis_study_of_its_own(tmp_path, capsys):
    path = _short_six_axis(tmp_path)
    st = study.load(path)
    assert st.plant().n == 6 and st.machine().axis_names == ("a1", "a2", "a3", "a4", "a5", "a6")
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "sweep"), "--grid",
                     "C=10:100:2", "--grid", "D=20:200:2", "--no-progress"]) == 0
    saved = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert saved["configurations"] == 4
    assert cli.main(["tune", str(path), "--out", str(tmp_path / "tune"), "--simulations", "200",
                     "--no-progress"]) == 0
    result = json.loads((tmp_path / "tune" / "result.json").read_text())
    assert len(result["gains"]["tuned"]["C"]) == 6
    assert cli.main(["machines"]) == 0
    assert "stewart (n = 6)" in capsys.readouterr().out


def test_analyze_and_identify_run_on_the_six_axis_study(tmp_path):
    from fsmc.identification.records import write_record

    path = _short_six_axis(tmp_path)
    assert cli.main(["analyze", str(path), "--out", str(tmp_path / "analysis"), "--plant", "exact",
                     "--no-progress"]) == 0
    report = json.loads((tmp_path / "analysis" / "analysis.json").read_text())
    assert "c6" in json.dumps(report)
    # a record of the study's machine (0.3 s, closed loop, multisine excitation) identifies it
    st = study.load(SIX_AXIS)
    ref = fsmc.references.multisine(0.3, 1e-4, 1e-4, [2.0, 5.0, 11.0, 23.0], n=6)
    sc = fsmc.Scenario.from_reference(ref, 1e-4)
    tr = fsmc.simulate(st.plant(), st.gains0(), sc, controller=st.controller(), key=jax.random.key(3))
    rec = write_record(tmp_path / "six.csv", {"q_meas": tr.q_meas, "force": tr.force,
                                             "q_ref": tr.q_ref}, float(sc.dt))
    assert cli.main(["identify", str(rec), "--start", str(SIX_AXIS), "--out",
                     str(tmp_path / "identify"), "--no-progress"]) == 0
    text = (tmp_path / "identify" / "plant.toml").read_text()
    import tomllib

    fitted = tomllib.loads(text)["plant"]
    np.testing.assert_allclose(fitted["mass"], np.asarray(st.plant().mass), rtol=0.02)
