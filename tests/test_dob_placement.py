"""Robot-space and function-space DOB: identical for equal bandwidths, different otherwise."""

import jax
import numpy as np

import fsmc

SC = fsmc.paper_scenario(horizon=0.5)
PLANT = fsmc.paper_plant()
KEY = jax.random.key(3)


def run(estimator, gains):
    return fsmc.simulate(PLANT, gains, SC, controller=fsmc.Controller(estimator=estimator), key=KEY)


def test_equal_bandwidths_give_the_same_trajectory():
    gains = fsmc.paper_gains()
    a, b = run("dob_function", gains), run("dob_robot", gains)
    scale = float(np.max(np.abs(a.q)))
    # identical up to float64 rounding (the map commutes with the scalar filter)
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), atol=1e-9 * scale)
    np.testing.assert_allclose(np.asarray(a.force), np.asarray(b.force), atol=1e-7, rtol=1e-7)
    np.testing.assert_allclose(np.asarray(a.d_hat), np.asarray(b.d_hat), atol=1e-7, rtol=1e-7)


def test_unequal_bandwidths_differ_measurably():
    gains = fsmc.paper_gains().replace(g=[500.0, 50.0, 50.0])
    a, b = run("dob_function", gains), run("dob_robot", gains)
    diff = float(np.max(np.abs(np.asarray(a.q) - np.asarray(b.q))))
    ea, eb = float(fsmc.metrics.rms_error(a)), float(fsmc.metrics.rms_error(b))
    # measurably: far above rounding (1e-9 of the 2e-6 m motion) ...
    assert diff > 1e-3 * 2e-6
    # ... and visible in the metric
    assert abs(ea - eb) > 0.01 * min(ea, eb)
