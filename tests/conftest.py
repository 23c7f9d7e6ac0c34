"""Strict numerics for the whole suite: float64 and no implicit rank promotion."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

# One XLA intra-op thread per process (the CPU client reads NPROC when it starts). jaxlib
# 0.10.2's batched LAPACK kernels fan a batch out over that pool and wait on it; when every
# pool thread is such a waiter (two concurrent batched solves on a 2-core machine) the program
# never finishes: measured, 10 of 19 runs of a vmapped constraint gradient hung with 2 threads,
# 0 of 11 with NPROC=1 (README "Known issues"). The suite already runs one process per core.
os.environ.setdefault("NPROC", "1")

# Not XLA's backend optimisation level 0, though it compiles about 40 % faster
# (tests/test_one_loop.py: 251 s -> 155 s): it changes results at about 1e-9 relative (FMA
# contraction), and the shipped record, generated at the default level, then differs from a
# fresh one by 1.3e-9 (tests/test_own_machine.py, rtol 1e-9). The suite runs what users run.

# No persistent compilation cache: with jaxlib 0.10.2 its executable (de)serialisation crashed
# xdist workers (segmentation faults in executable.serialize() and in reading an entry) in
# three full runs; every process compiles for itself.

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
