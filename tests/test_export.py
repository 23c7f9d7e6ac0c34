"""The exported C controller against the simulator, sample by sample (fsmc.export).

Every case exports a controller, compiles it with the system's C compiler (``-std=c99 -Wall
-Wextra -pedantic``; the compiler must say nothing), replays 10,000 samples of a simulated run
with a quantised position sensor through it and compares its forces with `Trajectory.force`:
1e-12 of each axis's largest force in double, 1e-5 in float against a float32 simulation. The
cases cover every estimator, both reaching laws, both saturations, both DOB discretisations,
maps of n = 1, 2, 3 and 6 axes, and contact with the force loop fed by a force sensor and by
the reaction-force observer (with a time-varying force reference); one case runs under the
address and undefined-behaviour sanitizers, and one shows that the comparison fails when the
code and the simulation differ by a relative 1e-9 in one gain.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import jax
import numpy as np
import pytest

import fsmc
from fsmc import export
from fsmc.app import cli

N = 10_000  # samples of every replay
needs_cc = pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")),
                              reason="no C compiler on this machine")
TILTED = np.array([2.0e-6, 2.5e-6, 1.5e-6])  # m, surface under each leg of the paper machine


def first(scenario: fsmc.Scenario, n: int = N) -> fsmc.Scenario:
    """The first n samples of a scenario."""
    cut = {k: np.asarray(getattr(scenario, k))[:n] for k in ("q_ref", "qd_ref", "qdd_ref", "f_dis", "f_ref")}
    return scenario.replace(**cut)


def press_release():
    """Approach, press with a z force and two small torques, release and lift off (paper
    machine, 10,000 samples): contact switches on and off, theta integrates and resets."""
    dt, release = 1e-4, N // 2
    t = np.arange(N) * dt
    r = np.where(t < release * dt, np.minimum(1e-4 * t, 4e-6),
                 np.maximum(4e-6 - 1e-4 * (t - release * dt), -1e-6))
    legs = lambda x: np.repeat(x[:, None], 3, axis=1)
    f_ref = np.zeros((N, 3))
    f_ref[:release] = [12.0, 0.5, -0.3]
    sc = fsmc.Scenario.from_arrays(dt, legs(r), legs(np.gradient(r, dt)), legs(0 * r),
                                   np.zeros((N, 3)), f_ref=f_ref)
    return sc, fsmc.Environment.create(position=TILTED, stiffness=1e6, damping=1e3)


LIMIT = 6.0  # N: below the paper machine's peak force (about 12 N), so the limit acts
FREE = [  # (machine, estimator, reaching, saturation, dob_discretisation, force limit)
    ("paper", "dob_robot", "power", "hard", "sampled", None),
    ("paper", "previous", "power", "smooth", "exact", LIMIT),
    ("paper", "none", "linear", "hard", "exact", None),
    ("paper", "dob_function", "linear", "hard", "exact", LIMIT),
    ("single_axis", "dob_function", "power", "hard", "sampled", None),
    ("gantry", "previous", "linear", "smooth", "exact", None),
    ("stewart", "dob_robot", "linear", "smooth", "exact", None),
    ("stewart", "dob_function", "linear", "hard", "sampled", None),
]


def _check(report, precision="double"):
    assert report.warnings == "", report.warnings
    assert report.samples == N and report.precision == precision
    assert report.ok, str(report)
    return report


@needs_cc
@pytest.mark.parametrize("machine, estimator, reaching, saturation, disc, limit", FREE,
                         ids=["-".join(c[:5]) + ("-limited" if c[5] else "") for c in FREE])
def test_free_motion_forces_equal_the_simulator(tmp_path, machine, estimator, reaching,
                                                saturation, disc, limit):
    m = fsmc.machines.get(machine)
    if limit is not None:
        m = m.replace(plant=m.plant.replace(force_limit=np.full(m.n, limit)))
    assert float(m.plant.quantum) > 0  # a quantised sensor
    ctrl = m.controller(estimator=estimator, reaching=reaching, saturation=saturation,
                        dob_discretisation=disc)
    gains = m.gains.replace(alpha=np.full(m.n, 0.4), rho=np.full(m.n, 80.0))
    ex = export.c_controller(m, gains, ctrl, float(m.scenario.dt), tmp_path / "c")
    report = _check(export.verify(ex, first(m.scenario), key=jax.random.key(1), timing=False))
    assert report.max_rel_error <= 1e-12
    with jax.enable_x64(False):  # float code against a float32 simulation
        ex32 = export.c_controller(m, gains, ctrl, float(m.scenario.dt), tmp_path / "f", float32=True)
    report32 = _check(export.verify(ex32, first(m.scenario), key=jax.random.key(1), timing=False),
                      "float")
    assert report32.max_rel_error <= 1e-5
    # the forces moved: the comparison is not between zeros
    forces = np.loadtxt(tmp_path / "c" / "forces.csv", delimiter=",", skiprows=1)[:, 1:]
    assert np.all(np.max(np.abs(forces), axis=0) > 0)
    if limit is not None:  # the limit acted: clipped to it, or close to it on the tanh
        peak = np.max(np.abs(forces))
        assert peak == limit if saturation == "hard" else 0.5 * limit < peak <= limit, peak


CONTACT = [  # (estimator, force_sensor, saturation)
    ("dob_function", "ideal", "smooth"),
    ("dob_robot", "observer", "hard"),
    ("dob_function", "observer", "smooth"),
    ("previous", "ideal", "hard"),
]


@needs_cc
@pytest.mark.parametrize("estimator, force_sensor, saturation", CONTACT,
                         ids=["-".join(c) for c in CONTACT])
def test_contact_with_the_force_loop_equals_the_simulator(tmp_path, estimator, force_sensor,
                                                          saturation):
    sc, env = press_release()
    gains = fsmc.paper_gains(Gamma=[1e-5, 2e-5, 3e-5], K_f=[1.6e-4, 1e-4, 1.2e-4])
    ctrl = fsmc.Controller(estimator=estimator, force_sensor=force_sensor, saturation=saturation,
                           contact_threshold=2.0)
    ex = export.c_controller(fsmc.paper_plant(), gains, ctrl, 1e-4, tmp_path / "c",
                             force_loop=True, f_ref=[12.0, 0.5, -0.3])
    sanitize = (estimator, force_sensor) == ("dob_function", "observer")
    report = _check(export.verify(ex, sc, environment=env, sanitize=sanitize, timing=False))
    ex32 = export.c_controller(fsmc.paper_plant(), gains, ctrl, 1e-4, tmp_path / "f",
                               force_loop=True, f_ref=[12.0, 0.5, -0.3], float32=True)
    assert _check(export.verify(ex32, sc, environment=env, timing=False), "float").ok
    assert report.sanitize == sanitize
    if sanitize:
        assert "-fsanitize=address,undefined" in report.compiler
    # the run pressed the surface, released it and left it
    rec = np.loadtxt(tmp_path / "c" / "trajectory.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "c" / "trajectory.csv").read_text().splitlines()[0].split(",")
    f_meas = rec[:, [header.index(f"f_meas{i}") for i in (1, 2, 3)]]
    total = f_meas.sum(axis=1)
    assert total[: N // 2].max() > 5.0 and total[-500:].max() == 0.0
    # and it is a record: read_record (what fsmc identify reads) takes every column
    from fsmc.identification.records import read_record

    again = read_record(tmp_path / "c" / "trajectory.csv")
    np.testing.assert_array_equal(again["f_meas"], f_meas)
    assert {"q_meas", "q_ref", "qd_meas", "f_ref", "force"} <= set(again)


def test_the_float_code_is_float_throughout(tmp_path):
    m = fsmc.machines.get("paper")
    ctrl = m.controller(estimator="dob_robot", force_sensor="observer")
    ex = export.c_controller(m, m.gains, ctrl, 1e-4, tmp_path / "c", float32=True)
    src = (tmp_path / "c" / "fsmc_controller.c").read_text()
    assert "double" not in src and "fsmc_tanhf(" in src and "fmaf(" in src
    assert re.search(r"\d\.?\d*e[+-]\d+f", src)  # float literals
    assert "float q_meas[FSMC_N]" in (tmp_path / "c" / "fsmc_controller.h").read_text()
    assert ex.float32


@needs_cc
def test_a_gain_differing_by_1e_9_fails_the_comparison(tmp_path):
    """The check can fail: the code keeps C, the simulation runs C (1 + 1e-9)."""
    m = fsmc.machines.get("paper")
    # a source naming a comment terminator cannot break the C (the code still compiles)
    ex = export.c_controller(m, m.gains, m.controller(), 1e-4, tmp_path / "c",
                             source="study */ evil\n.toml")
    assert export.verify(ex, first(m.scenario), timing=False).ok
    other = dataclasses.replace(ex, gains=ex.gains.replace(C=np.asarray(ex.gains.C) * (1 + 1e-9)))
    with pytest.raises(ValueError, match="is not what this export wrote"):
        export.verify(other, first(m.scenario), timing=False)  # the folder holds ex's code
    (tmp_path / "c" / "fsmc_controller.c").write_text(ex.texts()["fsmc_controller.c"])
    # the code of ex against a simulation of other: the comparison fails
    object.__setattr__(other, "texts", ex.texts)  # skip the folder check: compare anyway
    report = export.verify(other, first(m.scenario), timing=False)
    assert not report.ok and report.max_rel_error > 1e-12, str(report)
    (tmp_path / "c" / "fsmc_controller.c").write_text("/* edited */\n")
    with pytest.raises(ValueError, match="fsmc_controller.c is not what this export wrote"):
        export.verify(ex, first(m.scenario), timing=False)


def test_the_code_says_what_produced_it_and_bakes_in_the_gains(tmp_path):
    m = fsmc.machines.get("stewart")
    gains = m.gains.replace(C=np.linspace(31.0, 36.0, 6))
    ex = export.c_controller(m, gains, m.controller(estimator="dob_robot"), 1e-4, tmp_path / "c",
                             source="study bench/six.toml")
    h = (tmp_path / "c" / "fsmc_controller.h").read_text()
    c = (tmp_path / "c" / "fsmc_controller.c").read_text()
    assert "#define FSMC_N 6" in h and re.search(r"#define FSMC_DT 0\.0001\b", h)
    assert f"fsmc {fsmc.__version__}" in c and "study bench/six.toml" in c
    assert "static const double C[FSMC_N] = {31.0, 32.0, 33.0, 34.0, 35.0, 36.0}; /* [1/s]" in c
    assert "malloc" not in c and re.findall(r"#include <(\w+)\.h>", c) == ["math"]
    manifest = json.loads((tmp_path / "c" / "export.json").read_text())
    assert manifest["n"] == 6 and manifest["gains"]["C"] == [31.0, 32.0, 33.0, 34.0, 35.0, 36.0]
    assert ex.code_size()["fsmc_controller.c"] == len(c.encode())


def test_what_cannot_be_exported_is_named(tmp_path):
    m = fsmc.machines.get("paper")

    def tilt(q):
        return jax.numpy.stack([q.sum(), jax.numpy.sin(q[0] - q[1]), q[0] - q[2]])

    bad = [
        (m.controller().replace(function_map=fsmc.FunctionMap.nonlinear(tilt)), m.gains, 1e-4,
         "nonlinear map given as a Python function (.*tilt)"),
        (m.controller(ideal_sensor=True), m.gains, 1e-4, "ideal_sensor=True"),
        (m.controller(), fsmc.batch_gains(m.gains, C=[10.0, 20.0]), 1e-4, "gains.C has shape"),
        (m.controller(), m.gains, -1e-4, "dt must be a positive number"),
        (m.controller(), m.gains, "1e-4", "dt must be a number of seconds"),
        (m.controller(), m.gains.replace(Q=np.zeros(3)), 1e-4, r"gains.Q must be finite and positive"),
        (m.controller(), m.gains.replace(alpha=np.full(3, 1.5)), 1e-4, r"gains.alpha must be finite and in \[0, 1\)"),
        (m.controller(), fsmc.Gains.create(2), 1e-4, r"gains.C has shape \(2,\)"),
    ]
    for ctrl, gains, dt, msg in bad:
        with pytest.raises(ValueError, match=msg):
            export.c_controller(m.plant, gains, ctrl, dt, tmp_path / "never")
    # a controller field the generator does not implement (a later addition) is refused by
    # name unless it keeps its default
    @dataclasses.dataclass(frozen=True)
    class Later(fsmc.Controller):
        anti_windup: tuple = ()

    export.c_controller(m.plant, m.gains, Later(), 1e-4, tmp_path / "later")
    with pytest.raises(ValueError, match=r"Controller.anti_windup=\('on',\) is not written as C"):
        export.c_controller(m.plant, m.gains, Later(anti_windup=("on",)), 1e-4, tmp_path / "never")
    # a force role needs a force loop, named as the simulator names it
    with pytest.raises(ValueError, match=r"roles\[2\] = 'force' \(coordinate 3\)"):
        export.c_controller(m.plant, m.gains, m.controller(roles=("motion", "motion", "force")),
                            1e-4, tmp_path / "never")
    # the sensor's side is the plant's, not the code's: exported
    export.c_controller(m.plant, m.gains, m.controller().replace(sensor_location="load"), 1e-4,
                        tmp_path / "load")
    assert not (tmp_path / "never").exists()  # refused before anything is written
    ex = export.c_controller(m, m.gains, m.controller(), 1e-4, tmp_path / "c")
    sc, env = press_release()
    with pytest.raises(ValueError, match="force_loop=True"):
        export.verify(ex, sc, environment=env)
    with pytest.raises(ValueError, match="dt"):
        export.verify(ex, fsmc.paper_scenario(horizon=0.01, dt=2e-4))


@needs_cc
def test_the_command_exports_and_verifies_the_default_study(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default output folder, relative to the working directory
    out = tmp_path / "results" / "export" / "paper"
    assert cli.main(["export", "--verify"]) == 0
    text = capsys.readouterr().out
    assert "verify: OK: 10000 samples x 3 axes (double)" in text, text
    assert re.search(r"fsmc_step \d+ ns", text)
    assert {p.name for p in out.iterdir()} >= set(export.FILES) | {"replay", "forces.csv",
                                                                   "trajectory.csv"}


@needs_cc
def test_the_command_exports_a_tune_result_with_its_tuned_gains(tmp_path, capsys):
    """A result.json records its system: the export rebuilds the study (here a contact study
    with the observer) and takes the tuned gains."""
    from fsmc.studies import study as fstudy

    toml = tmp_path / "press.toml"
    toml.write_text('[controller]\nestimator = "dob_robot"\nforce_sensor = "observer"\n'
                    '[environment]\nposition = 1e-6\nstiffness = 1e5\ndamping = 0.0\n'
                    '[scenario]\nhorizon = 0.3\nforce_reference = [0.3, 0.0, 0.0]\n'
                    '[scenario.reference]\nkind = "min_jerk"\nstart = 0.0\nend = 2e-6\n'
                    'duration = 0.1\n[gains]\nGamma = 1e-7\nK_f = 1e-4\n')
    st = fstudy.load(toml)
    tuned = {"C": [41.0, 42.0, 43.0], "K_f": [2e-4, 2e-4, 2e-4]}
    run = tmp_path / "run"
    run.mkdir()
    (run / "result.json").write_text(json.dumps({
        "study": "gone.toml", "settings": st.values, "system": st.tables,
        "gains": {"paper": {}, "tuned": tuned}}))
    toml.unlink()  # the result alone is enough
    out = tmp_path / "c"
    assert cli.main(["export", str(run), "--out", str(out), "--verify"]) == 0
    text = capsys.readouterr().out
    assert "verify: OK: 3000 samples x 3 axes (double)" in text, text
    c = (out / "fsmc_controller.c").read_text()
    assert "C[FSMC_N] = {41.0, 42.0, 43.0}" in c and "force loop on" in c
    assert "F_REF0[FSMC_N] = {0.3, 0.0, 0.0}" in c


def test_the_command_names_what_it_cannot_export(tmp_path, capsys):
    from fsmc.studies.study import DEFAULT_STUDY

    contact24 = DEFAULT_STUDY.parent / "bench" / "contact24.toml"
    with pytest.raises(SystemExit) as err:
        cli.main(["export", str(contact24), "--out", str(tmp_path / "c")])
    assert err.value.code == 2
    assert "ideal_sensor=True" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    with pytest.raises(SystemExit) as err:  # the sanitizers only build the replay of --verify
        cli.main(["export", "--sanitize", "--out", str(tmp_path / "s")])
    assert err.value.code == 2 and "give --verify too" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@needs_cc
def test_the_float_tanh_is_the_float32_simulation_s_bit_for_bit(tmp_path):
    """The float code's tanh (fsmc_tanhf) against jnp.tanh in float32, compiled and run."""
    from fsmc.export.c_code import FAST_TANH
    from fsmc.export.verification import find_compiler
    import subprocess

    x = np.concatenate([np.random.default_rng(0).uniform(-0.3, 0.3, 20_000),
                        np.random.default_rng(1).uniform(-12.0, 12.0, 20_000),
                        [0.0, 3.9e-4, 4e-4, -4e-4, 7.99881172180175781, 9.0]]).astype(np.float32)
    with jax.enable_x64(False):
        want = np.asarray(jax.jit(jax.numpy.tanh)(x))
    (tmp_path / "x.txt").write_text("\n".join(repr(float(v)) for v in x) + "\n")
    (tmp_path / "t.c").write_text("#include <math.h>\n#include <stdio.h>\n#include <stdlib.h>\n"
                                  + FAST_TANH + "int main(void)\n{\n    char b[64];\n"
                                  "    while (fgets(b, sizeof b, stdin)) printf(\"%.9g\\n\", "
                                  "(double)fsmc_tanhf((float)strtod(b, NULL)));\n    return 0;\n}\n")
    cc = find_compiler()
    subprocess.run([*cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-ffp-contract=off",
                    "-o", str(tmp_path / "t"), str(tmp_path / "t.c"), "-lm"], check=True)
    out = subprocess.run([str(tmp_path / "t")], input=(tmp_path / "x.txt").read_text(),
                         capture_output=True, text=True, check=True).stdout
    got = np.array([float(v) for v in out.split()], dtype=np.float32)
    np.testing.assert_array_equal(got, want)


