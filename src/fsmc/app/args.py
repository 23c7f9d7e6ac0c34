"""argparse value types shared by the command line and its jobs."""

from __future__ import annotations

import argparse
import math


def positive_float(text: str) -> float:
    """argparse type: a positive, finite float."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive, finite number, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


SEED_MAX = 2**32 - 1  # = fsmc.study.SEED_MAX: jax.random.key wraps larger seeds


def seed_int(text: str) -> int:
    """argparse type: a PRNG seed, 0 .. 2**32 - 1 (larger seeds would wrap to the same key)."""
    value = non_negative_int(text)
    if value > SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be at most 2**32 - 1 = {SEED_MAX} (the PRNG key's "
                                         f"range), got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def out_dir(text: str) -> str:
    """An output folder: a non-empty path (an empty one would write into the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must be a folder path, got {text!r} (an empty path "
                                         "would write into the current folder)")
    return text


def file_path(text: str) -> str:
    """A file argument: a non-empty path (an empty one, as an unset shell variable gives,
    would silently fall back to the default)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"must be a file path, got {text!r}")
    return text
