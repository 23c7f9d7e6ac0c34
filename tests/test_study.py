"""Tuning studies (TOML), the sweep and tune jobs and their command line."""

import json
import os
import subprocess
import sys
import tomllib

import jax
import numpy as np
import pytest

import fsmc
from fsmc.app import jobs, sweep_job
from fsmc.studies import study
from fsmc.app.cli import main


def test_default_study_file_equals_built_in_defaults():
    with open(study.DEFAULT_STUDY, "rb") as f:
        data = tomllib.load(f)
    built_in = {t: {k: spec[0] for k, spec in keys.items()} for t, keys in study.SCHEMA.items()}
    for table, keys in data.items():
        if table in study.SYSTEM_TABLES:
            continue
        for key, value in keys.items():
            assert built_in[table][key] == value, f"{table}.{key}"
    file, default = study.load(), study.from_dict({})
    assert file.values == default.values
    # the system the file describes is the one every absent key describes: the paper's
    assert file.spread == default.spread and file.controller() == default.controller()
    for a, b in ((file.plant(), default.plant()), (file.gains0(), default.gains0()),
                 (file.scenario(), default.scenario())):
        for leaf_a, leaf_b in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(leaf_a), np.asarray(leaf_b))


def test_overrides_apply_and_build_the_run():
    st = study.load(steps=3, horizon=0.01, seed=5, simulations=500)
    kw = st.tune_kwargs()
    assert kw["steps"] == 3 and kw["scenario"].n_steps == 100
    assert (kw["simulations"], kw["estimator"]) == (500, "blended")
    assert kw["params"] == {"C": "shared", "D": "shared", "g": "shared", "g_v": "shared"}
    assert np.array_equal(jax.random.key_data(kw["key"]), jax.random.key_data(jax.random.key(5)))


@pytest.mark.parametrize("data, match", [
    ({"tunes": {}}, r"unknown table \[tunes\]"),
    ({"tune": {"stepz": 3}}, "unknown key tune.stepz"),
    ({"tune": {"steps": -3}}, "tune.steps is out of range: -3"),
    ({"tune": {"steps": 2.5}}, "tune.steps must be an integer"),
    ({"tune": {"ensemble": True}}, "tune.ensemble"),
    ({"tune": {"risk": "cvar:2"}}, "tune.risk"),
    ({"tune": {"objective": "speed"}}, "tune.objective"),
    ({"tune": {"params": ["C", "Z"]}}, "tune.params"),
    ({"tune": {"estimator": "adjoint"}}, "tune.estimator"),
    ({"scenario": {"horizon": 0}}, "scenario.horizon must be > 0"),
    ({"plant": {"spread": 1.0}}, "plant.spread must be < 1"),
    ({"controller": {"estimator": "kalman"}}, r"controller\.estimator"),
    ({"optimizer": {"learning_rate": 0.1}}, r"unknown table \[optimizer\]"),
    ({"tune": {"simulations": 0}}, "tune.simulations is out of range: 0"),
    ({"tune": {"estimator": "adjoint"}}, "tune.estimator must be one of"),
    ({"tune": {"baselines": ["bogus"]}}, "tune.baselines: unknown baseline 'bogus'"),
    ({"tune": {"per_coordinate": ["Q"]}}, r"tune.per_coordinate: \['Q'\] are not in tune.params"),
    ({"tune": {"pareto": 1}}, "tune.pareto must be a boolean"),
    ({"tune": {"constraints": {"ms": 2.0}}}, "tune.constraints: unknown criterion 'ms'"),
    ({"tune": {"constraints": [2.0]}}, "tune.constraints must be"),
    ({"scenario": 3}, r"\[scenario\] must be a table"),
    ({"tune": {"params": ["C", "C"]}}, "tune.params has duplicates"),
    ({"tune": {"params": ["Gamma"]}}, "cannot be tuned in log space"),
    ({"tune": {"weights": [True]}}, "tune.weights"),
    ({"tune": {"simulations": 40, "ensemble": 8, "baselines": ["cmaes"]}},
     r"tune.simulations = 40 is too small for the cmaes baseline's first evaluation with "
     r"tune.ensemble = 8; give at least 64"),
])
def test_bad_studies_are_rejected_by_name(data, match):
    with pytest.raises(ValueError, match=match):
        study.from_dict(data)