@needs_cc
def test_a_machine_built_at_jax_default_precision_exports_its_decimal_dt(tmp_path):
    """JAX's default float32 holds 1e-4 s as 9.9999997e-05: the double export reads it as 1e-4
    (the shortest decimal float32 rounds to it), warns that the plant's values are float32 ones,
    and verifies against the same scenario."""
    with jax.enable_x64(False):
        m = fsmc.machines.get("paper")
        sc = first(m.scenario)
    assert np.asarray(m.scenario.dt).dtype == np.float32
    with pytest.warns(UserWarning, match="float32 values"):
        ex = export.c_controller(m, None, None, None, tmp_path / "c")
    assert ex.dt == 1e-4
    assert "#define FSMC_DT 0.0001 " in (tmp_path / "c" / "fsmc_controller.h").read_text()
    assert export.verify(ex, sc, timing=False).ok


@needs_cc
def test_a_dense_ten_axis_map_with_unequal_manifolds_equals_the_simulator(tmp_path):
    """n = 10: the simulator applies a dense map of ten or more coordinates as one dot
    (`fsmc.model.function_map.DENSE_DOT`), the code as sums; Q differs from 1 per coordinate
    and the first coefficients are negative. Double, 1e-12."""
    n = 10
    rng = np.random.default_rng(3)
    J = rng.uniform(-1.0, 1.0, (n, n)) + 3.0 * np.eye(n)
    J[:, 0] = -np.abs(J[:, 0])
    plant = fsmc.Plant.create(mass=rng.uniform(1.0, 3.0, n), force_limit=200.0, viscous=2.0,
                              quantum=1e-9)
    gains = fsmc.Gains.create(n, C=rng.uniform(20.0, 60.0, n), Q=rng.uniform(0.5, 2.0, n),
                              D=rng.uniform(30.0, 90.0, n))
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.linear(J), estimator="dob_function")
    sc = fsmc.sine_scenario(n, 1.0, amplitude=1e-5, dis_std=0.5)
    ex = export.c_controller(plant, gains, ctrl, 1e-4, tmp_path / "c")
    assert "#define FSMC_N 10" in (tmp_path / "c" / "fsmc_controller.h").read_text()
    assert _check(export.verify(ex, sc, timing=False)).max_rel_error <= 1e-12


