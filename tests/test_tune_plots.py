"""Sweep and tuning figures draw the data they are given; the explorer's update reruns the
simulation with new gains and reports its metrics without recompiling."""

import jax
import numpy as np
import pytest
from matplotlib.collections import QuadMesh
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

import fsmc
from fsmc.viz import tune_plots
from fsmc.viz import widgets
from fsmc.tuning.result import TuneResult


def fake_result(points=7):
    rng = np.random.default_rng(0)
    hist = np.minimum.accumulate(-18.0 + rng.normal(size=points) * 0.1)
    gh = {p: np.exp(rng.normal(size=(points, 3))) * s for p, s in (("C", 30.0), ("D", 50.0), ("g", 500.0))}
    return TuneResult(gains=fsmc.paper_gains(), history=hist,
                      history_simulations=np.arange(1, points + 1) * 16, gains_history=gh,
                      holdout_before={"rms_error": 2e-8}, holdout_after={"rms_error": 1e-8},
                      simulations=120, params=("C", "D", "g"), selected=("polyak",),
                      stages=[dict(stage="probe", simulations=48), dict(stage="select", simulations=112)])


# ---------------------------------------------------------------- heatmap

def test_heatmap_draws_the_grid_cell_for_cell_on_log_axes():
    x = np.geomspace(3.0, 300.0, 5)
    y = np.geomspace(5.0, 500.0, 4)
    xx, yy = np.meshgrid(x, y)
    values = 1.0 / (xx * yy)  # smallest at the top right corner
    fig = tune_plots.heatmap(values, x, y, "C", "D", "RMS", cbar_label="nm", mark=(30.0, 50.0))
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    np.testing.assert_array_equal(np.asarray(mesh.get_array()).reshape(values.shape), values)
    assert isinstance(mesh.norm, LogNorm)
    assert (mesh.norm.vmin, mesh.norm.vmax) == (values.min(), values.max())
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    # cell edges at geometric midpoints: each centre is the geometric mean of its edges
    coords = mesh.get_coordinates()  # (ny + 1, nx + 1, 2)
    ex, ey = coords[0, :, 0], coords[:, 0, 1]
    np.testing.assert_allclose(np.sqrt(ex[1:] * ex[:-1]), x, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(ey[1:] * ey[:-1]), y, rtol=1e-12)
    # markers: the best cell (the grid's minimum) and the reference point
    points = {tuple(np.ravel(l.get_xdata())) + tuple(np.ravel(l.get_ydata())) for l in ax.lines}
    assert (x[-1], y[-1]) in points
    assert (30.0, 50.0) in points


def test_heatmap_masks_non_finite_cells_and_finds_the_best_finite_one():
    x, y = np.array([1.0, 10.0, 100.0]), np.array([1.0, 10.0])
    values = np.array([[3.0, 2.0, np.inf], [4.0, np.nan, 5.0]])
    fig = tune_plots.heatmap(values, x, y, "a", "b", log=False, log_axes=False)
    ax = fig.axes[0]
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    arr = mesh.get_array().reshape(values.shape)
    np.testing.assert_array_equal(np.ma.getmaskarray(arr), ~np.isfinite(values))
    assert ax.get_xscale() == "linear"
    (best,) = [l for l in ax.lines if l.get_marker() == "*"]
    assert (best.get_xdata()[0], best.get_ydata()[0]) == (10.0, 1.0)


@pytest.mark.parametrize("values, x, y, match", [
    (np.ones((3, 2)), [1.0, 2.0, 3.0], [1.0, 2.0], "shape"),
    (np.ones((2, 3)), [3.0, 2.0, 1.0], [1.0, 2.0], "increasing"),
    (np.ones((2, 3)), [0.0, 2.0, 3.0], [1.0, 2.0], "log_axes"),
])
def test_heatmap_rejects_bad_input(values, x, y, match):
    with pytest.raises(ValueError, match=match):
        tune_plots.heatmap(values, x, y, "x", "y")