def test_bad_study_file_is_rejected(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[tune\nsteps = 3\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        study.load(bad)
    with pytest.raises(ValueError, match="does not exist"):
        study.load(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="study must be a path .* got int 3"):
        study.load(3)


def test_cli_rejects_bad_study_and_grid_before_running(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # `sweep` may extend it
    bad = tmp_path / "bad.toml"
    bad.write_text("[tune]\nstepz = 3\n")
    for argv, match in ((["tune", str(bad)], "unknown key tune.stepz"),
                        (["tune", "--steps", "-1"], "--steps"),
                        (["sweep", "--grid", "C=3:300"], "NAME=LO:HI:N"),
                        (["sweep", "--grid", "X=1:2:3"], "'X' is not a gain"),
                        (["sweep", "--grid", "C=0:2:3"], "0 < LO <= HI")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert match in capsys.readouterr().err


def test_parse_grid_is_log_spaced():
    g = sweep_job.parse_grid(["C=3:300:3", "g_v=100:100:1"])
    np.testing.assert_allclose(g["C"], [3.0, 30.0, 300.0])
    np.testing.assert_allclose(g["g_v"], [100.0])


def test_sweep_job_writes_heatmaps_and_the_raw_numbers(tmp_path):
    grid = sweep_job.parse_grid(["C=10:90:3", "D=20:80:2"])
    s = sweep_job.run_sweep(grid, tmp_path, horizon=0.01, keys=2, progress=False)
    assert {p.name for p in tmp_path.iterdir()} >= {"sweep.npz", "sweep.json", "rms_error.png",
                                                   "rms_force.png"}
    raw = np.load(tmp_path / "sweep.npz")
    assert raw["rms_error"].shape == (3, 2, 2)
    ref = fsmc.sweep(fsmc.paper_plant(), fsmc.batch_gains(C=[30.0], D=[80.0]),
                     fsmc.paper_scenario(0.01), keys=jax.random.split(jax.random.key(0), 2),
                     progress=False)
    np.testing.assert_allclose(raw["rms_error"][1, 1], ref["rms_error"][0], rtol=1e-10)
    assert json.loads((tmp_path / "sweep.json").read_text())["configurations"] == 6
    assert s["best"]["rms_error"] == pytest.approx(np.nanmin(raw["rms_error"].mean(axis=-1)))


def test_tune_job_writes_result_and_resumes(tmp_path):
    st = study.from_dict({"scenario": {"horizon": 0.01},
                          "tune": {"simulations": 200, "ensemble": 2, "holdout": 2,
                                   "checkpoint_every": 1, "baselines": ["random", "cmaes"]}})
    r = jobs.run_tune_study(st, tmp_path, progress=False)
    saved = json.loads((tmp_path / "result.json").read_text())
    assert set(saved["holdout"]) == {"paper", "random", "cmaes", "tuned"}
    assert all(v <= 200 for v in saved["simulations"].values())
    assert saved["simulations"]["tuned"] == r["simulations"]["tuned"]
    # every method on the same held-out keys: the start gains score the same for all
    assert set(saved["holdout_curve"]) == {"tuned", "random", "cmaes"}
    for name in ("loss.png", "gains.png", "holdout.png", "convergence.png"):
        assert (tmp_path / name).stat().st_size > 0
    again = jobs.run_tune_study(st, tmp_path, progress=False)  # from the finished checkpoint
    assert again["gains"]["tuned"] == saved["gains"]["tuned"]


def test_console_script_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "fsmc.app.cli", "--help"], capture_output=True,
                         text=True, check=True).stdout
    for cmd in ("reproduce", "tune", "sweep", "bench"):
        assert cmd in out


def test_every_shipped_and_benchmark_study_builds_its_run():
    """Each study file the package ships (the studies, the tuner benchmark's studies) loads and
    builds its tuning run, and a benchmark study's header command, where it gives one, runs
    that study."""
    from fsmc.app.tuner_bench import BENCH_DIR

    root = study.DEFAULT_STUDY.parent
    paths = sorted(root.glob("*.toml")) + sorted(BENCH_DIR.glob("*.toml"))
    assert len(paths) >= 8
    for path in paths:
        st = study.load(path)
        kw = st.tune_kwargs(progress=False)
        assert kw["plant"].n == kw["gains0"].n, path.name
        head = path.read_text().split("\n[", 1)[0]
        if path.parent == BENCH_DIR and "fsmc bench" in head:
            assert f"--studies {path.stem} " in head, path.name


@pytest.mark.parametrize("command", ["tune", "sweep", "reproduce", "identify", "analyze",
                                     "export", "bench"])
def test_an_empty_output_folder_is_refused(command, tmp_path, capsys, monkeypatch):
    """`--out ""` is refused by argparse (it wrote into the current folder), before anything
    runs and without touching the current folder."""
    from fsmc.app import cli

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--out", ""])
    assert e.value.code == 2
    assert "--out: must be a folder path, got ''" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_folder_holding_a_run_of_another_system_is_refused_naming_the_change(tmp_path):
    """The run's identity covers the system tables and the numbers they build (files read
    included), not only [tune]: a rerun with another plant, horizon or plant file is refused."""
    from fsmc._files import OutputDir

    (tmp_path / "plant.toml").write_text("[plant]\nquantum = 1e-8\n")
    base = "[tune]\nsimulations = 200\n[scenario]\nhorizon = 0.02\n"
    (tmp_path / "a.toml").write_text(base)
    (tmp_path / "q.toml").write_text(base + "[plant]\nquantum = 0.0\n")
    (tmp_path / "f.toml").write_text(base + "[plant]\nfile = 'plant.toml'\n")
    with OutputDir(tmp_path / "out", ()) as out:
        jobs._claim(out, jobs.run_identity(study.load(tmp_path / "a.toml")))
        jobs._claim(out, jobs.run_identity(study.load(tmp_path / "a.toml")))  # the same: resumes
        with pytest.raises(ValueError, match=r"other settings \(system.plant only in this run"):
            jobs._claim(out, jobs.run_identity(study.load(tmp_path / "q.toml")))
        with pytest.raises(ValueError, match=r"system.scenario.horizon: 0.02 saved, 0.05 now"):
            jobs._claim(out, jobs.run_identity(study.load(tmp_path / "a.toml", horizon=0.05)))
    with OutputDir(tmp_path / "out_f", ()) as out:
        jobs._claim(out, jobs.run_identity(study.load(tmp_path / "f.toml")))
        (tmp_path / "plant.toml").write_text("[plant]\nquantum = 2e-8\n")  # the file changed
        with pytest.raises(ValueError, match=r"system_numbers \(plant, controller"):
            jobs._claim(out, jobs.run_identity(study.load(tmp_path / "f.toml")))


@pytest.mark.parametrize("name", ["single_axis", "gantry", "stewart", "bilateral"])
def test_a_catalogue_machine_keeps_its_scenario_at_another_horizon(tmp_path, name):
    """[scenario] horizon / dt / n_sub (and --horizon) change the machine's own scenario; they
    used to replace it by the table's defaults (the paper's 2 um sine and 2 N noise)."""
    m = fsmc.machines.get(name)
    own = m.scenario
    leaves = lambda sc: [np.asarray(a) for a in jax.tree_util.tree_leaves(sc)]
    (tmp_path / "s.toml").write_text(f"[machine]\nname = '{name}'\n[scenario]\n"
                                     f"horizon = {own.n_steps * 1e-4!r}\n")
    same = study.load(tmp_path / "s.toml").scenario()
    assert all(np.array_equal(a, b) for a, b in zip(leaves(same), leaves(own)))
    short = study.load(tmp_path / "s.toml", horizon=0.05).scenario()
    assert short.n_steps == 500
    np.testing.assert_array_equal(np.asarray(short.q_ref), np.asarray(own.q_ref)[:500])
    assert float(short.dis_std) == float(own.dis_std)
    (tmp_path / "d.toml").write_text(f"[machine]\nname = '{name}'\n[scenario]\nhorizon = 0.05\n"
                                     "dt = 2e-4\nn_sub = 2\n")
    coarse = study.load(tmp_path / "d.toml").scenario()
    assert (coarse.n_steps, coarse.n_sub) == (250, 2)
    np.testing.assert_allclose(np.asarray(coarse.q_ref), np.asarray(own.q_ref)[:500:2],
                               rtol=1e-6, atol=1e-12)
    # any other key: the table describes the whole scenario, as before
    (tmp_path / "r.toml").write_text(f"[machine]\nname = '{name}'\n[scenario]\nhorizon = 0.05\n"
                                     "[scenario.reference]\nkind = 'step'\namplitude = 1e-6\n")
    step = study.load(tmp_path / "r.toml").scenario()
    assert float(np.max(np.abs(np.asarray(step.q_ref)))) == pytest.approx(1e-6)
    with pytest.raises(ValueError, match=r"scenario.n_sub must be an integer"):
        (tmp_path / "b.toml").write_text(f"[machine]\nname = '{name}'\n[scenario]\nn_sub = 0\n")
        study.load(tmp_path / "b.toml")