DELAYED = [  # (machine, estimator, delay, float too)
    ("paper", "dob_function", 1, True),
    ("paper", "dob_robot", 2, False),
    ("gantry", "previous", 3, False),
    ("single_axis", "none", 1, False),
]


@needs_cc
@pytest.mark.parametrize("machine, estimator, delay, float32", DELAYED,
                         ids=[f"{c[0]}-{c[1]}-delay{c[2]}" for c in DELAYED])
def test_a_computation_delay_exports_its_commands_in_flight(tmp_path, machine, estimator, delay,
                                                            float32):
    """`Controller(delay=d)`: the C returns each command as it computes it (the delay is the
    hardware's) and keeps the d commands in flight for its estimator; its sample k equals the
    simulator's force in force at k + d."""
    m = fsmc.machines.get(machine)
    ctrl = m.controller(estimator=estimator, delay=delay)
    ex = export.c_controller(m, m.gains, ctrl, float(m.scenario.dt), tmp_path / "c")
    report = export.verify(ex, first(m.scenario), key=jax.random.key(2), timing=False)
    assert report.warnings == "" and report.ok, str(report)
    assert report.samples == N - delay and report.max_rel_error <= 1e-12
    header = (tmp_path / "c" / "fsmc_controller.h").read_text()
    assert f"#define FSMC_DELAY {delay} " in header
    assert ("fifo[FSMC_DELAY][FSMC_N]" in header) == (estimator != "none")
    # the comparison is shifted, not trivial: unshifted, the forces differ
    forces = np.loadtxt(tmp_path / "c" / "forces.csv", delimiter=",", skiprows=1)[:, 1:]
    rec = np.loadtxt(tmp_path / "c" / "trajectory.csv", delimiter=",", skiprows=1)
    names = (tmp_path / "c" / "trajectory.csv").read_text().splitlines()[0].split(",")
    sim = rec[:, [names.index(f"F{i + 1}") for i in range(m.n)]]
    np.testing.assert_array_equal(sim[:delay], 0.0)  # nothing in force before the first command
    assert np.abs(forces[:-delay] - sim[:-delay]).max() > 1e-3 * np.abs(sim).max()
    if float32:
        with jax.enable_x64(False):
            ex32 = export.c_controller(m, m.gains, ctrl, float(m.scenario.dt), tmp_path / "f",
                                       float32=True)
        r32 = export.verify(ex32, first(m.scenario), key=jax.random.key(2), timing=False)
        assert r32.ok and r32.max_rel_error <= 1e-5, str(r32)


