"""Scalar frequency-domain criteria of a gain set, for tuning objectives and constraints.

Each is a pure function ``(plant, gains, controller, scenario=None, ...) -> array``:
`linearize` the closed loop at rest, then read its `loop_report` or its poles. They are
differentiable in the gains (and the plant), `jax.jit`-able with the controller static and
`jax.vmap`-able over gain sets:

    >>> crit = jax.jit(fsmc.analysis.peak_sensitivity, static_argnames="controller")
    >>> ms = jax.vmap(lambda g: crit(plant, g, controller=ctrl))(many_gains)   # (B,)
    >>> grad = jax.grad(lambda g: fsmc.analysis.phase_margin(plant, g, ctrl))(gains)

By default each reduces over the n function coordinates (n the plant's axes) to the worst
one (largest Ms, smallest margins and bandwidth); ``per_coordinate=True`` returns the (n,)
values. Where the worst coordinate is tied (equal gains in every coordinate) the gradient of
the reduction is shared among the tied coordinates. ``environment``: an `fsmc.Environment`
the loop is linearised with (a bilateral pair's operator holding its master). Run them in
float64. See `fsmc.analysis.frequency` for how
each quantity is defined and computed, and its accuracy.
"""

from __future__ import annotations

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.analysis import robustness
from fsmc.analysis.frequency import spectral_abscissa
from fsmc.analysis.margins import loop_report
from fsmc.analysis.linear import linearize
from fsmc.analysis.transparency import IDEAL, hybrid_matrix, pair_stable
from fsmc.model.controller import Controller

GAIN_MARGIN_KINDS = ("increase", "decrease", "nearest")


def _flagged(fn):
    """``fn`` returning NaN where the plant or the gains break their rules (a value traced
    under jit, vmap or grad; concrete ones are refused before anything compiles): a margin of
    an invalid loop is not a plausible number (an absent crossover would read as an infinite
    margin)."""
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        from fsmc.rollout.step import _violations

        value = fn(*args, **kwargs)
        given = signature.bind(*args, **kwargs).arguments
        flags = _violations(given["plant"]) + _violations(given["gains"])
        bad = functools.reduce(jnp.logical_or, [jnp.any(b) for b in flags], jnp.bool_(False))
        return jax.tree_util.tree_map(lambda v: jnp.where(bad, jnp.nan, v), value)

    return wrapped


def _report(plant, gains, controller, scenario, freqs, environment=None):
    model = linearize(plant, gains, controller, scenario, environment)
    # without freqs, the call of `loop_report(model)`: one compiled program for both
    return loop_report(model) if freqs is None else loop_report(model, freqs)


@_flagged
def peak_sensitivity(plant, gains, controller: Controller = Controller(), scenario=None, *,
                     environment=None,
                     per_coordinate: bool = False, freqs=None):
    """Peak input sensitivity ``Ms = max_f |S_c(f)|`` (ratio; 1/Ms is the smallest distance
    of the loop's Nyquist curve from -1): the largest over the coordinates, or (n,)."""
    ms = _report(plant, gains, controller, scenario, freqs, environment).ms
    return ms if per_coordinate else jnp.max(ms)


@_flagged
def gain_margin(plant, gains, controller: Controller = Controller(), scenario=None, *,
                environment=None,
                kind: str = "increase", per_coordinate: bool = False, freqs=None):
    """Gain margin [dB] of the coordinate loops: ``"increase"`` (default) the factor by which
    the loop gain can grow before instability (``inf`` if it can grow without bound),
    ``"decrease"`` the (negative) factor by which it can shrink in a conditionally stable
    loop (a DOB's low-frequency phase crossover; ``-inf`` if none), ``"nearest"``
    python-control's choice, the one nearest 0 dB. Reduced to the worst coordinate (the
    smallest increase margin, the decrease margin nearest 0 dB)."""
    if kind not in GAIN_MARGIN_KINDS:
        raise ValueError(f"gain_margin kind must be one of {GAIN_MARGIN_KINDS}, got {kind!r}")
    r = _report(plant, gains, controller, scenario, freqs, environment)
    value = {"increase": r.gm_up_db, "decrease": r.gm_down_db, "nearest": r.gm_db}[kind]
    if per_coordinate:
        return value
    if kind == "decrease":
        return jnp.max(value)
    if kind == "nearest":
        return value[jnp.argmin(jnp.abs(value))]
    return jnp.min(value)


@_flagged
def phase_margin(plant, gains, controller: Controller = Controller(), scenario=None, *,
                 environment=None,
                 per_coordinate: bool = False, freqs=None):
    """Phase margin [deg] of the coordinate loops (the smallest over the coordinates)."""
    pm = _report(plant, gains, controller, scenario, freqs, environment).pm
    return pm if per_coordinate else jnp.min(pm)


@_flagged
def bandwidth(plant, gains, controller: Controller = Controller(), scenario=None, *,
              environment=None,
              per_coordinate: bool = False, freqs=None):
    """Closed-loop bandwidth [Hz]: the first frequency at which ``|S_c|`` rises through
    -3 dB (the smallest over the coordinates)."""
    bw = _report(plant, gains, controller, scenario, freqs, environment).bandwidth
    return bw if per_coordinate else jnp.min(bw)


