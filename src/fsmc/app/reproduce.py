"""The paper's simulation study (sec. 4), rerun for every equivalent-control estimator.

`run_reproduction` simulates `fsmc.paper_scenario` with each estimator ("previous" = eq. 8,
"dob_function", "dob_robot", "none"), with the default quantised position sensor and with an
ideal sensor for contrast, all from the same key (so every run sees the same disturbance),
and writes to ``out_dir``:

- ``fig2_robot_positions_<est>.png`` .. ``fig5_function_error_force_<est>.png``: the paper's
  Figs. 2-5 for ``dob_robot`` and ``dob_function`` (quantised sensor);
- ``comparison_quantised.png``, ``comparison_ideal.png``: the four estimators side by side;
- ``metrics.json``: `fsmc.metrics.summary` of every run, the settings and the wall time;
- ``metrics.md``: the same as a Markdown table, with the measured difference between the
  robot-space and function-space DOB (algebraically identical for equal ``g``; docs/model.md sec. 4).

Runs are in float64 by default: with equal ``g`` the two DOB placements differ only by
rounding, and float32 rounding, amplified by the quantiser, would hide that identity.

Example:
    >>> result = fsmc.reproduce.run_reproduction("results/paper", horizon=10.0)
    >>> result["runs"][0]["rms_error"]
"""

from __future__ import annotations

import contextlib
import json
import math
import platform
import time

import jax
import numpy as np
from tqdm.auto import tqdm

from fsmc.rollout import metrics
from fsmc.model.controller import Controller
from fsmc.model.function_map import EQ26
from fsmc.model.gains import Gains, paper_gains
from fsmc.model.plant import Plant, paper_plant
from fsmc.model.scenario import paper_scenario
from fsmc.rollout.simulation import Trajectory, simulate
from fsmc._files import OutputDir

ESTIMATORS = ("previous", "dob_function", "dob_robot", "none")
SENSORS = ("quantised", "ideal")
DESCRIPTIONS = {
    "previous": "eq. 8: previous-sample estimate of the equivalent control",
    "dob_function": "disturbance observer on each virtual plant (function space)",
    "dob_robot": "disturbance observer on each leg (robot space)",
    "none": "acceleration control without compensation",
}
FIGURE_ESTIMATORS = ("dob_robot", "dob_function")
FIGURE_NAMES = {
    "fig2": "fig2_robot_positions",
    "fig3": "fig3_robot_error_force",
    "fig4": "fig4_function_positions",
    "fig5": "fig5_function_error_force",
}
PLOT_STRIDE = 10  # every 10th sample in the figures (1 ms at dt = 0.1 ms)


def label(estimator: str, sensor: str) -> str:
    """Run label, e.g. ``"dob_robot/quantised"``."""
    return f"{estimator}/{sensor}"


SEED_MAX = 2**32 - 1  # jax.random.key wraps larger seeds
BYTES_PER_SAMPLE = 8 * 1024  # eight full trajectories (and their figures) per sample


def check_size(horizon: float) -> None:
    """Refuse a horizon whose eight stored trajectories would exceed `fsmc.study.LIMITS`."""
    from fsmc.studies import study as fstudy

    need = BYTES_PER_SAMPLE * float(horizon) / 1e-4
    if need > fstudy.LIMITS["memory_bytes"]:
        raise ValueError(f"horizon {horizon!r} s would take about {fstudy.human_bytes(need)} of "
                         f"memory for the eight trajectories (the limit is "
                         f"{fstudy.human_bytes(fstudy.LIMITS['memory_bytes'])}, fsmc.study.LIMITS)")


def output_names() -> list[str]:
    """Every file `run_reproduction` writes."""
    return ([f"{FIGURE_NAMES[f]}_{e}.png" for e in FIGURE_ESTIMATORS for f in FIGURE_NAMES]
            + [f"comparison_{s}.png" for s in SENSORS] + ["metrics.json", "metrics.md"])


def _check_settings(horizon, key) -> None:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or not (
        math.isfinite(horizon) and horizon > 0
    ):
        raise ValueError(f"horizon must be a positive, finite number of seconds, got {horizon!r}")
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or not 0 <= key <= SEED_MAX:
        raise ValueError(f"key must be an integer in 0 .. 2**32 - 1, got {key!r}")
    check_size(horizon)


