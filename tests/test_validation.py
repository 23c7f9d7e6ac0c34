"""Bad input is rejected by name before compilation; divergence is flagged, not NaN."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc

PLANT, GAINS = fsmc.paper_plant(), fsmc.paper_gains()
SC = fsmc.paper_scenario(horizon=0.01)


def sim(plant=PLANT, gains=GAINS, sc=SC, **kw):
    return fsmc.simulate(plant, gains, sc, **kw)


@pytest.mark.parametrize("field", ["C", "Q", "g", "g_v"])
@pytest.mark.parametrize("value", [0.0, -3.0])
def test_non_positive_gain(field, value):
    with pytest.raises(ValueError, match=rf"Gains\.{field} must be positive.*{value:g}"):
        sim(gains=GAINS.replace(**{field: value}))


@pytest.mark.parametrize("field", ["mass", "mass_nominal"])
def test_non_positive_mass(field):
    with pytest.raises(ValueError, match=rf"Plant\.{field} must be positive.*-1"):
        sim(plant=PLANT.replace(**{field: [1500.0, -1.0, 1500.0]}))


@pytest.mark.parametrize("dt", [0.0, -1e-4])
def test_non_positive_dt(dt):
    with pytest.raises(ValueError, match=r"Scenario\.dt must be positive"):
        sim(sc=SC.replace(dt=dt))


def test_nan_rejected_by_name():
    with pytest.raises(ValueError, match=r"Gains\.D must be finite.*nan"):
        sim(gains=GAINS.replace(D=[50.0, float("nan"), 50.0]))
    q_ref = np.asarray(SC.q_ref).copy()
    q_ref[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"Scenario\.q_ref must be finite"):
        sim(sc=SC.replace(q_ref=q_ref))


def test_wrong_shapes():
    with pytest.raises(ValueError, match=r"Gains\.C has 2 entries but the plant has n = 3 axes"):
        sim(gains=GAINS.replace(C=jnp.ones(2)))
    with pytest.raises(ValueError, match=r"Gains\.C must have shape .*got \(4, 3\).*vmap"):
        sim(gains=GAINS.replace(C=jnp.ones((4, 3))))
    with pytest.raises(ValueError, match=r"Scenario\.f_dis has 5 samples but q_ref has 100"):
        sim(sc=SC.replace(f_dis=jnp.zeros((5, 3))))
    with pytest.raises(ValueError, match=r"Scenario\.qd_ref must have shape \(N, 3\)"):
        sim(sc=SC.replace(qd_ref=jnp.zeros((100, 2))))
    with pytest.raises(ValueError, match=r"key must be one PRNG key"):
        sim(key=jax.random.split(jax.random.key(0), 4))


def test_sizes_that_differ_from_the_plant_are_refused_naming_both():
    """A (4, 4) map, (N, 5) signals, (2,) gains or a (2,) environment with a three-axis plant."""
    with pytest.raises(ValueError, match=r"function map is \(4, 4\) but the plant has n = 3 axes"):
        sim(controller=fsmc.Controller(function_map=fsmc.FunctionMap.linear(np.eye(4))))
    five = jnp.zeros((100, 5))
    with pytest.raises(ValueError, match=r"Scenario\.q_ref must have shape \(N, 3\) .*n = 3 "
                                         r"axes\), got \(100, 5\)"):
        sim(sc=fsmc.Scenario.from_arrays(1e-4, five, five, five, five))
    with pytest.raises(ValueError, match=r"Gains\.C has 2 entries but the plant has n = 3 axes"):
        sim(gains=fsmc.Gains.create(2))
    with pytest.raises(ValueError, match=r"Environment\.position has 2 entries but the plant has "
                                         r"n = 3 axes"):
        fsmc.simulate(PLANT, GAINS, SC, environment=fsmc.Environment.create([0.0, 1.0], 1e6, 0.0))
    # and the other way round: the paper's default map needs three axes
    plant2 = fsmc.Plant.create(mass=[1.0, 2.0], force_limit=10.0)
    sc2 = fsmc.Scenario.from_arrays(1e-4, *(jnp.zeros((100, 2)),) * 4)
    with pytest.raises(ValueError, match=r"function map is \(3, 3\) but the plant has n = 2 axes"
                                         r".*FunctionMap\.linear"):
        fsmc.simulate(plant2, fsmc.Gains.create(2), sc2)
    with pytest.raises(ValueError, match=r"Plant\.viscous has shape \(3,\) but mass has n = 2"):
        fsmc.Plant.create(mass=[1.0, 2.0], force_limit=10.0, viscous=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"Gains\.D has shape \(3,\) but the machine has n = 2"):
        fsmc.Gains.create(2, D=[1.0, 2.0, 3.0])


def test_bad_controller_options():
    with pytest.raises(ValueError, match=r"Controller\.estimator must be one of .* got 'kalman'"):
        fsmc.Controller(estimator="kalman")
    with pytest.raises(ValueError, match=r"Controller\.saturation"):
        fsmc.Controller(saturation="soft")
    with pytest.raises(ValueError, match=r"Controller\.smoothing must be positive"):
        fsmc.Controller(smoothing=0.0)
    with pytest.raises(ValueError, match=r"Gains has no field 'c'"):
        GAINS.replace(c=1.0)


def test_rank_deficient_map_names_its_rank():
    with pytest.raises(ValueError, match=r"rank 2"):
        fsmc.FunctionMap.linear([[1, -1, 0], [1, 0, -1], [0, 1, -1]])
    with pytest.raises(ValueError, match="not booleans"):
        fsmc.FunctionMap.linear(np.eye(3, dtype=bool))


def test_scenario_builders_refuse_values_that_are_not_signals():
    from fsmc.machines import bilateral

    with pytest.raises(ValueError, match="frequency must be >= 0"):
        fsmc.references.sine(0.01, 1e-4, 1e-6, -2.0)
    with pytest.raises(ValueError, match="push depth must be a finite number, got nan"):
        bilateral.push(horizon=0.01, depth=float("nan"))
    with pytest.raises(ValueError, match="push t0 must be a finite number >= 0, got -0.1"):
        bilateral.push(horizon=0.01, t0=-0.1)
    with pytest.raises(ValueError, match="exploration amplitude must be a finite number"):
        bilateral.exploration(horizon=0.01, amplitude=float("inf"))


def test_errors_come_before_compilation():
    bad, sc = GAINS.replace(g_v=-1.0), fsmc.paper_scenario(horizon=0.0123)
    compiles = []
    listener = lambda event, d, **kw: compiles.append(event) if "backend_compile" in event else None
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        with pytest.raises(ValueError):
            sim(gains=bad, sc=sc)
        assert compiles == []
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def test_divergence_is_flagged_with_finite_output():
    # D dt = 100 makes eq. 8's discrete loop unstable; no saturation to contain it.
    plant = PLANT.replace(quantum=0.0, force_limit=1e30)
    gains = GAINS.replace(D=1e6)
    traj = sim(plant=plant, gains=gains, sc=fsmc.paper_scenario(horizon=0.05),
               controller=fsmc.Controller(estimator="previous", saturation="hard"))
    assert bool(traj.diverged)
    for name in ("q", "qd", "force", "sigma"):
        assert np.all(np.isfinite(np.asarray(getattr(traj, name)))), name
    assert float(np.max(np.abs(traj.q))) <= 1.0


def test_stable_run_is_not_flagged():
    assert not bool(sim().diverged)


@pytest.mark.parametrize("kwargs, match", [
    (dict(dis_hold_time=2.5e-4), "dis_hold_time"),   # 2.5 samples of 0.1 ms
    (dict(amplitude=float("nan")), "amplitude"),
    (dict(frequency=-1.0), "frequency"),
    (dict(dis_std=float("inf")), "dis_std"),
    (dict(horizon=True), "horizon"),
])
def test_paper_scenario_rejects_bad_settings_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fsmc.paper_scenario(**{"horizon": 0.01, **kwargs})
    assert fsmc.paper_scenario(0.01, dis_hold_time=3e-4).dis_hold == 3


def test_bools_are_not_numbers():
    with pytest.raises(ValueError, match="smoothing"):
        fsmc.Controller(smoothing=True)
    with pytest.raises(ValueError, match="segment"):
        fsmc.evaluate(PLANT, GAINS, SC, segment=True)


def test_a_run_of_one_sample_has_the_metrics_of_evaluate():
    """One sample: no force increment, so chattering is 0 from the trajectory as from the
    running sums (the trajectory's mean over an empty difference was NaN)."""
    sc = fsmc.paper_scenario(horizon=1e-4)
    traj = sim(sc=sc)
    got = fsmc.metrics.summary(traj)
    want = fsmc.evaluate(PLANT, GAINS, sc, metrics=("rms_error", "chattering"))
    assert got["chattering"] == 0.0 == float(want["chattering"])
    np.testing.assert_allclose(got["rms_error"], float(want["rms_error"]), rtol=1e-12)
