"""Margins of the linearised loops: gain and phase crossings found on a frequency grid and
refined by Newton steps on the exact response (differentiable), the loop report (phase and
gain margins, Ms, bandwidth per coordinate) and its SISO form. The responses come from
`fsmc.analysis.frequency`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from fsmc.analysis.frequency import (MAX_CROSSINGS, NEWTON, batched, finite_model, frequency_grid,
                                     nan_unless, response_at)
from fsmc.analysis.linear import LinearModel

# --- crossings on a grid, refined -------------------------------------------------------------


def _derivatives(A, B, C, D, dt, x):
    """H, dH/dx and d^2H/dx^2 at x = log f (f in Hz): one LU factorisation of zI - A.

    With R = (zI - A)^-1: H = C R B + D, H_z = -C R^2 B, H_zz = 2 C R^3 B; and
    z = exp(j theta), theta = 2 pi dt e^x, so z_x = j theta z, z_xx = (j theta - theta^2) z.
    """
    theta = 2.0 * jnp.pi * dt * jnp.exp(x)
    z = jnp.exp(1j * theta)
    n = A.shape[-1]
    lu = jax.scipy.linalg.lu_factor(z * jnp.eye(n, dtype=z.dtype) - A.astype(z.dtype))
    x1 = jax.scipy.linalg.lu_solve(lu, B.astype(z.dtype))
    x2 = jax.scipy.linalg.lu_solve(lu, x1)
    x3 = jax.scipy.linalg.lu_solve(lu, x2)
    h, hz, hzz = C @ x1 + D, -(C @ x2), 2.0 * (C @ x3)
    zx = 1j * theta * z
    zxx = (1j * theta - theta * theta) * z
    return h, hz * zx, hzz * zx * zx + hz * zxx


# The four kinds of point refined on the frequency axis, per loop.
GC, PC, BW, PK = 0, 1, 2, 3


def _nonzero(v):
    """``v`` with exact zeros replaced by 1 (the points where they occur are not used; this
    keeps logs, quotients and their gradients finite there)."""
    return jnp.where(v == 0, jnp.ones_like(v), v)


def _loop_terms(h, h1, h2, open_loop: bool):
    """(L, L', S, S', S'') of a loop from its transfer H and H's derivatives in log f:
    ``H = L`` (an open loop) or ``H = T`` (closed loop, ``S = 1 - T``, ``L = T/S``)."""
    if open_loop:
        L, L1 = _nonzero(h), h1
        S = 1.0 / _nonzero(1.0 + L)
        S1 = -h1 * S * S
        S2 = -h2 * S * S + 2.0 * h1 * h1 * S * S * S
    else:
        S, S1, S2 = _nonzero(1.0 - h), -h1, -h2
        L, L1 = _nonzero(h / S), h1 / (S * S)
    return L, L1, S, S1, S2


def _objective(kind, L, L1, S, S1, S2):
    """F and dF/dx (x = log f) of the equation a point of ``kind`` solves:
    GC ``log|L| = 0``; PC ``Im L / |L| = 0``; BW ``log|S| = -3 dB``; PK ``d log|S| / dx = 0``."""
    rl, rs = L1 / L, S1 / S
    aL = jnp.abs(L)
    F = jnp.select([kind == GC, kind == PC, kind == BW],
                   [jnp.log(aL), jnp.imag(L) / aL, jnp.log(jnp.abs(S)) + 0.5 * jnp.log(2.0)],
                   jnp.real(rs))
    dF = jnp.select([kind == GC, kind == PC, kind == BW],
                    [jnp.real(rl), jnp.real(L) / aL * jnp.imag(rl), jnp.real(rs)],
                    jnp.real(S2 / S - rs * rs))
    return F, dF


def _candidates(vals, k):
    """Up to ``k`` grid intervals [i, i + 1] where ``vals`` changes sign: (idx, valid)."""
    mask = jnp.sign(vals[:-1]) * jnp.sign(vals[1:]) <= 0
    idx = jnp.nonzero(mask, size=k, fill_value=0)[0]
    return idx, jnp.arange(k) < jnp.sum(mask)


def _secant(xs, vals, idx):
    lo, hi, flo, fhi = xs[idx], xs[idx + 1], vals[idx], vals[idx + 1]
    den = jnp.where(fhi != flo, fhi - flo, 1.0)
    return jnp.clip(lo - flo * (hi - lo) / den, lo, hi), lo, hi


def _safe_div(a, b):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


class LoopReport(NamedTuple):
    """Margins, peak sensitivity and bandwidth of each loop (arrays of (..., n_loops)).

    ``gm`` (ratio) and ``gm_db`` [dB] at the phase crossover ``f_pc`` [Hz]: python-control's
    choice, the crossover whose margin is nearest 1 (``|log gm|`` smallest); ``gm_up_db``
    [dB]: the gain-increase margin (smallest ``gm > 1``; ``inf`` if none); ``gm_down_db``
    [dB]: the gain-reduction margin of a conditionally stable loop (largest ``gm < 1``;
    ``-inf`` if none). ``pm`` [deg] at the gain crossover ``f_gc`` [Hz] (of several, the
    smallest ``|pm|``). ``ms``: the peak of ``|S|``, at ``f_ms`` [Hz]. ``bandwidth`` [Hz]:
    the first frequency where ``|S|`` rises through -3 dB. A margin of ``inf`` (bandwidth
    ``inf``) and a frequency of ``nan`` mean that there is no such crossing.
    """

    gm: jax.Array
    gm_db: jax.Array
    gm_up_db: jax.Array
    gm_down_db: jax.Array
    f_pc: jax.Array
    pm: jax.Array
    f_gc: jax.Array
    ms: jax.Array
    f_ms: jax.Array
    bandwidth: jax.Array


def _analyse(m: LinearModel, logf, open_loop: bool) -> LoopReport:
    """`LoopReport` of the loops on the diagonal of the square model ``m`` (one model)."""
    nl, K, n = m.D.shape[-1], MAX_CROSSINGS, logf.shape[0]
    frozen = jax.lax.stop_gradient(m)
    x_nyq = jnp.log(0.5 / m.dt)
    half = 0.5 * jnp.log(2.0)

    # 1. the grid, with the Nyquist frequency as an extra last point (no gradient)
    xs = jnp.append(logf, x_nyq)
    hg = jax.vmap(lambda x: jnp.diagonal(
        response_at(frozen.A, frozen.B, frozen.C, frozen.D, frozen.dt, jnp.exp(x))))(xs)
    zero = jnp.zeros_like(hg)
    Lg, _, Sg, _, _ = _loop_terms(hg, zero, zero, open_loop)  # (n + 1, nl)

    # 2. per loop, bracket: K gain crossovers, K phase crossovers and the Nyquist frequency,
    # the first -3 dB crossing of |S| and the peak of |S|
    def bracket(Lc, Sc):
        gv = jnp.log(jnp.abs(Lc[:-1]))
        pv = jnp.imag(Lc[:-1]) / jnp.abs(Lc[:-1])
        bv = jnp.log(jnp.abs(Sc)) + half  # on xs, Nyquist included
        gi, gok = _candidates(gv, K)
        pi, pok = _candidates(pv, K)
        up = (bv[:-1] < 0) & (bv[1:] >= 0)
        bi = jnp.nonzero(up, size=1, fill_value=0)[0]
        x_g, lo_g, hi_g = _secant(logf, gv, gi)
        x_p, lo_p, hi_p = _secant(logf, pv, pi)
        x_b, lo_b, hi_b = _secant(xs, bv, bi)
        k = jnp.argmax(bv)
        pk = jnp.array([xs[k]])
        lo_k, hi_k = xs[jnp.maximum(k - 1, 0)], xs[jnp.minimum(k + 1, n)]
        nyq = jnp.array([x_nyq])
        x0 = jnp.concatenate([x_g, x_p, nyq, x_b, pk])
        lo = jnp.concatenate([lo_g, lo_p, nyq, lo_b, jnp.array([lo_k])])
        hi = jnp.concatenate([hi_g, hi_p, nyq, hi_b, jnp.array([hi_k])])
        ok = jnp.concatenate([gok, pok, jnp.array([True, jnp.any(up), True])])
        return x0, lo, hi, ok, bv[k], bv[0] >= 0

    x0, lo, hi, ok, peak_grid, starts_above = jax.vmap(bracket, in_axes=1)(Lg, Sg)
    kinds = jnp.array([GC] * K + [PC] * (K + 1) + [BW, PK])
    M = kinds.shape[0]
    loops = jnp.broadcast_to(jnp.arange(nl)[:, None], (nl, M))
    kind = jnp.broadcast_to(kinds, (nl, M))

    def terms(model, x, c):
        h, h1, h2 = _derivatives(model.A, model.B, model.C, model.D, model.dt, x)
        return _loop_terms(h[c, c], h1[c, c], h2[c, c], open_loop)

    each_point = lambda fn: jax.vmap(jax.vmap(fn))

    # 3. Newton steps on the frozen model, each point within its bracket
    def body(_, x):
        F, dF = _objective(kind, *each_point(lambda xi, c: terms(frozen, xi, c))(x, loops))
        return jnp.clip(x - _safe_div(F, dF), lo, hi)

    x = jax.lax.stop_gradient(jax.lax.fori_loop(0, NEWTON, body, x0))

    # 3b. one more step on the live model from the converged points: its derivative is the
    # implicit-function derivative of each point (the peak's point needs none, by the
    # envelope theorem, and the Nyquist point is fixed)
    L, L1, S, S1, S2 = each_point(lambda xi, c: terms(m, xi, c))(x, loops)
    F, dF = _objective(kind, L, L1, S, S1, S2)
    x_star = jnp.where((kind == PK) | (lo == hi), x, x - _safe_div(F, dF))

    # 4. the quantities at the refined points, to first order from the last step's start
    dx = x_star - x
    rl = L1 / L
    log_L = jnp.log(jnp.abs(L)) + jnp.real(rl) * dx
    arg_L = jnp.angle(L) + jnp.imag(rl) * dx

    # 5. the margins of each loop
    g = slice(0, K)
    pm_all = jnp.remainder(jnp.degrees(arg_L[:, g]), 360.0) - 180.0
    j = jnp.argmin(jnp.where(ok[:, g], jnp.abs(pm_all), jnp.inf), axis=1)
    pick = lambda a, j: jnp.take_along_axis(a, j[:, None], axis=1)[:, 0]
    any_gc = jnp.any(ok[:, g], axis=1)
    pm = jnp.where(any_gc, pick(pm_all, j), jnp.inf)
    f_gc = jnp.where(any_gc, jnp.exp(pick(x_star[:, g], j)), jnp.nan)

    p = slice(K, 2 * K + 1)
    valid = ok[:, p] & (jnp.real(L[:, p]) < 0) & jnp.isfinite(log_L[:, p])
    log_gm = jnp.where(valid, -log_L[:, p], 0.0)
    j = jnp.argmin(jnp.where(valid, jnp.abs(log_gm), jnp.inf), axis=1)
    any_pc = jnp.any(valid, axis=1)
    to_db = 20.0 / jnp.log(10.0)
    gm_db = jnp.where(any_pc, to_db * pick(log_gm, j), jnp.inf)
    gm = jnp.where(any_pc, jnp.exp(pick(log_gm, j)), jnp.inf)
    f_pc = jnp.where(any_pc, jnp.exp(pick(x_star[:, p], j)), jnp.nan)
    up, down = valid & (log_gm > 0), valid & (log_gm < 0)
    gm_up = jnp.min(jnp.where(up, log_gm, jnp.inf), axis=1)
    gm_down = jnp.max(jnp.where(down, log_gm, -jnp.inf), axis=1)
    gm_up_db = jnp.where(jnp.any(up, axis=1), to_db * gm_up, jnp.inf)
    gm_down_db = jnp.where(jnp.any(down, axis=1), to_db * gm_down, -jnp.inf)

    # 6. bandwidth and peak sensitivity
    b, k = 2 * K + 1, 2 * K + 2
    bw = jnp.where(ok[:, b], jnp.exp(x_star[:, b]), jnp.inf)
    bw = jnp.where(starts_above, jnp.exp(logf[0]), bw)
    log_s = jnp.log(jnp.abs(S[:, k])) + jnp.real(S1[:, k] / S[:, k]) * dx[:, k]
    # a refined peak below the grid's maximum (a step towards a minimum) falls back to it
    better = log_s + half >= peak_grid
    ms = jnp.where(better, jnp.exp(log_s), jnp.exp(peak_grid - half))
    f_ms = jnp.exp(x_star[:, k])
    return LoopReport(gm, gm_db, gm_up_db, gm_down_db, f_pc, pm, f_gc, ms, f_ms, bw)


def _grid(model: LinearModel, freqs):
    f = frequency_grid(model.dt) if freqs is None else jnp.asarray(freqs, dtype=model.A.dtype)
    return jnp.log(f)


@batched()
def loop_report(model: LinearModel, freqs=None) -> LoopReport:
    """`LoopReport` (margins, peak sensitivity, bandwidth) of each function coordinate's loop,
    ``T_c = u[c]/d_in[c]``, ``S_c = 1 - T_c``, ``L_c = T_c/S_c``: (..., n) arrays, one entry
    per coordinate (``model.coordinates``).
    ``freqs``: the search grid [Hz] (default `frequency_grid`)."""
    m = model.select(model.names(model.loop_input), model.names("u", "output"))
    return nan_unless(finite_model(model), _analyse(m, _grid(model, freqs), open_loop=False))


@batched("output", "input")
def siso_report(model: LinearModel, output: str | None = None, input: str | None = None,
                freqs=None) -> LoopReport:
    """`LoopReport` of the model's own transfer ``output / input`` read as an open loop
    ``L`` (negative feedback; ``S = 1/(1 + L)``), e.g. a textbook loop built with
    `LinearModel.from_matrices`: (..., 1) arrays."""
    m = model.select((input or model.inputs[0],), (output or model.outputs[0],))
    return nan_unless(finite_model(model), _analyse(m, _grid(model, freqs), open_loop=True))


class Margins(NamedTuple):
    """Gain margin ``gm`` (ratio), ``gm_db``, ``gm_up_db``, ``gm_down_db`` [dB] at ``f_pc``
    [Hz]; phase margin ``pm`` [deg] at ``f_gc`` [Hz] (see `LoopReport`)."""

    gm: jax.Array
    gm_db: jax.Array
    gm_up_db: jax.Array
    gm_down_db: jax.Array
    f_pc: jax.Array
    pm: jax.Array
    f_gc: jax.Array


def margins(model: LinearModel, freqs=None) -> Margins:
    """Gain and phase margins of each coordinate's loop ``L_c`` ((..., n) arrays)."""
    r = loop_report(model, freqs)
    return Margins(r.gm, r.gm_db, r.gm_up_db, r.gm_down_db, r.f_pc, r.pm, r.f_gc)


def siso_margins(model: LinearModel, output: str | None = None, input: str | None = None,
                 freqs=None) -> Margins:
    """Margins of the model's transfer ``output / input`` read as an open loop (scalars)."""
    r = siso_report(model, output, input, freqs)
    return Margins(*(a[..., 0] for a in (r.gm, r.gm_db, r.gm_up_db, r.gm_down_db, r.f_pc,
                                         r.pm, r.f_gc)))
