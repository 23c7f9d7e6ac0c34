"""The suite's compiler settings give the numbers users get.

`tests/conftest.py` compiles the suite's programs with two XLA settings that users do not
run: backend optimisation level 1 and the CPU backend's classic loop emitters instead of its
MLIR fusion emitters (both compile faster). Every other test therefore checks programs
compiled that way. Here a fresh process compiles the same programs with users' settings
(no suite flags, no compilation cache) and runs them; its results are compared with this
process's:

- float64: the trajectories of four configurations (the paper loop; a quantised, noisy
  sensor with eq. 8; a smooth contact with the force observer; a nonlinear map), the sweep
  metrics of the second and third and the gradients of the first and third agree to 1e-12
  of each array's scale. The two emitters round differently (they contract and order
  floating-point operations differently), so the results are not bit-identical: measured 1e-17 to 1.3e-13 of the scale, the largest in the chattering sum
  of a diverging run;
- float32, the precision users run: the trajectory of the ideal-sensor loop under users'
  settings follows this process's float64 trajectory to 1e-5 of its amplitude, and the
  quantised metrics agree to 3e-3 (the bounds `tests/test_float32.py` checks under the
  suite's settings).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # the cases of test_one_loop and the runs of test_float32

CASES = ("paper", "previous_hard_skew_noise_hold_3_n_sub_2", "contact_smooth_observer_dob_robot",
         "nonlinear_map_dob_function_exact")
SWEPT = CASES[1:3]  # the quantised, noisy sensor; the contact
DIFFERENTIATED = CASES[0:3:2]  # the paper loop; the contact


def produce(path: str) -> None:
    """Run the compared programs in this process and save their results to ``path``."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import test_float32 as F
    import test_one_loop as T

    import fsmc

    out = {}
    for case in CASES:
        ctrl, plant, gains, sc, env = T.setup(case)
        one = jax.tree_util.tree_map(lambda a: a[1], gains)
        traj = fsmc.simulate(plant, one, sc, controller=ctrl, key=T.KEYS[0], environment=env)
        for f in ("q", "force", "sigma", "d_hat"):
            out[f"{case}/simulate/{f}"] = np.asarray(getattr(traj, f))
        if case in SWEPT:
            sw = fsmc.sweep(plant, gains, sc, controller=ctrl, keys=T.KEYS, metrics=T.METRICS,
                            environment=env, progress=False)
            for m in T.METRICS:
                out[f"{case}/sweep/{m}"] = np.asarray(sw[m])
        if case not in DIFFERENTIATED:
            continue
        grad = jax.grad(lambda g: fsmc.evaluate(plant, g, sc, controller=ctrl, key=T.KEYS[1],
                                                metrics=("rms_error",),
                                                environment=env)["rms_error"])(one)
        for f in ("C", "D", "g", "g_v"):
            out[f"{case}/grad/{f}"] = np.asarray(getattr(grad, f))
    for ideal in (True, False):
        q, metrics = F._run(False, "dob_function", ideal)
        out[f"float32/ideal={ideal}/q"] = q
        for m, v in metrics.items():
            out[f"float32/ideal={ideal}/{m}"] = np.asarray(v)
    np.savez(path, **out)


def test_users_compiler_settings_give_the_suites_numbers(tmp_path):
    env = dict(os.environ)
    suite = env["FSMC_SUITE_XLA_FLAGS"].split()  # what conftest added to XLA_FLAGS
    assert suite and all(f in env["XLA_FLAGS"].split() for f in suite)
    flags = [f for f in env["XLA_FLAGS"].split() if f not in suite]
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    users = tmp_path / "users.npz"
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); "
            f"import test_compiler_settings as t; t.produce({str(users)!r})")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    here = tmp_path / "suite.npz"
    produce(str(here))

    want, got = np.load(here), np.load(users)
    assert sorted(want) == sorted(got)
    for name in want:
        a, b = want[name], got[name]
        if name.startswith("float32/"):
            continue
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=name)
        fin = np.isfinite(a)
        scale = np.max(np.abs(a[fin])) if fin.any() else 0.0
        np.testing.assert_allclose(b[fin], a[fin], rtol=0, atol=1e-12 * scale, err_msg=name)

    # users' float32 against this process's float64 reference
    import jax
    import test_float32 as F

    for ideal in (True, False):
        q64, m64 = F._run(True, "dob_function", ideal)
        q32 = got[f"float32/ideal={ideal}/q"]
        assert q32.dtype == np.float64 and np.all(np.isfinite(q32))
        if ideal:
            assert np.max(np.abs(q32 - q64)) <= 1e-5 * np.max(np.abs(q64))
        for m, v in m64.items():
            np.testing.assert_allclose(float(got[f"float32/ideal={ideal}/{m}"]), v, rtol=3e-3,
                                       err_msg=m)
    assert jax.config.jax_enable_x64
