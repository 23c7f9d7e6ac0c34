"""vmap over gains, plants and keys equals separate runs; new gain values do not recompile."""

import jax
import jax.numpy as jnp
import numpy as np

import fsmc

SC = fsmc.paper_scenario(horizon=0.05)
PLANT = fsmc.paper_plant()
GAINS = fsmc.paper_gains()
CTRL = fsmc.Controller()


def stack(items):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def assert_same(batched, singles):
    for i, single in enumerate(singles):
        for name in ("q", "force", "sigma", "d_hat", "phi"):
            np.testing.assert_allclose(
                np.asarray(getattr(batched, name)[i]), np.asarray(getattr(single, name)),
                rtol=1e-10, atol=1e-14, err_msg=name)


def test_vmap_over_gains():
    gs = [GAINS.replace(C=c, D=d) for c, d in ((10.0, 30.0), (30.0, 50.0), (80.0, 120.0))]
    sim = lambda g: fsmc.simulate(PLANT, g, SC, controller=CTRL, key=jax.random.key(0))
    assert_same(jax.vmap(sim)(stack(gs)), [sim(g) for g in gs])


def test_vmap_over_plants():
    ps = [PLANT.replace(mass=PLANT.mass * s, coulomb=PLANT.coulomb * s) for s in (0.8, 1.0, 1.3)]
    sim = lambda p: fsmc.simulate(p, GAINS, SC, controller=CTRL, key=jax.random.key(0))
    assert_same(jax.vmap(sim)(stack(ps)), [sim(p) for p in ps])


def test_vmap_over_keys_and_keys_matter():
    keys = jax.random.split(jax.random.key(5), 3)
    sim = lambda k: fsmc.simulate(PLANT, GAINS, SC, controller=CTRL, key=k)
    batched = jax.vmap(sim)(keys)
    assert_same(batched, [sim(k) for k in keys])
    assert not np.allclose(np.asarray(batched.q[0]), np.asarray(batched.q[1]))


def test_vmap_over_scenarios():
    scs = [SC.replace(q0=jnp.full(3, x)) for x in (0.0, 1e-7, -2e-7)]
    sim = lambda s: fsmc.simulate(PLANT, GAINS, s, controller=CTRL, key=jax.random.key(0))
    assert_same(jax.vmap(sim)(stack(scs)), [sim(s) for s in scs])


def test_new_gain_values_do_not_recompile():
    compiles = []

    def listener(event, duration, **kw):
        if "backend_compile" in event:
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        sc = fsmc.paper_scenario(horizon=0.01)
        fsmc.simulate(PLANT, GAINS, sc, controller=CTRL).q.block_until_ready()
        before = len(compiles)
        for c in (12.0, 17.0, 45.0):
            fsmc.simulate(PLANT, GAINS.replace(C=c, g=10 * c), sc, controller=CTRL,
                          key=jax.random.key(int(c))).q.block_until_ready()
        assert len(compiles) == before
        # whereas a new static choice does compile (the counter works)
        fsmc.simulate(PLANT, GAINS, sc, controller=CTRL.replace(saturation="hard")).q.block_until_ready()
        assert len(compiles) > before
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
