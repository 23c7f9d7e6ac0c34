"""The default precision users run (float32) against the float64 run of the same loop.

The suite runs in float64 (tests/conftest.py); here the paper machine runs in float32 under
`jax.enable_x64(False)` and is compared with float64 on the same deterministic inputs (a
disturbance given as an array, so no random draw depends on the precision):

- ideal sensor: the trajectory agrees to about 1e-5 of its amplitude (float32's 6e-8
  resolution, accumulated over the run);
- quantised sensor: a reading that falls on the other side of a quantum edge changes the
  force, so single trajectories part; the metrics agree to the 3e-3 the README states.

Measured here (0.2 s): ideal-sensor trajectories 4e-7 to 6e-7 of the amplitude apart;
quantised RMS error and force 1e-5 to 2e-4 apart for the DOBs, 1.8e-3 and 2.7e-3 for eq. 8
("previous"), whose force follows every quantum step.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import fsmc

N = 2000  # 0.2 s at dt = 1e-4
ESTIMATORS = ("dob_function", "dob_robot", "previous")


def _inputs():
    t = np.arange(N) * 1e-4
    amp = np.array([2e-6, 1.5e-6, 2.5e-6])
    w = 2 * np.pi * 5.0
    q = amp * np.sin(w * t)[:, None]
    qd, qdd = amp * w * np.cos(w * t)[:, None], -amp * w * w * np.sin(w * t)[:, None]
    f_dis = np.repeat(np.random.default_rng(0).normal(0.0, 2.0, (N // 10, 3)), 10, axis=0)
    return q, qd, qdd, f_dis


def _run(x64: bool, estimator: str, ideal: bool):
    q, qd, qdd, f_dis = _inputs()
    with jax.enable_x64(x64):
        dtype = np.float64 if x64 else np.float32
        sc = fsmc.Scenario.from_arrays(1e-4, *(a.astype(dtype) for a in (q, qd, qdd, f_dis)))
        plant, gains = fsmc.paper_plant(), fsmc.paper_gains()
        ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=ideal)
        traj = fsmc.simulate(plant, gains, sc, controller=ctrl, key=jax.random.key(0))
        assert np.asarray(traj.q).dtype == dtype
        metrics = {m: float(getattr(fsmc.metrics, m)(traj)) for m in ("rms_error", "rms_force")}
        return np.asarray(traj.q, np.float64), metrics


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_float32_ideal_sensor_follows_the_float64_trajectory(estimator):
    q32, _ = _run(False, estimator, True)
    q64, _ = _run(True, estimator, True)
    scale = np.max(np.abs(q64))
    assert np.max(np.abs(q32 - q64)) <= 1e-5 * scale


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_float32_quantised_metrics_agree_with_float64(estimator):
    _, m32 = _run(False, estimator, False)
    _, m64 = _run(True, estimator, False)
    for name in m64:
        np.testing.assert_allclose(m32[name], m64[name], rtol=3e-3, err_msg=name)


def test_float32_disk_margins_agree_with_float64():
    """The multiloop disk margin in float32 (the D-scaling's start once put NaN in it where
    float32 rounds a weak coupling to an exact zero) against float64, per estimator; the
    float64 values checked against python-control in tests/test_robustness.py."""
    from fsmc import analysis as an

    for estimator in ESTIMATORS + ("none",):
        out = []
        for x64 in (False, True):
            with jax.enable_x64(x64):
                lin = an.linearize(fsmc.paper_plant(), fsmc.paper_gains(),
                                   controller=fsmc.Controller(estimator=estimator))
                dm = an.disk_margins(lin)
                out.append((np.asarray(dm.loop_at_a_time, np.float64), float(dm.multiloop)))
        (loop32, multi32), (loop64, multi64) = out
        assert np.isfinite(multi32) and np.all(np.isfinite(loop32)), estimator
        np.testing.assert_allclose(multi32, multi64, rtol=1e-4, err_msg=estimator)
        np.testing.assert_allclose(loop32, loop64, rtol=1e-4, err_msg=estimator)


def test_float32_transparency_band_agrees_with_float64():
    """H22 of a transparent pair is a difference of products that cancels at low frequency:
    evaluated in float32 its rounding read as a deviation, and the band of gains tuned for
    the stiff wall came out 0.012 Hz instead of 3.07 Hz. `transparency` evaluates H in
    float64 from the model (here a float32 linearisation)."""
    pair = fsmc.machines.get("bilateral")
    freqs = np.geomspace(0.01, 1000.0, 200)
    out = {}
    for gname, gains in (("start", pair.gains),
                         ("tuned", pair.gains.replace(g=[2213.55] * 2, g_v=[14422.4] * 2,
                                                      Gamma=[0.0, 0.18861], K_f=[0.0, 40.0]))):
        for x64 in (False, True):
            with jax.enable_x64(x64):
                lin = fsmc.linearize(pair.plant, gains, pair.controller())
                out[gname, x64] = fsmc.analysis.transparency(lin, freqs)
                # the free common mode's two poles at z = 1 are not read as an instability,
                # on the host and in JAX (the criterion the tuner uses)
                assert fsmc.analysis.pair_stable(lin, np) and bool(fsmc.analysis.pair_stable(lin))
                assert np.isfinite(float(fsmc.analysis.hybrid_deviation(
                    pair.plant, gains, pair.controller())))
        lo, hi = out[gname, False], out[gname, True]
        assert lo.band == hi.band > 0.1, (gname, lo.band, hi.band)
        np.testing.assert_allclose(lo.max_deviation, hi.max_deviation, rtol=1e-4)
    assert out["tuned", True].band > 10 * out["start", True].band  # tuned: 3.07 against 0.30 Hz