BILATERAL = [("ideal", "dob_function", 0), ("observer", "dob_robot", 1)]


@needs_cc
@pytest.mark.parametrize("force_sensor, estimator, delay", BILATERAL,
                         ids=[f"{c[0]}-{c[1]}-delay{c[2]}" for c in BILATERAL])
def test_a_bilateral_pair_exports_its_force_role(tmp_path, force_sensor, estimator, delay):
    """The bilateral pair's controller (roles motion and force): the force coordinate has no
    position term and its loop runs at every sample. Replayed through a push into a soft wall
    that turns 25 times stiffer, the hand's force measured by a force sensor or estimated by
    the reaction-force observer."""
    from fsmc.machines import bilateral

    m = fsmc.machines.get("bilateral")
    ctrl = m.controller(force_sensor=force_sensor, estimator=estimator, delay=delay)
    sc = bilateral.push(horizon=N * 1e-4).with_stiffness_step(0.6, 25.0)
    env = bilateral.wall(bilateral.SOFT_WALL).with_operator(m.operator)
    ex = export.c_controller(m, m.gains, ctrl, 1e-4, tmp_path / "c")
    assert ex.force_loop  # on with a force role
    report = export.verify(ex, sc, environment=env, key=jax.random.key(3), timing=False)
    assert report.warnings == "" and report.ok and report.max_rel_error <= 1e-12, str(report)
    source = (tmp_path / "c" / "fsmc_controller.c").read_text()
    assert "static const int FORCE_ROLE[FSMC_N] = {0, 1};" in source
    assert "static const double C[FSMC_N] = {300.0, 0.0};" in source
    # the force loop ran: the hand's and the wall's forces were read
    rec = np.loadtxt(tmp_path / "c" / "trajectory.csv", delimiter=",", skiprows=1)
    names = (tmp_path / "c" / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert rec[:, names.index("f_meas2")].max() > 50.0  # the step's wall force
    if force_sensor == "ideal":
        with jax.enable_x64(False):
            ex32 = export.c_controller(m, m.gains, ctrl, 1e-4, tmp_path / "f", float32=True)
            r32 = export.verify(ex32, sc, environment=env, key=jax.random.key(3), timing=False)
        assert r32.ok and r32.max_rel_error <= 1e-5, str(r32)


def test_values_out_of_floats_range_are_named_before_anything_is_written(tmp_path):
    m = fsmc.machines.get("paper")
    bad = [
        (m.plant, m.gains.replace(D=np.full(3, 1e39)), 1e-4, r"gains.D = \[1e\+39.*out of float's range"),
        (m.plant.replace(mass_nominal=np.full(3, 1e-50)), m.gains, 1e-4,
         r"plant.mass_nominal = \[1e-50.*rounded to float32 it is \[0.0"),
        (m.plant, m.gains, 1e-46, r"dt = 1e-46 s is out of float's range"),
    ]
    with jax.enable_x64(True):
        for plant, gains, dt, msg in bad:
            plant = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), plant)
            gains = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), gains)
            with pytest.raises(ValueError, match=msg):
                export.c_controller(plant, gains, m.controller(), dt, tmp_path / "never",
                                    float32=True)
            export.c_controller(plant, gains, m.controller(), dt, tmp_path / "double")  # fits double
    for out in ("", "  ", None, 3):
        with pytest.raises(ValueError, match="out_dir must be a folder path"):
            export.c_controller(m, out_dir=out)
    assert not (tmp_path / "never").exists()


