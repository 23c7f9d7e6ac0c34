"""Strict numerics for the whole suite: float64 and no implicit rank promotion."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent compilation cache for the suite, its xdist workers and its subprocesses
# (notebook kernels, CLI runs): identical programs compile once per machine.
_CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Subprocesses (notebook kernels, CLI and multi-process runs) import this checkout's fsmc too.
_SRC = str(Path(__file__).resolve().parents[1] / "src")
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [_SRC, os.environ.get("PYTHONPATH")]))
