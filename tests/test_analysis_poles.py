"""Closed-loop poles from `fsmc.linearize` (exact model, ideal sensor, linear reaching).

- The loop without estimator has the sampled-data poles of eq. 7 (closed form below), a
  little off eq. 7's continuous -D and -C/Q.
- The "exact" DOB discretisation adds one pole at exactly -g and leaves the others there;
  the "sampled" one moves them (at C 400, D 600, g 2000 into a complex pair).
- Eq. 7 in the time domain: the poles of a fitted initial-offset response agree with
  `linearize` and with eq. 7's sampled-data poles for the exact DOB, not for the sampled.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an

DT = 1e-4
SETS = {"paper": (30.0, 50.0, 500.0), "fast": (400.0, 600.0, 2200.0), "fast_g2000": (400.0, 600.0, 2000.0)}
PLANT = an.compare.exact_model(fsmc.paper_plant())


def ctrl(estimator, form="sampled"):
    return fsmc.Controller(estimator=estimator, ideal_sensor=True, dob_discretisation=form)


def distinct(s):
    """The distinct values of a pole list whose entries come in threes (one per coordinate)."""
    s = np.asarray(s)
    keys = np.round(s.real, 6) + 1j * np.round(s.imag, 6)
    groups = [s[keys == k] for k in np.unique(keys)]
    assert all(g.size == 3 for g in groups)
    return np.array([g.mean() for g in groups])


@pytest.fixture(scope="module")
def poles():
    """Continuous-equivalent poles of one coordinate (the three are identical) per
    configuration and gain set (one compiled linearisation per configuration)."""
    out = {}
    for name, c in {"none": ctrl("none"), "sampled": ctrl("dob_function", "sampled"),
                    "exact": ctrl("dob_function", "exact")}.items():
        for key, (C, D, g) in SETS.items():
            p = an.poles(an.linearize(PLANT, fsmc.paper_gains(C=C, D=D, g=g), controller=c))
            out[name, key] = distinct(np.asarray(p.s)[~np.asarray(p.delay)])
    return out


def close(a, b, rtol):
    a, b = np.sort_complex(np.asarray(a, complex)), np.sort_complex(np.asarray(b, complex))
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= rtol * np.abs(b)))


@pytest.mark.parametrize("key", SETS)
def test_loop_without_estimator_has_eq7s_sampled_data_poles(poles, key):
    C, D, _ = SETS[key]
    sampled_eq7 = an.compare.eq7_sampled_poles(C, 1.0, D, DT)
    assert close(poles["none", key], sampled_eq7, 1e-9)
    # sampling moves eq. 7's continuous poles by O(D dt): 0.6 % at the paper gains, 9 % at D 600
    off = np.abs(np.sort(sampled_eq7.real) - np.sort([-D, -C])) / np.sort([D, C])[::-1]
    assert np.max(off) < (0.007 if key == "paper" else 0.1)


@pytest.mark.parametrize("key", ("paper", "fast", "fast_g2000"))
def test_exact_dob_adds_a_pole_at_minus_g_and_keeps_the_others(poles, key):
    C, D, g = SETS[key]
    expected = np.append(poles["none", key], -g)
    assert close(poles["exact", key], expected, 1e-9)  # measured: 5e-11 at the paper gains
    assert not close(poles["sampled", key], expected, 0.005)


def test_exact_dob_poles_are_eq7s_at_the_paper_gains(poles):
    assert close(poles["exact", "paper"], [-50.0, -30.0, -500.0], 0.01)
    assert not close(poles["sampled", "paper"], [-50.0, -30.0, -500.0], 0.01)  # -46.7, -31.3, -515.3


def test_sampled_dob_gives_a_complex_pair_at_g_2000(poles):
    s = poles["sampled", "fast_g2000"]
    assert np.sum(np.abs(s.imag) > 50.0) == 2  # about -447 +- 114j
    assert np.all(np.abs(poles["exact", "fast_g2000"].imag) < 1e-6)


def ar2_poles(e):
    """Poles [1/s] of the least-squares second-order recursion e_(k+2) = a1 e_(k+1) + a0 e_k."""
    X = np.stack([e[1:-1], e[:-2]], axis=1)
    (a1, a0), *_ = np.linalg.lstsq(X, e[2:], rcond=None)
    return np.log(np.roots([1.0, -a1, -a0]).astype(complex)) / DT


@pytest.mark.parametrize("form", ("exact", "sampled"))
def test_eq7_poles_from_a_fitted_time_response(poles, form):
    """Eq. 7's error dynamics, measured: an initial offset decays with two poles. The fitted
    poles equal `linearize`'s and eq. 7's sampled-data poles to 0.5 % for the exact DOB; for
    the sampled DOB at C 400, D 600, g 2000 the response is not eq. 7's and the test fails."""
    C, D, g = SETS["fast_g2000"]
    gains = fsmc.paper_gains(C=C, D=D, g=g)
    n = 25_000  # the length of the frequency-response test's runs: the same compiled loop
    z = np.zeros((n, 3))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, z, q0=jnp.array([1e-10, 0.0, 0.0]), qd0=jnp.zeros(3))
    traj = fsmc.simulate(PLANT, gains, sc, controller=ctrl("dob_function", form))
    # z coordinate, 40 ms (15 time constants); the offset is small enough for the smooth
    # saturation to be linear (0.4 mN per leg at first)
    e = np.asarray(traj.phi - traj.phi_ref)[:400, 0]
    fitted = ar2_poles(e)
    eq7 = an.compare.eq7_sampled_poles(C, 1.0, D, DT)
    slow = poles[form, "fast_g2000"]
    slow = slow[np.argsort(-slow.real)][:2]  # linearize's two slowest poles
    ok = close(fitted, eq7, 0.005) and close(slow, eq7, 0.005)
    if form == "exact":
        assert ok
        assert close(fitted, slow, 1e-6)
    else:
        assert not ok  # eq. 7 does not hold for the sampled form here
        assert not close(slow, eq7, 0.05)  # -447 +- 114j, against -653.5 and -386.7
