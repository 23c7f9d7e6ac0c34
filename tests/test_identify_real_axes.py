"""Identification of a real axis from a record with excitation: the two-inertia resonance,
its damping and the actuator lag's bandwidth, fitted by the open-loop replay through the real
axis (`fsmc.identify` with a plant0 that has those terms), from a closed-loop run of a stage
excited by a multisine disturbance (recorded, as a test bench's shaker or force injection
would be). The truth is the simulator's plant; the start is 25-35 % off."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import fsmc
from fsmc.identification.identify import identify

DT, N = 1e-4, 10000
PARAMS = ("coupling_stiffness", "coupling_damping", "actuator_bandwidth")


def stage(**over):
    fields = dict(mass=[2.0], mass_nominal=3.0, force_limit=100.0, viscous=5.0, quantum=1e-8,
                  load_mass=1.0, coupling_stiffness=2e6, coupling_damping=100.0,
                  actuator_bandwidth=2 * np.pi * 300.0)
    fields.update(over)
    return fsmc.Plant.create(**fields)


def record(plant, sensor_location):
    rng = np.random.default_rng(0)
    t = np.arange(N) * DT
    freqs = np.geomspace(5.0, 800.0, 40)  # through the resonance (276 Hz) and the lag (300 Hz)
    f_dis = 0.3 * np.cos(2 * np.pi * freqs[None, :] * t[:, None]
                         + rng.uniform(0, 2 * np.pi, 40)).sum(axis=1)[:, None]
    z = np.zeros((N, 1))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, f_dis)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.linear([[1.0]]),
                           sensor_location=sensor_location)
    tr = fsmc.simulate(plant, fsmc.Gains.create(1), sc, controller=ctrl)
    assert not bool(tr.diverged)
    return dict(dt=DT, q_meas=np.asarray(tr.q_meas), force=np.asarray(tr.force), f_dis=f_dis)


def resonance(p):
    m, ml, k = (float(np.asarray(getattr(p, f))[0]) for f in ("mass", "load_mass",
                                                              "coupling_stiffness"))
    return np.sqrt(k * (1 / m + 1 / ml))


def damping_ratio(p):
    m, ml, k, c = (float(np.asarray(getattr(p, f))[0]) for f in (
        "mass", "load_mass", "coupling_stiffness", "coupling_damping"))
    return c / (2 * np.sqrt(k * m * ml / (m + ml)))


@pytest.mark.parametrize("sensor_location", ("motor", "load"))
def test_identify_resonance_damping_and_lag(sensor_location):
    with jax.enable_x64(True):
        true = stage()
        rec = record(true, sensor_location)
        start = true.replace(coupling_stiffness=1.5e6, coupling_damping=135.0,
                             actuator_bandwidth=2 * np.pi * 220.0)
        fit = identify(start, rec, params=PARAMS, progress=False,
                       sensor_location=sensor_location)
    assert fit.converged
    assert abs(resonance(fit.plant) / resonance(true) - 1) < 0.02
    assert abs(damping_ratio(fit.plant) / damping_ratio(true) - 1) < 0.10
    w_fit = float(np.asarray(fit.plant.actuator_bandwidth)[0])
    assert abs(w_fit / float(np.asarray(true.actuator_bandwidth)[0]) - 1) < 0.05
    # honest standard errors: the truth within 4 of them, each positive and finite
    for p in PARAMS:
        err = abs(float(np.asarray(getattr(fit.plant, p))[0]) - float(np.asarray(getattr(true, p))[0]))
        sd = float(np.asarray(fit.std[p])[0])
        assert np.isfinite(sd) and sd > 0
        assert err <= 4 * sd + 1e-12 * abs(float(np.asarray(getattr(true, p))[0])), (p, err, sd)
    # the report keeps the real-axis terms
    rep = fit.report()
    assert "coupling_stiffness" in rep["plant"] and "load_mass" in rep["plant"]
    assert "coupling_stiffness = " in fit.plant_toml()


@pytest.mark.parametrize("sensor_location", ("motor", "load"))
def test_closed_loop_replay_compares_the_recorded_side(sensor_location):
    """The closed-loop replay simulates the recorded run and compares the side the sensor
    read: at the true plant the residual is the quantiser's (a motor record compared with the
    load's position once left 5e-5 m of the transmission's deflection), and a fit of the
    stiffness from 25 % off recovers it from the motor's record."""
    with jax.enable_x64(True):
        true = stage(actuator_bandwidth=None, quantum=1e-9)
        t = np.arange(4000) * DT
        q_ref = (2e-5 * np.sin(2 * np.pi * 3.0 * t) + 2e-7 * np.sin(2 * np.pi * 250.0 * t))[:, None]
        ref = fsmc.references.Reference(q_ref, np.gradient(q_ref, DT, axis=0),
                                        np.gradient(np.gradient(q_ref, DT, axis=0), DT, axis=0))
        sc = fsmc.Scenario.from_reference(ref, DT)
        ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.identity(1),
                               sensor_location=sensor_location)
        # gains the non-collocated (load-sensed) loop is stable with (C 200 puts a pole at
        # |z| = 1.04 there: a limit cycle, chaotic in the last bits of the plant's numbers)
        gains = fsmc.Gains.create(1, C=50.0, D=100.0, g=300.0)
        tr = fsmc.simulate(true, gains, sc, controller=ctrl)
        rec = dict(dt=DT, q_meas=np.asarray(tr.q_meas), q_ref=ref.q, qd_ref=ref.qd,
                   qdd_ref=ref.qdd)
        at_truth = identify(true, rec, params=("coupling_stiffness",), mode="closed_loop",
                            gains=gains, controller=ctrl, iterations=0, progress=False,
                            sensor_location=sensor_location)
        assert float(np.max(at_truth.residual_rms)) < 1e-9  # the 1 nm quantiser
        if sensor_location == "load":  # the loop holds the load on its reference whatever
            return                      # the stiffness: the record says little about k
        fit = identify(true.replace(coupling_stiffness=1.5e6), rec,
                       params=("coupling_stiffness",), mode="closed_loop", gains=gains,
                       controller=ctrl, progress=False, sensor_location=sensor_location)
    k = float(np.asarray(fit.plant.coupling_stiffness)[0])
    assert abs(k / 2e6 - 1) < 0.01, k


def test_real_axis_params_need_a_plant_with_those_terms():
    with pytest.raises(ValueError, match="real-axis terms"):
        identify(fsmc.Plant.create(mass=[2.0], force_limit=100.0),
                 dict(dt=DT, q_meas=np.zeros((100, 1)), force=np.zeros((100, 1))),
                 params=("coupling_stiffness",), progress=False)
    with pytest.raises(ValueError, match="sensor_location"):
        identify(stage(), dict(dt=DT, q_meas=np.zeros((100, 1)), force=np.zeros((100, 1))),
                 params=("coupling_stiffness",), progress=False, sensor_location="shaft")
