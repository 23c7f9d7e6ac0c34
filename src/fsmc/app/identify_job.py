"""The job behind ``fsmc identify``: fit a recorded run, write the plant and the report.

Writes to the output folder: ``plant.toml`` (the fitted plant as a study fragment; use it as
``[plant] file = ".../plant.toml"`` in a study), ``identify.json`` (the report,
`fsmc.identification.identify.load_identification` reads it), ``fit.png`` (measured against simulated
positions) and ``residuals.png``, one row per axis.

A record of any number of axes n works (columns ``q1..qn``, ``F1..Fn``; see
`fsmc.identification.records`); the fit starts from ``plant0`` (n axes), by default the
paper's plant for n = 3 and the paper's leg (nominal mass, friction, force limit, sensor)
repeated on each of the n axes otherwise (`default_start`). Give your own start for a
machine unlike the paper's legs; per-axis fields of the written ``plant.toml`` have n values.

Example:
    >>> from fsmc.app import identify_job
    >>> identify_job.run_identification("run.csv", "results/identify")
"""

from __future__ import annotations

import math
import time

import jax
import numpy as np

from fsmc._files import OutputDir
from fsmc.model.plant import Plant, paper_plant
from fsmc.identification.records import read_record
from fsmc.identification.identify import PARAMS, identify

FILES = ("plant.toml", "identify.json", "fit.png", "residuals.png")


def default_start(n: int) -> Plant:
    """The default start of a fit to a record of ``n`` axes: the paper plant for n = 3 (its
    legs' unequal load shares), else the paper's nominal leg on each of the n axes (gravity
    load: the paper's 0.5 kg platform shared by the n axes)."""
    return paper_plant() if n == 3 else paper_plant(load_shares=(1.0,) * n)


def run_identification(data_path, out_dir, *, plant0=None, params=PARAMS, holdout: float = 0.25,
                       segment: float = 0.1, progress: bool = True, names=None,
                       sensor_location: str = "motor", n_sub: int | None = None,
                       integration_step: float | None = None, iterations: int = 30) -> dict:
    """Fit ``params`` of ``plant0`` (default `default_start` for the record's n axes) to the
    record at ``data_path`` (open-loop replay of its forces) and write the files of the module
    docstring; ``names``: the n axis names in the figures (default ``axis 1 .. axis n``);
    ``sensor_location``: where the recorded positions were measured on a two-inertia axis
    (``"motor"`` or ``"load"``); ``n_sub``: RK4 substeps per sample of the replay (a stiff
    transmission needs several; default: enough for steps of at most ``integration_step``
    seconds, e.g. a study's ``dt / n_sub``, else 1); ``iterations``: of Levenberg-Marquardt. The report's
    ``converged`` and ``undetermined`` say whether to trust the plant: `identify` warns of
    both, and ``fsmc identify`` exits 1 (its files written)."""
    record = read_record(data_path)
    n = int(record["axes"])
    if plant0 is not None and plant0.n != n:
        raise ValueError(f"{data_path}: the record has n = {n} axes, but plant0 has n = {plant0.n}")
    if names is not None:
        from fsmc.viz.identify_plots import axis_names

        names = axis_names(n, names)  # checked before any work
    from fsmc.identification.identify import check_data, check_settings

    start = default_start(n) if plant0 is None else plant0
    if n_sub is None:
        n_sub = 1 if integration_step is None else max(
            1, math.ceil(record["dt"] / float(integration_step) * (1 - 1e-9)))
    settings = dict(sensor_location=sensor_location, n_sub=n_sub, iterations=iterations,
                    segment=segment)
    check_settings(start, params, holdout, **settings)  # before the folder
    check_data(start, record, holdout)
    with OutputDir(out_dir, FILES) as out:
        t0 = time.perf_counter()
        with jax.enable_x64(True):  # float64 throughout: the fit resolves nanometres
            plant0 = default_start(n) if plant0 is None else plant0.replace()
            fit = identify(plant0, record, params, holdout=holdout, progress=progress,
                           **settings)
        wall = time.perf_counter() - t0
        report = dict(fit.report(), data=str(data_path), wall_time_s=wall)
        out.write_json("identify.json", report, allow_nan=False)
        out.write_text("plant.toml", fit.plant_toml())
        from fsmc.viz import identify_plots

        t = np.arange(record["n"]) * record["dt"]
        split = fit.samples[0] * record["dt"] if fit.samples[1] else None
        how = (f"open-loop replay of the recorded forces, restarted every {segment:g} s"
               if fit.mode == "open_loop" else "closed-loop replay")
        out.save_figure("fit.png", identify_plots.fit(
            t, record["q_meas"], fit.simulated, f"Measured and simulated ({how})", split=split,
            names=names), dpi=110)
        out.save_figure("residuals.png", identify_plots.residuals(
            t, fit.simulated - record["q_meas"], f"Residuals, simulated minus measured ({how})",
            quantum=float(plant0.quantum), split=split, names=names), dpi=110)
        report["files"] = [f"{out.path}/{f}" for f in FILES]
    return report
