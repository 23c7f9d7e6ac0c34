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