def simulate_runs(horizon: float = 10.0, key: int = 0, *, plant: Plant | None = None,
                  gains: Gains | None = None, estimators=ESTIMATORS, sensors=SENSORS,
                  saturation: str = "smooth", x64: bool = True, progress: bool = True,
                  scenario=None, controller: Controller | None = None,
                  environment=None) -> dict[str, dict]:
    """Simulate the paper scenario for each estimator and sensor.

    Returns ``{label: {"estimator", "sensor", "trajectory", "wall_time_s"}}`` in run order;
    trajectories hold numpy arrays (float64 when ``x64``), so they outlive the x64 setting.
    ``plant``/``gains`` default to `paper_plant()`/`paper_gains()`; all runs use
    ``jax.random.key(key)``, i.e. the same disturbance; ``saturation`` is the
    `Controller`'s actuator limit ("smooth" or "hard"). A study's system replaces the
    paper's through ``scenario`` (default the paper scenario of ``horizon`` s), ``controller``
    (its other options kept; the estimator and sensor are varied) and ``environment``. The
    first run of each controller includes its compilation in ``wall_time_s``.
    """
    _check_settings(horizon, key)
    for s in sensors:
        if s not in SENSORS:
            raise ValueError(f"sensor must be one of {SENSORS}, got {s!r}")
    jobs = [(e, s) for s in sensors for e in estimators]
    runs: dict[str, dict] = {}
    with jax.enable_x64(x64):
        plant = paper_plant() if plant is None else plant.replace()
        gains = paper_gains() if gains is None else gains.replace()
        scenario = paper_scenario(horizon) if scenario is None else scenario.replace()
        base = Controller(saturation=saturation) if controller is None else controller
        ctrls = [base.replace(estimator=e, ideal_sensor=(s == "ideal"),
                              force_sensor="ideal" if e in ("previous", "none") else base.force_sensor)
                 for e, s in jobs]
        bar = tqdm(jobs, desc="fsmc reproduce", unit="run", disable=not progress)
        for (est, sensor), ctrl in zip(bar, ctrls):
            bar.set_postfix_str(label(est, sensor))
            t0 = time.perf_counter()
            traj = simulate(plant, gains, scenario, controller=ctrl, key=jax.random.key(key),
                            environment=environment)
            traj = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(traj))
            runs[label(est, sensor)] = {"estimator": est, "sensor": sensor, "trajectory": traj,
                                        "wall_time_s": time.perf_counter() - t0}
        bar.close()
    return runs


def placement_difference(a: Trajectory, b: Trajectory) -> dict[str, float]:
    """Largest absolute difference between two runs: leg positions ``q`` [m], function
    coordinates ``phi`` [m], forces [N] and DOB estimates ``d_hat`` [N]."""
    return {f"max_abs_diff_{name}": float(np.max(np.abs(np.asarray(getattr(a, name))
                                                         - np.asarray(getattr(b, name)))))
            for name in ("q", "phi", "force", "d_hat")}


