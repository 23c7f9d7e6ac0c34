"""The JAX CMA-ES of the tuner's global stage on closed-form objectives: it finds an interior
minimum, it reaches a minimum that lies on the box's edge (repair and penalty), and the
ensemble schedule of the global stage."""

import jax
import numpy as np
import pytest

from fsmc.tuning import cmaes as cj
from fsmc.tuning.search import min_simulations
from fsmc.tuning.stages import EXPLORE_GENERATIONS, global_members


def _run(f, d=4, lam=12, generations=150, seed=0):
    p = cj.params(d, lam)
    state = cj.init(np.full(d, 0.5), 0.3, jax.random.key(seed))
    for _ in range(generations):
        state, x = cj.ask_jit(state, p)
        xc, pen = cj.repair(x)
        state = cj.tell_jit(state, p, x, f(xc) + pen)
    return cj.answer(state)


def test_interior_minimum_is_found():
    c = np.array([0.3, 0.7, 0.55, 0.2])
    u = _run(lambda x: np.sum((x - c) ** 2 * [1, 4, 9, 16], axis=1))
    np.testing.assert_allclose(u, c, atol=1e-3)


def test_a_minimum_on_the_edge_is_reached():
    # unconstrained minimum outside the box in two coordinates: the box's minimum is the
    # projection [1, 0, 0.4, 1] (a separable quadratic)
    c = np.array([1.3, -0.2, 0.4, 1.05])
    u = _run(lambda x: np.sum((x - c) ** 2, axis=1))
    np.testing.assert_allclose(u, [1.0, 0.0, 0.4, 1.0], atol=1e-3)
    assert np.all((u >= 0) & (u <= 1))


def test_repair_projects_and_penalises_the_distance():
    x = np.array([[0.5, 1.2], [-0.1, 0.3]])
    xc, pen = cj.repair(x)
    np.testing.assert_array_equal(xc, [[0.5, 1.0], [0.0, 0.3]])
    np.testing.assert_allclose(pen, cj.BOUND_PENALTY * np.array([0.04, 0.01]))


@pytest.mark.parametrize("E", [1, 2, 8, 16])
def test_global_ensemble_schedule(E):
    budget = 9000
    early = global_members(E, 0, 0, budget)
    late_explore = global_members(E, EXPLORE_GENERATIONS, 100, budget)
    middle = global_members(E, 0, budget // 3 + 1, budget)
    final = global_members(E, 0, budget // 2, budget)
    if E == 1:
        assert early == middle == final == 1
    else:
        assert early == max(2, round(E / 4))
        assert late_explore == middle == max(2, round(E / 2))
        assert final == E
    # the smallest budget tune accepts holds one first generation plus the selection's share
    assert min_simulations(4, E) >= 12 * early
