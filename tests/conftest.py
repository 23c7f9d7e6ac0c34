"""Strict numerics for the whole suite: float64 and no implicit rank promotion."""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

# No persistent compilation cache: with jaxlib 0.10.2 its executable (de)serialisation crashed
# xdist workers (segmentation faults in executable.serialize() and in reading an entry) in
# three full runs; every process compiles for itself.

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# Subprocesses (notebook kernels, CLI and multi-process runs) import this checkout's fsmc too.
_SRC = str(Path(__file__).resolve().parents[1] / "src")
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [_SRC, os.environ.get("PYTHONPATH")]))
