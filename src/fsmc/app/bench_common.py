"""Helpers shared by the benchmark modules (`bench`, `bench_gradient`, `bench_axes`)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np


def note(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def problem(batch: int, steps: int):
    """Paper plant, a (C, D, g, g_v) spread of ``batch`` gain sets, the paper scenario of
    ``steps`` samples, the controller and one key."""
    import jax

    import fsmc

    rng = np.random.default_rng(0)
    plant = fsmc.paper_plant()
    gains = fsmc.batch_gains(
        C=rng.uniform(15.0, 60.0, batch), D=rng.uniform(25.0, 100.0, batch),
        g=rng.uniform(250.0, 1000.0, batch), g_v=rng.uniform(500.0, 2000.0, batch))
    scenario = fsmc.paper_scenario(horizon=steps * 1e-4)
    return plant, gains, scenario, fsmc.Controller(estimator="dob_function"), jax.random.key(0)


def best_time(fn, repeats: int) -> tuple[float, Any]:
    best, out = math.inf, None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _worker_env(devices: int | None = None) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    if devices is not None:
        flags = [f for f in env.get("XLA_FLAGS", "").split()
                 if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
    return env


def worker_call(spec: dict, devices: int | None = None, cores: int | None = None,
                 timeout: float = 1800) -> dict:
    """Run `_worker` in a fresh interpreter (same precision as this one), its CPU affinity
    limited to ``cores`` cores if given, and parse its JSON."""
    import jax

    spec = dict(spec, x64=bool(jax.config.jax_enable_x64), cores=cores)
    code = "import sys, json; from fsmc.app.bench import _worker; _worker(json.loads(sys.argv[1]))"
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True,
                          text=True, env=_worker_env(devices), timeout=timeout)
    if proc.returncode:
        raise RuntimeError(f"bench worker {spec['task']} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])
