"""`fsmc bench`'s throughput against the number of axes: `fsmc.sweep` on machines of n axes
with a dense (n, n) role map, reported per axis-step (config-steps/s times n) and relative to
n = 3 (the paper's machine's size)."""

from __future__ import annotations

import time

import numpy as np

AXES = (1, 2, 3, 6, 12)


def machine_of(n: int, steps: int, seed: int = 0):
    """A plant of n unequal axes, a dense well-conditioned map, and a sine scenario of
    ``steps`` samples with held white noise (the paper's sizes: 0.1 ms, 2 um, 2 N)."""
    import fsmc

    rng = np.random.default_rng(seed + n)
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    v, _ = np.linalg.qr(rng.standard_normal((n, n)))
    matrix = u @ np.diag(np.linspace(0.5, 2.0, n)) @ v.T
    mass = 1579.0 * rng.uniform(0.9, 1.1, n)
    plant = fsmc.Plant.create(mass=mass, mass_nominal=1579.0, force_limit=318.6, viscous=158.0,
                              coulomb=6.3, gravity_load=1.6, quantum=1e-8)
    scenario = fsmc.sine_scenario(n, steps * 1e-4)
    return plant, fsmc.FunctionMap.linear(matrix), scenario


def bench_axes(batch: int, steps: int, repeats: int = 2, axes=AXES) -> dict:
    """Axis-steps/s of `fsmc.sweep` (``batch`` gain sets, one key) for each n of ``axes``."""
    import jax

    import fsmc

    rows = {}
    for n in axes:
        plant, fm, scenario = machine_of(n, steps)
        rng = np.random.default_rng(n)
        gains = fsmc.batch_gains(fsmc.Gains.create(n), C=rng.uniform(15.0, 60.0, batch),
                                 D=rng.uniform(25.0, 100.0, batch))
        keys = jax.random.split(jax.random.key(0), 1)
        ctrl = fsmc.Controller(function_map=fm)

        def run():
            out = fsmc.sweep(plant, gains, scenario, controller=ctrl, keys=keys,
                             metrics=("rms_error",), chunk_size=batch, progress=False)
            return np.asarray(out["rms_error"])

        t0 = time.perf_counter()
        run()  # compile
        compile_s = time.perf_counter() - t0
        best = min(_timed(run) for _ in range(max(1, repeats)))
        rows[n] = dict(config_steps_per_s=batch * steps / best,
                       axis_steps_per_s=batch * steps * n / best, first_call_s=compile_s)
    base = rows.get(3, next(iter(rows.values())))["axis_steps_per_s"]
    for r in rows.values():
        r["per_axis_relative_to_n3"] = r["axis_steps_per_s"] / base
    return dict(batch=batch, steps=steps, rows={str(n): r for n, r in rows.items()})


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def format_rows(result: dict, row, si) -> list[str]:
    lines = []
    for n, r in result["rows"].items():
        lines.append(row(f"axes: n = {n}, dense map, {result['batch']} x {result['steps']} "
                         "[axis-steps/s, / n = 3]",
                         f"{si(r['axis_steps_per_s'])} ({r['per_axis_relative_to_n3']:.2f})"))
    return lines