def test_an_empty_gains_path_is_refused_not_read_as_none(tmp_path, capsys):
    for cmd in ("export", "analyze"):
        with pytest.raises(SystemExit) as err:
            cli.main([cmd, "--gains", "", "--out", str(tmp_path / cmd)])
        assert err.value.code == 2 and "must be a file path, got ''" in capsys.readouterr().err
        assert not (tmp_path / cmd).exists()


@needs_cc
@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None,
                    reason="no C++ compiler on this machine")
def test_the_header_links_from_cpp_and_replay_reads_a_quoted_header(tmp_path):
    import subprocess

    m = fsmc.machines.get("single_axis")
    ex = export.c_controller(m, out_dir=tmp_path / "c")
    cxx = shutil.which("g++") or shutil.which("c++")
    cc = export.verification.find_compiler()
    (tmp_path / "c" / "main.cpp").write_text(
        '#include "fsmc_controller.h"\n#include <cstdio>\nint main() {\n'
        '  fsmc_state s; double q[FSMC_N] = {0}, z[FSMC_N] = {0}, f[FSMC_N];\n'
        '  fsmc_init(&s, q, z); fsmc_step(&s, q, q, z, z, z, f);\n'
        '  std::printf("%g\\n", f[0]); return 0; }\n')
    subprocess.run([*cc, "-c", "fsmc_controller.c", "-o", "c.o"], cwd=ex.out_dir, check=True)
    subprocess.run([cxx, "main.cpp", "c.o", "-o", "main", "-lm"], cwd=ex.out_dir, check=True)
    assert subprocess.run(["./main"], cwd=ex.out_dir, capture_output=True, text=True,
                          check=True).stdout.strip() == "0"
    # a spreadsheet quotes the header's names: replay reads them as fsmc.data does
    rep = export.verify(ex, first(m.scenario, 200), timing=False)
    assert rep.ok
    text = (ex.out_dir / "trajectory.csv").read_text().splitlines()
    text[0] = ",".join(f'"{c}"' for c in text[0].split(","))
    (ex.out_dir / "quoted.csv").write_text("\n".join(text) + "\n")
    subprocess.run(["./replay", "quoted.csv", "quoted_forces.csv", "--no-timing"], cwd=ex.out_dir,
                   check=True)
    assert (ex.out_dir / "quoted_forces.csv").read_text() == (ex.out_dir / "forces.csv").read_text()
