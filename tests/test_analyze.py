"""``fsmc analyze``: the job writes valid JSON (no NaN) and figures; the command line reads
gain files (a plain "gains" mapping or a tune job's result.json) and rejects bad ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fsmc
from fsmc import analysis as an
from fsmc.app import analyze, cli


def test_run_analysis_writes_json_figures_and_tables(tmp_path):
    ctrls = {"none": fsmc.Controller(estimator="none", ideal_sensor=True),
             "dob_function/sampled": fsmc.Controller(estimator="dob_function", ideal_sensor=True,
                                                     dob_discretisation="sampled"),
             "dob_function/exact": fsmc.Controller(estimator="dob_function", ideal_sensor=True)}
    sets = {"paper": fsmc.paper_gains()}
    res = analyze.run_analysis(tmp_path, sets, None, ctrls, progress=False)
    text = (tmp_path / "analysis.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert data["results"]["paper"].keys() == ctrls.keys()
    none, dob = data["results"]["paper"]["none"], data["results"]["paper"]["dob_function/sampled"]
    assert none["gain_margin_decrease_db"] == [None, None, None]  # no low-frequency crossover
    assert none["delays"] == 0 and len(none["poles"]) == 6
    # the numbers the report must hold, derived rather than copied: eq. 7's sampled-data poles
    # in closed form without estimator and for the exact DOB (plus exactly -g), and for the
    # sampled DOB the poles `fsmc.linearize` gives (its frequency response is checked against
    # simulation in tests/test_analysis_linearize.py)
    eq7 = np.sort(an.compare.eq7_sampled_poles(30.0, 1.0, 50.0, 1e-4).real)
    np.testing.assert_allclose(sorted(p[0] for p in none["poles"])[::3], eq7, rtol=1e-9)
    assert all(55 < pm < 90 for pm in dob["phase_margin_deg"])
    lin = an.linearize(an.compare.exact_model(fsmc.paper_plant()), sets["paper"],
                       controller=ctrls["dob_function/sampled"])
    p = an.poles(lin)
    assert dob["poles_text"].startswith(an.compare.format_poles(np.asarray(p.s)[~np.asarray(p.delay)]))
    exact = data["results"]["paper"]["dob_function/exact"]
    np.testing.assert_allclose(sorted(p[0] for p in exact["poles"])[::3],
                               np.sort(np.append(eq7, -500.0)), rtol=1e-9)
    for name in ("bode_S_paper.png", "bode_T_paper.png", "bode_disturbance_error_paper.png",
                 "poles_paper.png", "analysis.md"):
        assert (tmp_path / name).stat().st_size > 0 and name in res["files"]
    assert "| `dob_function/sampled` |" in (tmp_path / "analysis.md").read_text()


def test_gain_files(tmp_path):
    one = tmp_path / "mine.json"
    one.write_text(json.dumps({"gains": {"C": [40.0, 30.0, 30.0], "g": [900.0] * 3}}))
    sets = analyze.load_gains(one)
    assert list(sets) == ["mine"] and float(sets["mine"].C[0]) == 40.0 and float(sets["mine"].D[0]) == 50.0
    tuned = tmp_path / "result.json"
    tuned.write_text(json.dumps({"gains": {"paper": {"C": [30.0] * 3}, "tuned": {"C": [300.0] * 3}},
                                 "simulations": {}}))
    assert list(analyze.load_gains(tuned)) == ["paper", "tuned"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"gains": {"Cx": [1.0, 2.0, 3.0]}}))
    with pytest.raises(ValueError, match="no gain 'Cx'"):
        analyze.load_gains(bad)


def test_command_line_registers_analyze(tmp_path, capsys):
    parser = cli.build_parser()
    args = parser.parse_args(["analyze", "tuning/paper.toml", "--out", str(tmp_path), "--plant", "paper"])
    assert args.func is analyze._run and args.study == "tuning/paper.toml" and args.plant == "paper"
    assert parser.parse_args(["analyze"]).out == "results/analyze"
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit) as exc:
        cli.main(["analyze", "--gains", str(bad), "--out", str(tmp_path)])
    assert exc.value.code == 2 and "cannot read a JSON file" in capsys.readouterr().err


def test_a_bad_gain_value_is_refused_before_the_output_folder(tmp_path, capsys):
    """`fsmc analyze --gains FILE` checks every value of every set (not only names and sizes)
    before it creates the output folder."""
    from fsmc.app import cli

    path = tmp_path / "g.json"
    path.write_text(json.dumps({"gains": {"C": [-1.0, 30.0, 30.0]}}))
    with pytest.raises(SystemExit) as e:
        cli.main(["analyze", "--gains", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    assert e.value.code == 2
    assert "Gains.C must be positive" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_studys_delay_sample_time_and_controller_are_analysed(tmp_path, monkeypatch, capsys):
    """fsmc analyze STUDY linearises the study's loop: its computation delay, its sample time
    and its controller's options (it used to analyse every study at 1e-4 s without delay).
    Reference: eq. 7's loop without estimator on the exact model, each coordinate a double
    integrator under zero-order hold whose control acts d samples late, in NumPy."""
    real = an.compare.configurations
    monkeypatch.setattr(analyze.compare, "configurations",  # one estimator keeps it short
                        lambda **kw: real(estimators=("none",), **kw))
    dt, d = 4e-4, 2
    (tmp_path / "s.toml").write_text(
        f"[scenario]\nhorizon = 0.2\ndt = {dt}\n[[scenario.disturbance]]\nkind = 'white'\n"
        f"hold_time = {dt}\n[controller]\ndelay = {d}\nsaturation = 'hard'\n")
    assert cli.main(["analyze", str(tmp_path / "s.toml"), "--plant", "exact", "--out",
                     str(tmp_path / "a"), "--no-progress"]) == 0
    res = json.loads((tmp_path / "a" / "analysis.json").read_text())
    c = res["settings"]["controllers"]["none"]
    assert (c["delay"], c["saturation"]) == (d, "hard") and res["settings"]["dt"] == dt
    got = np.array([complex(*p) for p in next(iter(res["results"].values()))["none"]["poles"]])
    g = fsmc.paper_gains()
    want = []
    for C, Q, D in zip(*(np.asarray(getattr(g, k), float) for k in ("C", "Q", "D"))):
        K = np.array([D * C / Q, C / Q + D])
        A = np.zeros((2 + d, 2 + d))  # e, v, then the commands of the last d samples
        A[0, :2], A[1, :2] = (1.0, dt), (0.0, 1.0)
        A[0, 1 + d], A[1, 1 + d] = dt**2 / 2, dt  # the command in force: d samples old
        A[2, :2] = -K
        for j in range(1, d):
            A[2 + j, 1 + j] = 1.0
        want += list(np.log(np.linalg.eigvals(A).astype(complex)) / dt)
    key = lambda z: (round(z.real, 3), round(z.imag, 3))
    np.testing.assert_allclose(sorted(got, key=key), sorted(want, key=key), rtol=1e-6)
    # an output path that is a file: one line, exit 2 (it was a traceback)
    (tmp_path / "f").write_text("x")
    with pytest.raises(SystemExit) as err:
        cli.main(["analyze", "--out", str(tmp_path / "f"), "--no-progress"])
    assert err.value.code == 2 and "not a folder" in capsys.readouterr().err
