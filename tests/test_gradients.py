"""Gradients through the whole rollout against central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc

# Quantisation has a straight-through gradient, which a finite difference cannot see, so the
# comparison uses an unquantised (but filtered) sensor: g_v then still shapes the loop.
PLANT = fsmc.paper_plant().replace(quantum=0.0)
SC = fsmc.paper_scenario(horizon=0.05)
KEY = jax.random.key(7)
BASE = fsmc.paper_gains()


def loss(log_gains, estimator):
    gains = BASE.replace(**{k: jnp.exp(v) for k, v in log_gains.items()})
    traj = fsmc.simulate(PLANT, gains, SC, controller=fsmc.Controller(estimator=estimator), key=KEY)
    return jnp.log(fsmc.metrics.rms_error(traj)) + 1e-3 * fsmc.metrics.rms_force(traj)


@pytest.mark.parametrize("estimator", ("dob_function", "previous"))
def test_gradient_matches_central_differences(estimator):
    names = ("C", "D", "g", "g_v")
    x0 = {k: jnp.log(getattr(BASE, k)) for k in names}
    grad = jax.jit(jax.grad(loss), static_argnums=1)(x0, estimator)
    f = jax.jit(loss, static_argnums=1)
    rng = np.random.default_rng(0)
    for name in names:
        assert np.all(np.isfinite(np.asarray(grad[name]))), name
        # along a random direction in this parameter's three coordinates
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        h = 1e-5
        xp = dict(x0, **{name: x0[name] + h * v})
        xm = dict(x0, **{name: x0[name] - h * v})
        fd = (float(f(xp, estimator)) - float(f(xm, estimator))) / (2 * h)
        ad = float(jnp.dot(grad[name], v))
        assert abs(ad - fd) <= 1e-5 + 1e-4 * abs(fd), (name, ad, fd)


def test_a_metric_that_is_zero_throughout_has_a_zero_gradient_not_nan():
    """A run that tracks exactly (an axis held where it starts, no friction or gravity): the
    RMS error and force are 0 for all nearby gains, so the gradient is 0 (central differences);
    sqrt's infinite slope at 0 made it NaN."""
    plant = fsmc.Plant.create(mass=[2.0, 2.4], force_limit=200.0)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.identity(2))
    z = np.zeros((100, 2))
    sc = fsmc.Scenario.from_arrays(1e-4, z + 1e-3, z, z, z)
    gains = fsmc.Gains.create(2)
    for metric in ("rms_error", "rms_force"):
        for mode in ("forward", "reverse"):
            v, g = fsmc.value_and_grad(plant, gains, sc, controller=ctrl, metric=metric, mode=mode)
            assert float(v) == 0.0
            for k in ("C", "D", "g", "g_v"):
                np.testing.assert_array_equal(np.asarray(g[k]), 0.0, err_msg=f"{metric} {mode} {k}")
    grad = jax.grad(lambda gg: fsmc.metrics.rms_error(fsmc.simulate(plant, gg, sc, controller=ctrl)))(gains)
    np.testing.assert_array_equal(np.asarray(grad.C), 0.0)
    bump = lambda c: float(fsmc.evaluate(plant, gains.replace(C=c), sc, controller=ctrl)["rms_error"])
    C = np.asarray(gains.C)
    assert bump(C * 1.01) == bump(C * 0.99) == 0.0  # the central difference is 0