def test_sweep_curves_draws_the_mean_over_draws():
    x = np.array([10.0, 100.0, 1000.0])
    a = np.array([[1.0, 3.0], [2.0, 4.0], [5.0, 7.0]])
    fig = tune_plots.sweep_curves(x, {"A": a, "B": 2 * a}, "g", "err")
    lines = fig.axes[0].lines
    np.testing.assert_array_equal(lines[0].get_ydata(), [2.0, 3.0, 6.0])
    np.testing.assert_array_equal(lines[1].get_ydata(), [4.0, 6.0, 12.0])
    np.testing.assert_array_equal(lines[0].get_xdata(), x)


# ---------------------------------------------------------------- tuning results

def test_loss_curve_draws_the_best_loss_against_simulations_and_marks_the_stages():
    res = fake_result()
    ax = tune_plots.loss_curve(res).axes[0]
    (curve,) = [l for l in ax.lines if len(l.get_xdata()) == len(res.history)]
    np.testing.assert_array_equal(curve.get_ydata(), res.history)
    np.testing.assert_array_equal(curve.get_xdata(), res.history_simulations)
    marks = sorted(l.get_xdata()[0] for l in ax.lines if l.get_linestyle() == ":")
    assert marks == [48, 112]


def test_loss_curve_and_gains_history_reject_an_empty_result():
    res = fake_result()
    rs = TuneResult(**{**res.__dict__, "history": np.zeros(0), "history_simulations": np.zeros(0),
                       "gains_history": {}})
    with pytest.raises(ValueError, match="history"):
        tune_plots.loss_curve(rs)
    with pytest.raises(ValueError, match="history"):
        tune_plots.gains_history(rs)


def test_gains_history_one_log_panel_per_field_with_every_coordinate():
    res = fake_result()
    fig = tune_plots.gains_history(res, gains0=fsmc.paper_gains())
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == ["C", "D", "g"]
    for ax, p in zip(axes, res.params):
        assert ax.get_yscale() == "log"
        a = res.gains_history[p]
        curves = [l for l in ax.lines if len(l.get_xdata()) == a.shape[0]]
        assert {tuple(l.get_ydata()) for l in curves} == {tuple(a[:, j]) for j in range(3)}
        np.testing.assert_array_equal(curves[0].get_xdata(), res.history_simulations)
        refs = [l for l in ax.lines if len(l.get_xdata()) == 2]
        assert {l.get_ydata()[0] for l in refs} == {float(np.asarray(getattr(fsmc.paper_gains(), p))[0])}


def test_convergence_and_pareto_figures_draw_their_data():
    res = fake_result()
    fig = tune_plots.convergence({"tuned": res, "cmaes": res}, curves={
        "tuned": {"simulations": [16, 112], "rms_error": [2e-9, 1e-9]}})
    assert len(fig.axes) == 2
    (line,) = [l for l in fig.axes[1].lines if len(l.get_xdata()) == 2]
    np.testing.assert_allclose(line.get_ydata(), [2.0, 1.0])  # nm
    front = {"error": "rms_error", "effort": "rms_force", "start": {"rms_error": 4e-9, "rms_force": 3.0},
             "points": [{"rms_error": 1e-9, "rms_force": 9.0, "non_dominated": True},
                        {"rms_error": 3e-9, "rms_force": 2.0, "non_dominated": True},
                        {"rms_error": 5e-9, "rms_force": 9.5, "non_dominated": False}]}
    ax = tune_plots.pareto(front).axes[0]
    (nd,) = [l for l in ax.lines if l.get_label() == "non-dominated"]
    np.testing.assert_allclose(nd.get_xdata(), [2.0, 9.0])
    assert ax.get_xscale() == "log"
    assert ax.get_ylabel() == "rms error [nm] (held-out)"
    np.testing.assert_allclose(nd.get_ydata(), [3.0, 1.0])  # nm
    # a bilateral study's front: the force error in N, not nanometres
    force = {"error": "force_error", "effort": "rms_force",
             "start": {"force_error": 1.05, "rms_force": 3.6},
             "points": [{"force_error": 0.17, "rms_force": 4.6, "non_dominated": True},
                        {"force_error": 1.6, "rms_force": 3.5, "non_dominated": True}]}
    ax = tune_plots.pareto(force).axes[0]
    (nd,) = [l for l in ax.lines if l.get_label() == "non-dominated"]
    np.testing.assert_allclose(nd.get_ydata(), [1.6, 0.17])
    assert ax.get_ylabel() == "force error [N] (held-out)"
    from fsmc.app.jobs import pareto_error

    assert pareto_error("force_error") == "force_error"
    assert pareto_error(["force_error", "hybrid_deviation"]) == "force_error"
    assert pareto_error(["rms_force", "chattering"]) == pareto_error(None) == "rms_error"


