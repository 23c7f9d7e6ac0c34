"""`fsmc.sweep` across two processes (`jax.distributed` on loopback) equals one process.

Two local CPU processes, each with two host devices, join one `jax.distributed` cluster; the
sweep's mesh then spans all four devices, so each process computes half of the gains axis.
Both must return the whole result, equal to a sweep in this (single) process.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np

import fsmc
from helpers import host_devices_flags

WORKER = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, pid = sys.argv[1], int(sys.argv[2])
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                           process_id=pid, initialization_timeout=60)
import numpy as np
import fsmc
plant = fsmc.paper_plant()
scenario = fsmc.paper_scenario(horizon=0.02)
gains = fsmc.batch_gains(C=np.linspace(10.0, 60.0, 6), D=np.linspace(30.0, 90.0, 6))
keys = jax.random.split(jax.random.key(3), 2)
out = fsmc.sweep(plant, gains, scenario, keys=keys, metrics=("rms_error", "rms_force"),
                 progress=False)
print(json.dumps({"process_count": jax.process_count(), "devices": jax.device_count(),
                  "local": jax.local_device_count(),
                  **{m: np.asarray(v, float).tolist() for m, v in out.items()}}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_sweep_equals_single_process(tmp_path):
    script = tmp_path / "worker.py"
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
            stdout, stderr = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, f"worker failed:\n{stderr[-3000:]}"
        results.append(json.loads(stdout.strip().splitlines()[-1]))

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
