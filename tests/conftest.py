"""Strict numerics for the whole suite: float64 and no implicit rank promotion."""

import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

# One XLA intra-op thread per process (the CPU client reads NPROC when it starts). jaxlib
# 0.10.2's batched LAPACK kernels fan a batch out over that pool and wait on it; when every
# pool thread is such a waiter (two concurrent batched solves on a 2-core machine) the program
# never finishes: measured, 10 of 19 runs of a vmapped constraint gradient hung with 2 threads,
# 0 of 11 with NPROC=1 (README "Known issues"). The suite already runs one process per core.
os.environ.setdefault("NPROC", "1")

# XLA's backend optimisation level 1 instead of the default 2: it compiles about 30 % faster
# (three estimators' sweeps, simulations and gradients of the paper loop: 13.9 s -> 9.9 s)
# and gave bit-identical results on those programs, quantised sensor included. Not level 0:
# it compiles about 40 % faster but changes results at about 1e-9 relative (no FMA
# contraction), and the shipped record, generated at the default level, then differs from a
# fresh one by 1.3e-9 (tests/test_own_machine.py).
# Subprocesses inherit the flag; a test that sets XLA_FLAGS for its own processes drops it.
#
# And the CPU backend's classic loop emitters instead of its MLIR fusion emitters
# (--xla_cpu_use_fusion_emitters=false): the suite's programs compile about 30 % faster (the
# paper loop's simulation 1.05 -> 0.75 s, its gradient 1.5 -> 1.05 s; a full run's compile
# time 1042 -> 642 s, its wall time 963 -> 720 s). The results are not bit-identical (the
# emitters round differently: 1e-17 to 1.3e-13 of the scale in float64), and the compiled
# kernels run large batches slower (users keep the fusion emitters). So
# tests/test_compiler_settings.py runs a set of these programs with users' settings in a
# fresh process and checks them against this process's results; FSMC_SUITE_XLA_FLAGS names
# the flags added here (empty where the caller set the level itself).
_SUITE_FLAGS = ("--xla_backend_optimization_level=1", "--xla_cpu_use_fusion_emitters=false")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                     *_SUITE_FLAGS]))
    os.environ["FSMC_SUITE_XLA_FLAGS"] = " ".join(_SUITE_FLAGS)
os.environ.setdefault("FSMC_SUITE_XLA_FLAGS", "")

# One persistent compilation cache for every process of a run (the xdist workers, notebook
# kernels, CLI and README subprocesses inherit the variables), in a fresh folder that the
# controlling process removes at the end: a program compiled once is read back elsewhere
# (1362 of 3280 compilations in a full run) instead of compiled again. A cached executable is
# the one compiled (the results are the same). Earlier, with XLA's default intra-op pool of
# two threads, serialising an executable crashed a worker in three full runs; with one thread
# (NPROC=1 above) none crashed in the three full runs that shared a cache this way.
# A cache folder the caller chose (JAX_COMPILATION_CACHE_DIR already set) is used and kept.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="fsmc-suite-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Subprocesses (notebook kernels, CLI and multi-process runs) import this checkout's fsmc too.
_SRC = str(Path(__file__).resolve().parents[1] / "src")
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [_SRC, os.environ.get("PYTHONPATH")]))


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Each test file starts from empty JAX caches: a worker otherwise keeps every program the
    files before it compiled (about 4.7 GiB per worker by the end of a full run)."""
    yield
    jax.clear_caches()
    gc.collect()


def pytest_unconfigure(config):
    """The process that made the run's compilation cache removes it (not an xdist worker)."""
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


# FSMC_SUITE_PROFILE=DIR: each process of the run writes DIR/<worker>.json with, per test, its
# wall time and the time this process spent tracing, lowering and compiling JAX programs (a
# subprocess's compilations are its own and not counted). For finding where the suite's time
# goes; off by default.
_PROFILE_DIR = os.environ.get("FSMC_SUITE_PROFILE")
if _PROFILE_DIR:
    import json
    import re
    import time

    from jax import monitoring

    _PROFILE = {}
    _CURRENT = ["(collection)"]

    def _record(event, seconds, **_):
        row = _PROFILE.setdefault(_CURRENT[0], {})
        key = event.rsplit("/", 1)[-1]
        row[key] = row.get(key, 0.0) + seconds
        if key == "backend_compile_duration":
            row["compiles"] = row.get("compiles", 0) + 1

    monitoring.register_event_duration_secs_listener(_record)

    import logging

    class _CompileLog(logging.Handler):
        """jax_log_compiles' "Finished XLA compilation of NAME in S sec", summed per NAME."""

        pattern = re.compile(r"Finished XLA compilation of (.+) in ([0-9.e+-]+) sec")

        def emit(self, record):
            match = self.pattern.search(record.getMessage())
            if match:
                row = _PROFILE.setdefault(_CURRENT[0], {}).setdefault("programs", {})
                name = match.group(1)
                row[name] = row.get(name, 0.0) + float(match.group(2))

    jax.config.update("jax_log_compiles", True)
    _log = logging.getLogger("jax._src.dispatch")
    _log.addHandler(_CompileLog())
    _log.propagate = False

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _CURRENT[0] = item.nodeid
        start = time.perf_counter()
        yield
        _PROFILE.setdefault(item.nodeid, {})["wall"] = time.perf_counter() - start
        _CURRENT[0] = "(between tests)"

    def pytest_sessionfinish(session):
        worker = getattr(session.config, "workerinput", {}).get("workerid", "main")
        Path(_PROFILE_DIR).mkdir(parents=True, exist_ok=True)
        (Path(_PROFILE_DIR) / f"{worker}.json").write_text(json.dumps(_PROFILE, indent=1))
