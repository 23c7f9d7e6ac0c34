"""`fsmc.sweep` and `fsmc.tune` across two processes (`jax.distributed` on loopback) equal one
process.

Two local CPU processes, each with two host devices, join one `jax.distributed` cluster; the
mesh then spans all four devices, so each process computes half of every batch (the sweep's
gains axis, the tuner's rows and gradient rows). Both must return the whole result, equal to
the same call in this (single-device) process.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import fsmc
from helpers import host_devices_flags

JOIN = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, pid = sys.argv[1], int(sys.argv[2])
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                           process_id=pid, initialization_timeout=60)
import numpy as np
import fsmc
"""

WORKER = JOIN + r"""
plant = fsmc.paper_plant()
scenario = fsmc.paper_scenario(horizon=0.02)
gains = fsmc.batch_gains(C=np.linspace(10.0, 60.0, 6), D=np.linspace(30.0, 90.0, 6))
keys = jax.random.split(jax.random.key(3), 2)
out = fsmc.sweep(plant, gains, scenario, keys=keys, metrics=("rms_error", "rms_force"),
                 progress=False)
sweep = {"process_count": jax.process_count(), "devices": jax.device_count(),
         "local": jax.local_device_count(),
         **{m: np.asarray(v, float).tolist() for m, v in out.items()}}
res = fsmc.tune(fsmc.paper_plant(), fsmc.paper_gains(), fsmc.paper_scenario(horizon=0.02),
                controller=fsmc.Controller(estimator="dob_function"), params=("C", "D", "g"),
                simulations=300, ensemble=4, holdout=6, key=jax.random.key(2), progress=False)
from fsmc.tuning.problem import _JITTED
meshes = sorted({k[1].size for k in _JITTED if len(k) > 1 and hasattr(k[1], "devices")})
tune = {"devices": jax.device_count(), "meshes": meshes,
        "history": np.asarray(res.history).tolist(), "gains": res.gains_dict(),
        "after": res.holdout_after["objective_members"],
        "stages": [s["stage"] for s in res.stages], "simulations": res.simulations}
print(json.dumps({"sweep": sweep, "tune": tune}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def two_processes(tmp_path_factory) -> list[dict]:
    """`WORKER` run by two processes of one `jax.distributed` cluster (two host devices each):
    the JSON object on each one's last stdout line."""
    script = tmp_path_factory.mktemp("distributed") / "worker.py"
    script.write_text(WORKER)
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=host_devices_flags(2))
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, str(script), port, str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    results = []
    for p in procs:
        try:
            stdout, stderr = p.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, f"worker failed:\n{stderr[-3000:]}"
        results.append(json.loads(stdout.strip().splitlines()[-1]))
    return results


def test_two_process_sweep_equals_single_process(two_processes):
    results = [r["sweep"] for r in two_processes]
    plant = fsmc.paper_plant()
    scenario = fsmc.paper_scenario(horizon=0.02)
    gains = fsmc.batch_gains(C=np.linspace(10.0, 60.0, 6), D=np.linspace(30.0, 90.0, 6))
    keys = jax.random.split(jax.random.key(3), 2)
    want = fsmc.sweep(plant, gains, scenario, keys=keys, metrics=("rms_error", "rms_force"),
                      progress=False)
    for r in results:
        assert (r["process_count"], r["devices"], r["local"]) == (2, 4, 2)
        for m in ("rms_error", "rms_force"):
            got = np.asarray(r[m])
            assert got.shape == (6, 2)
            np.testing.assert_allclose(got, want[m], rtol=1e-12, err_msg=m)
        assert not np.any(r["diverged"])
    # the processes computed different gain sets: the rows are not all alike
    assert np.ptp(np.asarray(results[0]["rms_error"])[:, 0]) > 0


def test_two_process_tune_equals_single_process(two_processes):
    """The tuner's forward rows and its pathwise-gradient rows (the probes) split over four
    devices in two processes: the same run, to round-off, as on this process's one device."""
    results = [r["tune"] for r in two_processes]
    want = fsmc.tune(fsmc.paper_plant(), fsmc.paper_gains(), fsmc.paper_scenario(horizon=0.02),
                     controller=fsmc.Controller(estimator="dob_function"), params=("C", "D", "g"),
                     simulations=300, ensemble=4, holdout=6, key=jax.random.key(2),
                     progress=False)
    assert jax.device_count() == 1
    assert "probe" in [s["stage"] for s in want.stages]  # the gradient program ran
    for r in results:
        assert r["devices"] == 4 and r["simulations"] == want.simulations
        assert r["meshes"] == [4]  # the tuner's rollout programs span both processes' devices
        assert r["stages"] == [s["stage"] for s in want.stages]
        np.testing.assert_allclose(r["history"], want.history, rtol=1e-12)
        np.testing.assert_allclose(r["after"], want.holdout_after["objective_members"],
                                   rtol=1e-12)
        for k, v in want.gains_dict().items():
            np.testing.assert_allclose(r["gains"][k], v, rtol=1e-12, err_msg=k)