def quantisation_kick(plant: Plant, gains: Gains, dt: float, estimator: str) -> np.ndarray:
    """Leading-order force change (3, 3) [N] caused by a one-quantum step in the measured
    position: column i holds the change of the three leg forces (before saturation) when leg
    i's measurement steps by ``plant.quantum`` at one sample, the loop otherwise unchanged.

    The step moves ``q_meas_i`` by ``quantum`` and ``qd_meas_i`` by
    ``(1 - a_v) * quantum / dt`` (docs/model.md sec. 2), hence ``sigma`` by ``dsigma = C*dphi +
    Q*dphid`` (eq. 3) with ``dphi = Tm dq``. Eq. 8 responds with ``-(dsigma/dt + D dsigma)/Q``:
    the difference term divides a sensor step by ``dt``. A DOB (linear reaching) responds
    with ``-(C dphid + D dsigma)/Q - g dphid``: it weights the step by ``g`` instead of
    ``1/dt``. Without compensation only the first term remains. Forces are
    ``mass_nominal * inv(Tm) @ du`` (eq. 26 map, linear reaching law).

    Example:
        >>> quantisation_kick(fsmc.paper_plant(), fsmc.paper_gains(), 1e-4, "previous")
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    tm = np.asarray(EQ26, dtype=float)
    tm_inv = np.linalg.inv(tm)
    mn = np.asarray(plant.mass_nominal, dtype=float)
    qs = float(plant.quantum)
    C, Q, D, g = (np.asarray(getattr(gains, n), dtype=float) for n in ("C", "Q", "D", "g"))
    a_v = np.exp(-np.asarray(gains.g_v, dtype=float) * dt)
    dq = qs * np.eye(3)  # column i: step on leg i
    dqd = dq * ((1.0 - a_v) / dt)[:, None]
    dphi, dphid = tm @ dq, tm @ dqd
    dsigma = C[:, None] * dphi + Q[:, None] * dphid
    if estimator == "previous":
        du = -(dsigma / dt + D[:, None] * dsigma) / Q[:, None]
    else:
        du = -(C[:, None] * dphid + D[:, None] * dsigma) / Q[:, None]
        if estimator == "dob_function":
            du = du - g[:, None] * dphid
        elif estimator == "dob_robot":
            du = du - tm @ (g[:, None] * dqd)  # g per leg
    return mn[:, None] * (tm_inv @ du)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def metrics_table(records: list[dict], coordinates=None) -> str:
    """A Markdown table of run records (each with estimator, sensor and the keys of
    `fsmc.metrics.summary`, per coordinate named by ``coordinates``: default the paper's
    `fsmc.metrics.PAPER_COORDINATES`; `fsmc.machines.machine.Name`s give their units):
    errors in nm (nrad), forces in N."""
    coords = list(metrics.PAPER_COORDINATES if coordinates is None else coordinates)
    names = [c["name"] if isinstance(c, dict) else getattr(c, "name", c) for c in coords]
    units = [c.get("unit", "m") if isinstance(c, dict) else getattr(c, "unit", "m") for c in coords]
    shown = {"z": "z", "rot_AM3": "AM3", "rot_BM2": "BM2"}
    head = ("| estimator | sensor | RMS error [nm] | "
            + " | ".join(f"RMS {shown.get(c, c)} [n{u}]" for c, u in zip(names, units))
            + " | max error [nm] | RMS force [N] | chattering [N] | diverged |")
    rule = "|" + "---|" * (head.count("|") - 1)
    rows = [head, rule]
    for r in records:
        nm = [_fmt(1e9 * r[k]) for k in ("rms_error", *(f"rms_error_{c}" for c in names),
                                         "max_error")]
        rows.append(f"| {r['estimator']} | {r['sensor']} | " + " | ".join(nm)
                    + f" | {_fmt(r['rms_force'])} | {_fmt(r['chattering'])} | "
                    + ("yes" if r["diverged"] else "no") + " |")
    return "\n".join(rows)


def _markdown(result: dict) -> str:
    s = result["settings"]
    if s["study"] is None:
        scenario = (f"Scenario: `fsmc.paper_scenario(horizon={s['horizon']})` (dt = {s['dt']} s, "
                    f"{s['n_steps']} samples; every leg follows 2e-6 sin(t) m; white-noise leg "
                    f"disturbance of std 2 N held 1 ms), key {s['key']} for every run, "
                    f"paper gains and plant, {s['dtype']}. Error: function-space phi - phi_ref "
                    "of the true state (eq. 26); chattering: mean |F_k - F_(k-1)| over samples "
                    "and legs.")
    else:
        scenario = (f"System: the study `{s['study']}` (machine `{s['machine']}`, n = {s['n']}; "
                    f"its plant, start gains and scenario: dt = {s['dt']} s, {s['n_steps']} "
                    f"samples), key {s['key']} for every run, {s['dtype']}. Error: "
                    "function-space phi - phi_ref of the true state (the machine's role map); "
                    "chattering: mean |F_k - F_(k-1)| over samples and axes.")
    lines = [
        "# Paper reproduction: function-space SMC of the three-legged manipulator"
        if s["study"] is None else f"Estimator comparison on the study `{s['study']}`",
        "",
        scenario,
        "",
        metrics_table(result["runs"], s.get("coordinates")),
        "",
        "## Robot-space vs function-space DOB",
        "",
        "With equal g in every coordinate the two DOB placements are algebraically identical "
        "(the eq. 26 transform commutes with the filter g/(s+g); docs/model.md sec. 4). Measured, the "
        "largest absolute difference between the `dob_robot` and `dob_function` runs:",
        "",
        "| sensor | q [m] | phi [m] | force [N] | d_hat [N] |",
        "|---|---|---|---|---|",
    ]
    for sensor, d in result["dob_placement"].items():
        lines.append(f"| {sensor} | {d['max_abs_diff_q']:.3g} | {d['max_abs_diff_phi']:.3g} | "
                     f"{d['max_abs_diff_force']:.3g} | {d['max_abs_diff_d_hat']:.3g} |")
    lines += [
        "",
        f"Wall time: {result['wall_time_s']:.1f} s in all "
        f"({result['simulation_time_s']:.1f} s simulating, compilation included).",
        "",
    ]
    return "\n".join(lines)


def write_figures(runs: dict[str, dict], out_dir, stride: int = PLOT_STRIDE, *,
                  machine=None) -> list[str]:
    """Save the Figs. 2-5 of `FIGURE_ESTIMATORS` and one comparison per sensor as PNGs
    (``out_dir``: a folder or an open `fsmc._files.OutputDir`); returns the file names.
    ``machine``: the `fsmc.Machine` whose names and role map label the figures (None: the
    paper's legs and eq. 26)."""
    from fsmc import plots  # matplotlib only where figures are drawn

    with _output(out_dir) as out:
        return _write_figures(runs, out, stride, plots, machine)


def figure_machine(study):
    """The machine that labels a study's figures: None (the paper's labels) for the paper's
    three legs under eq. 26, else the study's machine."""
    if study is None:
        return None
    m = study.machine()
    if m.n == 3 and m.function_map.is_linear and np.allclose(
            np.asarray(m.function_map.matrix), np.asarray(EQ26), rtol=0, atol=1e-12):
        return None
    return m


@contextlib.contextmanager
def _output(out_dir):
    if isinstance(out_dir, OutputDir):
        yield out_dir.open()
    else:
        with OutputDir(out_dir, output_names()) as out:
            yield out


def _write_figures(runs, out, stride, plots, machine=None) -> list[str]:
    files = []
    for est in FIGURE_ESTIMATORS:
        key = label(est, "quantised")
        if key not in runs:
            continue
        figs = plots.paper_figures(runs[key]["trajectory"], f"{est}: {DESCRIPTIONS[est]}",
                                   stride=stride, machine=machine)
        for fig_id, fig in figs.items():
            name = f"{FIGURE_NAMES[fig_id]}_{est}.png"
            out.save_figure(name, fig)
            files.append(name)
    for sensor in SENSORS:
        trajs = {r["estimator"]: r["trajectory"] for r in runs.values() if r["sensor"] == sensor}
        if trajs:
            # dob_robot dashed: with equal g it coincides with dob_function (docs/model.md sec. 4)
            fig = plots.comparison(trajs, f"{sensor} position sensor", stride=stride,
                                   linestyles={"dob_robot": (0, (4, 3))}, machine=machine)
            name = f"comparison_{sensor}.png"
            out.save_figure(name, fig)
            files.append(name)
    return files


def run_reproduction(out_dir="results/paper", horizon: float = 10.0, key: int = 0,
                     progress: bool = True, *, x64: bool = True, study=None) -> dict:
    """Run the study, write figures, ``metrics.json`` and ``metrics.md`` to ``out_dir``, and
    return what ``metrics.json`` holds: ``settings``, ``runs`` (one record per run:
    estimator, sensor, wall time and `fsmc.metrics.summary`), ``dob_placement`` (per
    sensor, `placement_difference` of dob_robot vs dob_function), ``files`` and wall times.
    ``out_dir``: a folder (checked and locked before any run) or an open
    `fsmc._files.OutputDir`. ``study``: a `fsmc.studies.study.Study` whose plant, start
    gains, scenario, controller options and environment replace the paper's (its horizon
    replaces ``horizon``).
    """
    if study is not None:
        horizon = study.scenario().horizon
    _check_settings(horizon, key)
    with _output(out_dir) as out:
        return _run_reproduction(out, horizon, key, progress, x64, study)


def _run_reproduction(out, horizon, key, progress, x64, study=None) -> dict:
    start = time.perf_counter()
    machine = figure_machine(study)
    if machine is not None:  # its names and map label the figures: checked before any run
        from fsmc.viz.plots import Labels

        Labels(machine.n, machine)
    with jax.enable_x64(x64):
        system = {} if study is None else dict(
            plant=study.plant(), gains=study.gains0(), scenario=study.scenario(),
            controller=study.controller(), environment=study.environment())
        scenario = paper_scenario(horizon) if study is None else study.scenario()
        runs = simulate_runs(horizon, key, x64=x64, progress=progress, **system)
        sim_time = time.perf_counter() - start
        coords = None if machine is None else machine.coordinate_names
        records = [{"estimator": r["estimator"], "sensor": r["sensor"],
                    "wall_time_s": r["wall_time_s"], **metrics.summary(r["trajectory"], coords)}
                   for r in runs.values()]
    placement = {
        s: placement_difference(runs[label("dob_robot", s)]["trajectory"],
                                runs[label("dob_function", s)]["trajectory"])
        for s in SENSORS
    }
    files = write_figures(runs, out, machine=machine)
    result = {
        "settings": {
            "study": None if study is None else study.name,
            "machine": None if study is None else study.machine().name,
            "n": int(scenario.n),
            "coordinates": None if machine is None else [
                {"name": c.name, "unit": c.unit} for c in machine.coordinates],
            "horizon": float(horizon), "key": int(key), "dt": float(scenario.dt),
            "n_steps": scenario.n_steps, "dtype": "float64" if x64 else "float32",
            "estimators": list(ESTIMATORS), "sensors": list(SENSORS),
            "plot_stride": PLOT_STRIDE, "jax": jax.__version__,
            "backend": jax.default_backend(), "python": platform.python_version(),
        },
        "runs": records,
        "dob_placement": placement,
        "files": files + ["metrics.json", "metrics.md"],
        "simulation_time_s": sim_time,
        "wall_time_s": time.perf_counter() - start,
    }
    out.write_text("metrics.json", json.dumps(result, indent=2) + "\n")
    out.write_text("metrics.md", _markdown(result))
    return result