@_flagged
def max_pole_real(plant, gains, controller: Controller = Controller(), scenario=None, *,
                  environment=None,
                  temperature: float = 0.0):
    """The largest real part [1/s] of the closed loop's continuous-equivalent poles,
    ``log(max |z|) / dt`` (negative: stable; pure delays at z = 0 do not count).
    ``temperature`` [1/s] > 0: a smooth upper bound within ``temperature * log(s)`` (s states),
    differentiable also where the dominant pole is repeated (equal gains in every
    coordinate make each pole n-fold)."""
    return spectral_abscissa(linearize(plant, gains, controller, scenario, environment),
                             temperature)


@_flagged
def disk_margin(plant, gains, controller: Controller = Controller(), scenario=None, *,
                environment=None,
                multiloop: bool = True, skew: float = 0.0, freqs=None):
    """The disk margin at the plant input (`fsmc.analysis.robustness`): multiloop (every
    input channel perturbed at once; default) or the smallest loop-at-a-time margin
    (``multiloop=False``). 0 for an unstable loop. Differentiable in the gains: the mu
    bound's derivative is that of sigma_max(D M D^-1) at the D-scaling found (the envelope
    theorem), finite also where the coordinates' loops are alike (repeated singular values)."""
    dm = robustness.disk_margins(linearize(plant, gains, controller, scenario, environment),
                                 skew=skew, freqs=freqs, multiloop=multiloop)
    return dm.multiloop if multiloop else jnp.min(dm.loop_at_a_time)


@_flagged
def loop_disk_margin(plant, gains, controller: Controller = Controller(), scenario=None, *,
                     environment=None,
                     skew: float = 0.0, freqs=None):
    """The smallest loop-at-a-time disk margin at the plant input (cheaper than the
    multiloop `disk_margin`, and larger or equal)."""
    return disk_margin(plant, gains, controller, scenario, multiloop=False, skew=skew,
                       freqs=freqs, environment=environment)


@_flagged
def delay_margin_samples(plant, gains, controller: Controller = Controller(), scenario=None, *,
                         environment=None,
                         freqs=None):
    """The delay margin at the plant input in samples (extra delay, every channel, that puts
    a closed-loop pole on the unit circle; 0 for an unstable loop)."""
    model = linearize(plant, gains, controller, scenario, environment)
    return robustness.delay_margin(model, freqs).samples


@_flagged
def delay_margin(plant, gains, controller: Controller = Controller(), scenario=None, *,
                 environment=None,
                 freqs=None):
    """The delay margin at the plant input [s]."""
    model = linearize(plant, gains, controller, scenario, environment)
    return robustness.delay_margin(model, freqs).seconds


@_flagged
def hybrid_deviation(plant, gains, controller: Controller = Controller(), scenario=None, *,
                     environment=None, band=(0.1, 10.0), scale: float = 10.0, points: int = 32,
                     master=0, slave=1):
    """How far a bilateral pair is from transparent over ``band`` [Hz]: the largest deviation
    of its hybrid matrix from ideal ``[[0, 1], [-1, 0]]`` on ``points`` log-spaced frequencies,
    entry by entry as `fsmc.analysis.transparency` measures it (``|H11| / scale``,
    ``|H12 - 1|``, ``|H21 + 1|``, ``|H22| scale``, ``scale`` in N s/m). 0 is ideal; at most
    ``tol`` means the transparency band reaches the top of ``band``. The pair is linearised
    without its terminations (the hand and the environment are the two ports the matrix
    relates), so ``environment`` is not used. Differentiable in the gains. ``inf`` for an
    unstable pair (`fsmc.analysis.transparency.pair_stable`), whose H describes no steady
    state."""
    del environment  # the two-port is read between its terminals
    band, scale, points = _check_hybrid_args(band, scale, points)
    lin = linearize(plant, gains, controller, scenario)
    f = jnp.geomspace(band[0], band[1], points)
    H = hybrid_matrix(lin, f, master=master, slave=slave)
    w = jnp.broadcast_to(jnp.asarray([[1.0 / scale, 1.0], [1.0, scale]]), H.shape)
    d = H - jnp.broadcast_to(jnp.asarray(IDEAL), H.shape)
    # |d| with a finite gradient where an entry is exactly ideal
    dev = jnp.sqrt(jnp.real(d) ** 2 + jnp.imag(d) ** 2 + 1e-300) * w
    return jnp.where(pair_stable(lin), jnp.max(dev), jnp.inf)


def _check_hybrid_args(band, scale, points):
    """``hybrid_deviation``'s band [Hz] (two ascending positive frequencies), scale [N s/m]
    (a positive number) and points (an int >= 2), checked; returns them as floats and int."""
    number = lambda v: not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.number))
    try:
        lo, hi = band
    except (TypeError, ValueError):
        lo = hi = None
    if not (number(lo) and number(hi) and np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError("hybrid_deviation band must be two ascending positive finite "
                         f"frequencies (lo, hi) [Hz], got {band!r}")
    if not (number(scale) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"hybrid_deviation scale must be a positive number [N s/m], got {scale!r}")
    if isinstance(points, (bool, np.bool_)) or not isinstance(points, (int, np.integer)) or points < 2:
        raise ValueError(f"hybrid_deviation points must be an int >= 2, got {points!r}")
    return (float(lo), float(hi)), float(scale), int(points)
