"""Evaluation routes that must not change the numbers: segments, gradient modes, chunks, devices.

- `fsmc.evaluate` (running sums, checkpointed scan segments of any length) against the
  metrics computed in NumPy from `fsmc.simulate`'s stored trajectory;
- reverse mode through the checkpointed scan, reverse mode without checkpoints and forward
  mode (`jax.jacfwd`) against each other and against central finite differences;
- `fsmc.sweep` (chunked, padded, sharded) against one `fsmc.evaluate` per gain set;
- the sweep on two host devices against one device.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from helpers import run_on_two_host_devices
from fsmc.rollout.evaluation import rollout_metrics

N = 301  # no divisor near sqrt(N): the default segment (17) pads the scan to whole segments
TM = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 0.0, -1.0]])


def scenario(n=N):
    return fsmc.paper_scenario(horizon=n * 1e-4)


def numpy_metrics_of(traj) -> dict:
    """The metrics' definitions applied in NumPy to a stored trajectory."""
    q, force = np.asarray(traj.q), np.asarray(traj.force)
    e = q @ TM.T - np.asarray(traj.q_ref) @ TM.T
    return {
        "rms_error": np.sqrt(np.mean(e**2)),
        "max_error": np.max(np.abs(e)),
        "rms_force": np.sqrt(np.mean(force**2)),
        "chattering": np.mean(np.abs(np.diff(force, axis=0))),
    }


def test_default_segment_divides_where_it_can():
    from fsmc.rollout.driver import default_segment
    assert [default_segment(n) for n in (1, 7, 150, 200, 3000, 10000, 20000)] == [1, 1, 10, 10, 50, 100, 125]
    assert default_segment(N) == 17 and default_segment(302) == 17  # 2 x 151: padded


@pytest.mark.parametrize("segment", [None, 1, 7, 100, N])
def test_evaluate_segments_equal_stored_trajectory(segment):
    plant, gains, sc = fsmc.paper_plant(), fsmc.paper_gains(C=40.0, g=700.0), scenario()
    key = jax.random.key(1)
    traj = fsmc.simulate(plant, gains, sc, key=key)
    want = numpy_metrics_of(traj)
    got = fsmc.evaluate(plant, gains, sc, key=key, metrics=tuple(want), segment=segment)
    for m, v in want.items():
        np.testing.assert_allclose(float(got[m]), v, rtol=1e-12, err_msg=m)
    assert not bool(got["diverged"])


def _objective(plant, sc, key, segment, ctrl=fsmc.Controller()):
    base = fsmc.paper_gains()

    def obj(logp):  # logp (4, 3): log C, log D, log g, log g_v
        p = jnp.exp(logp)
        g = base.replace(C=p[0], D=p[1], g=p[2], g_v=p[3])
        return rollout_metrics(plant, g, sc, key, None, ctrl, segment)["rms_error"]

    return obj


def test_gradient_modes_agree_and_match_finite_differences():
    # quantum = 0: the straight-through rounding would make the true function piecewise
    # constant in places, and finite differences would measure that, not the gradient.
    plant = fsmc.paper_plant().replace(quantum=0.0)
    sc, key = scenario(200), jax.random.key(2)
    lp = jnp.log(jnp.array([[35.0, 30.0, 25.0], [60.0, 50.0, 40.0],
                            [400.0, 600.0, 500.0], [900.0, 1100.0, 1000.0]]))
    g_ckpt = jax.grad(_objective(plant, sc, key, None))(lp)
    g_flat = jax.grad(_objective(plant, sc, key, 200))(lp)
    g_seg = jax.grad(_objective(plant, sc, key, 13))(lp)
    g_fwd = jax.jacfwd(_objective(plant, sc, key, None))(lp)
    scale = float(jnp.max(jnp.abs(g_flat)))
    for g in (g_ckpt, g_seg, g_fwd):
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_flat), rtol=0, atol=1e-10 * scale)
    obj = jax.jit(_objective(plant, sc, key, None))
    rng = np.random.default_rng(0)
    for _ in range(2):
        v = jnp.asarray(rng.normal(size=(4, 3)))
        eps = 1e-5
        fd = (float(obj(lp + eps * v)) - float(obj(lp - eps * v))) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(g_ckpt * v)), fd, rtol=1e-5)


def test_sweep_chunks_equal_separate_evaluations():
    plant, sc = fsmc.paper_plant(), scenario(150)
    gains = fsmc.batch_gains(C=[12.0, 30.0, 55.0, 80.0, 20.0], D=[40.0, 50.0, 90.0, 30.0, 70.0])
    keys = jax.random.split(jax.random.key(4), 3)
    out = fsmc.sweep(plant, gains, sc, keys=keys, metrics=("rms_error", "chattering"),
                     chunk_size=2, progress=False)
    for i in range(5):
        g = jax.tree_util.tree_map(lambda a: a[i], gains)
        for j in range(3):
            want = fsmc.evaluate(plant, g, sc, key=keys[j], metrics=("rms_error", "chattering"))
            for m in ("rms_error", "chattering"):
                np.testing.assert_allclose(out[m][i, j], float(want[m]), rtol=1e-12,
                                           err_msg=f"{m} gain set {i} key {j}")


SWEEP_2DEV = r"""
import json, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, fsmc
gains = fsmc.batch_gains(C=np.linspace(10.0, 70.0, 7), g=np.linspace(300.0, 900.0, 7))
out = fsmc.sweep(fsmc.paper_plant(), gains, fsmc.paper_scenario(horizon=0.03),
                 keys=jax.random.split(jax.random.key(5), 2), progress=False)
print(json.dumps({"devices": jax.device_count(), "rms_error": out["rms_error"].tolist()}))
"""


def test_sweep_on_two_host_devices_equals_one_device():
    got = run_on_two_host_devices(SWEEP_2DEV, timeout=120)
    assert got["devices"] == 2
    gains = fsmc.batch_gains(C=np.linspace(10.0, 70.0, 7), g=np.linspace(300.0, 900.0, 7))
    want = fsmc.sweep(fsmc.paper_plant(), gains, fsmc.paper_scenario(horizon=0.03),
                      keys=jax.random.split(jax.random.key(5), 2), progress=False)
    assert jax.device_count() == 1
    np.testing.assert_allclose(np.asarray(got["rms_error"]), want["rms_error"], rtol=1e-12)


def test_use_all_cpu_cores_sets_one_intra_op_thread_unless_the_user_chose(monkeypatch):
    from fsmc import devices

    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    monkeypatch.delenv("NPROC", raising=False)
    assert fsmc.use_all_cpu_cores() == 3
    assert devices.os.environ["NPROC"] == "1"
    monkeypatch.setenv("NPROC", "4")
    fsmc.use_all_cpu_cores()
    assert devices.os.environ["NPROC"] == "4"