# ---------------------------------------------------------------- trajectories and explorer

PLANT = fsmc.paper_plant()
SC = fsmc.paper_scenario(horizon=0.02)
CTRL = fsmc.Controller()
KEY = jax.random.key(3)


def test_holdout_trajectories_draw_the_function_space_error_and_forces():
    before = fsmc.simulate(PLANT, fsmc.paper_gains(), SC, controller=CTRL, key=KEY)
    after = fsmc.simulate(PLANT, fsmc.paper_gains(C=90.0, D=150.0), SC, controller=CTRL, key=KEY)
    fig = tune_plots.holdout_trajectories(before, after, stride=1)
    axes = fig.axes
    assert len(axes) == 4
    for i in range(3):
        lines = axes[i].lines[:2]
        for l, traj in zip(lines, (before, after)):
            # independent reduction: T q - T q_ref with the eq. 26 matrix, in nm
            T = np.array([[1, 1, 1], [1, -1, 0], [1, 0, -1]], float)
            err = (np.asarray(traj.q) - np.asarray(traj.q_ref)) @ T.T
            np.testing.assert_allclose(l.get_ydata(), 1e9 * err[:, i], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(l.get_xdata(), np.asarray(traj.t))
    forces = [l for l in axes[3].lines if len(l.get_xdata()) == SC.n_steps]
    assert len(forces) == 6
    np.testing.assert_array_equal(forces[3].get_ydata(), np.asarray(after.force)[:, 0])


def test_explorer_update_reruns_the_simulation_without_recompiling():
    update, ui = widgets.make_explorer(PLANT, SC, CTRL, KEY)
    assert set(ui) >= {"C", "D", "g", "g_v", "ui"}
    compiles = []

    def listener(event, duration, **kw):
        if "backend_compile" in event:
            compiles.append(event)

    settings = [(30.0, 50.0, 500.0, 1000.0), (120.0, 80.0, 2000.0, np.array([300.0, 400.0, 500.0]))]
    fig, m = update(*settings[0])  # compiles (at most) once
    assert isinstance(fig, Figure)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        results = [update(*s) for s in settings]
        assert compiles == []
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)

    T = np.array([[1, 1, 1], [1, -1, 0], [1, 0, -1]], float)
    for (C, D, g, g_v), (fig, m) in zip(settings, results):
        gains = fsmc.paper_gains(C=C, D=D, g=g, g_v=g_v)
        traj = fsmc.simulate(PLANT, gains, SC, controller=CTRL, key=KEY)
        ref = fsmc.metrics.summary(traj)
        assert m == pytest.approx(ref, rel=1e-12, abs=0)
        # and against a plain numpy reduction of the same run
        err = (np.asarray(traj.q) - np.asarray(traj.q_ref)) @ T.T
        assert m["rms_error"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
        assert m["rms_force"] == pytest.approx(np.sqrt(np.mean(np.asarray(traj.force) ** 2)), rel=1e-12)
    assert results[0][1]["rms_error"] != results[1][1]["rms_error"]


def test_explorer_slider_reruns_with_the_slider_values():
    update, ui = widgets.make_explorer(PLANT, SC, CTRL, KEY)
    assert (ui["C"].min, ui["C"].max) == widgets.RANGES["C"]
    ui["C"].value = 100.0
    ui["g"].value = 2000.0
    values = {f: ui[f].value for f in ("C", "D", "g", "g_v")}
    assert values["C"] == pytest.approx(100.0) and values["D"] == pytest.approx(50.0)
    traj = fsmc.simulate(PLANT, fsmc.paper_gains(**values), SC, controller=CTRL, key=KEY)
    assert ui["metrics"].value == widgets.metrics_html(fsmc.metrics.summary(traj))
    assert f"{1e9 * float(fsmc.metrics.rms_error(traj)):.4g} nm" in ui["metrics"].value
