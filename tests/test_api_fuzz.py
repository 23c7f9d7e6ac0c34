"""Property-based fuzzing of the public constructors and functions (hypothesis,
derandomised: the same cases on every run), and the explicit hostile cases.

Every case ends in a `ValueError` that names the field (or argument), or in a correct result:
a value that is accepted is stored as given (broadcast to its shape), and a run that is
accepted gives finite numbers or is flagged.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import fsmc
from fsmc._pytree import concrete

FUZZ = dict(derandomize=True, deadline=None, database=None,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

ODD = st.one_of(
    st.none(), st.booleans(), st.text(max_size=4), st.complex_numbers(allow_nan=False, max_magnitude=10),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, -0.0, 1e300, 1e-300, 2.0, 0.5,
                     np.float32(3.0), np.int64(4), np.bool_(True), "30", b"1", [1.0, 2.0],
                     [1.0, 2.0, 3.0], [[1.0] * 3] * 2, np.ones((2, 3)), np.array([1 + 1j] * 3),
                     np.array(["a"] * 3), jnp.ones(3, jnp.int32), (), object()]),
)


def _expected_ok(value, shape) -> bool:
    """Whether ``value`` is a real number / array of them that broadcasts to ``shape``."""
    if isinstance(value, (bool, np.bool_, str, bytes, dict)) or value is None:
        return False
    try:
        a = np.asarray(value)
    except Exception:  # noqa: BLE001
        return False
    if a.dtype.kind not in "fiu":
        return False
    return a.shape == () or a.shape == shape


@settings(max_examples=300, **FUZZ)
@given(record=st.sampled_from(["gains", "plant"]), field=st.data(), value=ODD)
def test_replace_names_the_field_or_stores_the_value(record, field, value):
    rec = fsmc.paper_gains() if record == "gains" else fsmc.paper_plant()
    name = field.draw(st.sampled_from(sorted(type(rec).specs())))
    shape = concrete(type(rec).specs()[name].shape, rec.n)  # (n,) per axis, here the paper's 3
    try:
        new = rec.replace(**{name: value})
    except ValueError as err:
        assert name in str(err), str(err)
        event("refused")
        return
    event("accepted")
    assert _expected_ok(value, shape) or np.shape(value) != shape, (name, value)
    got = np.asarray(getattr(new, name))
    want = np.broadcast_to(np.asarray(value, float), shape) if np.shape(value) in ((), shape) else None
    if want is not None:
        np.testing.assert_array_equal(got, want.astype(got.dtype))
        # shapes and values are checked at the entry points: a bad one is refused there by name
        try:
            fsmc.rollout.validate.check_gains(new) if record == "gains" else \
                fsmc.rollout.validate.check_plant(new)
        except ValueError as err:
            assert name in str(err)
    else:  # a wrong shape passes replace and is refused, by name, before any run
        check = fsmc.rollout.validate.check_gains if record == "gains" else fsmc.rollout.validate.check_plant
        with pytest.raises(ValueError, match=name):
            check(new)


ARGS = {
    "horizon": st.one_of(ODD, st.floats(-1, 1)), "dt": ODD, "amplitude": ODD, "frequency": ODD,
    "dis_std": ODD, "dis_hold_time": ODD,
}


@settings(max_examples=200, **FUZZ)
@given(arg=st.sampled_from(sorted(ARGS)), data=st.data())
def test_paper_scenario_names_the_argument(arg, data):
    value = data.draw(ARGS[arg])
    kw = {"horizon": 0.01, arg: value}
    try:
        sc = fsmc.paper_scenario(**kw)
    except ValueError as err:
        assert arg in str(err), str(err)
        event("refused")
        return
    event("accepted")
    v = float(value)
    assert math.isfinite(v) and not isinstance(value, (bool, np.bool_))
    if arg == "horizon":
        assert sc.n_steps == round(v / 1e-4) and abs(sc.n_steps * 1e-4 - v) < 1e-9


@settings(max_examples=150, **FUZZ)
@given(field=st.sampled_from(["q_ref", "qd_ref", "qdd_ref", "f_dis", "dt", "q0"]), value=ODD)
def test_from_arrays_names_the_signal(field, value):
    z = np.zeros((5, 3))
    kw = dict(dt=1e-4, q_ref=z, qd_ref=z, qdd_ref=z, f_dis=z)
    kw[field] = value
    dt = kw.pop("dt")
    try:
        sc = fsmc.Scenario.from_arrays(dt, **kw)
        fsmc.rollout.validate.check_scenario(sc)
    except ValueError as err:
        assert field in str(err), str(err)
        event("refused")
        return
    event("accepted")


@settings(max_examples=120, **FUZZ)
@given(arg=st.sampled_from(["estimator", "reaching", "saturation", "ideal_sensor", "smoothing",
                            "force_sensor", "contact_threshold", "dob_discretisation",
                            "function_map"]), value=ODD)
def test_controller_names_the_option(arg, value):
    try:
        fsmc.Controller(**{arg: value})
    except ValueError as err:
        assert arg in str(err), str(err)
        event("refused")
        return
    except TypeError:  # unhashable values for a frozen dataclass field would land here
        pytest.fail(f"Controller({arg}={value!r}) raised TypeError")
    event("accepted")


@settings(max_examples=100, **FUZZ)
@given(arg=st.sampled_from(["position", "stiffness", "damping", "width", "mode"]), value=ODD)
def test_environment_names_the_argument(arg, value):
    kw = dict(position=1e-6, stiffness=1e6, damping=1e3)
    kw[arg] = value
    try:
        env = fsmc.Environment.create(**kw)
        fsmc.rollout.validate.check_environment(env)
    except ValueError as err:
        assert arg in str(err), str(err)
        event("refused")
        return
    event("accepted")


@settings(max_examples=80, **FUZZ)
@given(value=ODD)
def test_function_map_names_the_matrix(value):
    try:
        fsmc.FunctionMap.linear(value)
    except ValueError as err:
        assert "matrix" in str(err) or "FunctionMap" in str(err), str(err)
        return
    assert not np.iscomplexobj(np.asarray(value)), "a complex matrix was accepted"
    assert np.linalg.matrix_rank(np.asarray(value, float)) == 3


def test_a_complex_function_map_is_refused_not_truncated():
    with pytest.raises(ValueError, match="must be real"):
        fsmc.FunctionMap.linear(np.eye(3) * (1 + 1j))
    with pytest.raises(ValueError, match="must be real"):
        fsmc.FunctionMap(matrix=((1j, 0, 0), (0, 1, 0), (0, 0, 1)))


PLANT, GAINS, SC = fsmc.paper_plant(), fsmc.paper_gains(), fsmc.paper_scenario(horizon=0.003)


@settings(max_examples=80, **FUZZ)
@given(what=st.sampled_from(["key", "controller", "environment", "plant", "gains", "scenario"]),
       value=ODD)
def test_simulate_names_the_argument_before_compiling(what, value):
    kw = dict(key=jax.random.key(0))
    args = dict(plant=PLANT, gains=GAINS, scenario=SC)
    if what in args:
        args[what] = value
    else:
        kw[what] = value
    try:
        out = fsmc.evaluate(args["plant"], args["gains"], args["scenario"], **kw)
    except ValueError as err:
        assert what in str(err), str(err)
        return
    assert np.isfinite(float(out["rms_error"])) or bool(out["diverged"])


@pytest.mark.parametrize("value", [[True, True], [True, False], np.array([True, False]),
                                   [[1.0, 2.0, True]], [np.True_, 2.0]])
def test_batch_gains_refuses_bools(value):
    with pytest.raises(ValueError, match=r"batch_gains: C must be numbers, got bools"):
        fsmc.batch_gains(C=value)


def test_sweep_keys_and_batches_are_checked():
    gains = fsmc.batch_gains(C=[10.0, 20.0])
    for bad, match in ((jnp.zeros((2, 2), jnp.float32), "keys"), (jax.random.split(jax.random.key(0), 0), "empty"),
                       (jax.random.key(0), "keys"), (np.ones((3, 2), np.int64), "keys")):
        with pytest.raises(ValueError, match=match):
            fsmc.sweep(PLANT, gains, SC, keys=bad, progress=False)
    uneven = gains.replace(D=jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="equal leading sizes"):
        fsmc.sweep(PLANT, uneven, SC, keys=jax.random.split(jax.random.key(0), 2), progress=False)


def test_explicit_hostile_cases():
    with pytest.raises(ValueError, match="C"):
        GAINS.replace(C=True)
    with pytest.raises(ValueError, match="C"):
        GAINS.replace(C="30")
    with pytest.raises(ValueError, match="C"):
        GAINS.replace(C=1 + 2j)
    with pytest.raises(ValueError, match="whole number of samples"):
        fsmc.paper_scenario(1.5e-4)
    assert fsmc.paper_scenario(np.float32(0.01)).n_steps == 100
    # a scenario made in float32, run with float64 gains: one dtype for the whole run
    with jax.enable_x64(False):
        sc32 = fsmc.paper_scenario(0.002)
    out = fsmc.evaluate(PLANT, GAINS, sc32)
    assert out["rms_error"].dtype == jnp.float64 and np.isfinite(float(out["rms_error"]))
    from fsmc.rollout import simulation

    assert simulation.trajectory_bytes(20_000_000, n_axes=3) > simulation.TRAJECTORY_WARN_BYTES  # 2,000 s


def test_a_trajectory_that_needs_gigabytes_warns(monkeypatch):
    from fsmc.rollout import simulation

    monkeypatch.setattr(simulation, "TRAJECTORY_WARN_BYTES", 1000)
    with pytest.warns(ResourceWarning, match="fsmc.evaluate"):
        fsmc.simulate(PLANT, GAINS, SC)
