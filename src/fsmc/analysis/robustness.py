"""Robustness of the multivariable loop at the plant input (and output): disk margins, the
peak singular values of S and T, and the delay margin.

At the plant output (``opening="output"``) the loop is broken at the position sensors: the
input ``noise`` perturbs each sensor's reading and the output ``sensed`` is what the sensor
reads, so ``H = sensed / noise = -(I + L_o)^-1 L_o`` and the same formulas give the output
disk margins (a gain and phase change of each measurement). The delay margin is the plant
input's.

The loop is broken at the plant input, at the force in force (after the computation delay,
before the actuator lag): the linearised loop's input ``f_in`` adds a force there that the
controller does not know, and its output ``force`` is the command in force. The closed-loop
transfer ``H = force / f_in`` is ``-(I + L)^-1 L`` for the loop transfer ``L`` at the input
(negative feedback), so that

    S = (I + L)^-1 = I + H,        T = L (I + L)^-1 = -H,        L = (I + H)^-1 - I.

**Disk margins** (Seiler, Packard and Gahinet, "An introduction to disk margins", IEEE
Control Systems Magazine 40(5), 2020). A loop tolerates every simultaneous gain and phase
change ``f`` in the disk ``D(alpha, sigma) = {(1 + (1 - sigma)/2 d) / (1 - (1 + sigma)/2 d),
|d| < alpha}`` (skew ``sigma``: 0 balanced, 1 gain increases only like S, -1 like T) up to
the disk margin ``alpha_max = 1 / max_w mu(S + (sigma - 1)/2 I)``:

- *loop at a time* (one input channel perturbed, the others closed): ``mu`` is the
  magnitude of the scalar ``S_ii + (sigma - 1)/2``, ``S_ii = 1 + H_ii``;
- *multiloop* (every channel perturbed at once, independently): ``mu`` with respect to a
  diagonal complex perturbation, bounded above here by ``min_D sigma_max(D M D^-1)`` over
  positive diagonal scalings D (a convex problem in ``log D``, solved per frequency; any D
  gives a valid bound, the minimisation makes it tight: for n <= 3 complex scalar blocks the
  bound equals mu).

Each disk margin gives the disk-based gain margin ``[gamma_min, gamma_max]`` (the disk's
real-axis intercepts, reported in dB as ``min(1/gamma_min, gamma_max)``) and phase margin
(the disk's largest angle), python-control's ``disk_margins`` conventions. A loop whose
nominal closed loop is unstable has margin 0.

**Delay margin**: the smallest extra delay tau at the plant input, the same on every
channel, at which a closed-loop pole reaches the unit circle: for each frequency w at which
an eigenvalue lambda of ``L(e^{jw dt})`` crosses ``|lambda| = 1``, ``tau = (pi + arg lambda)
mod 2 pi / w``; the margin is the smallest (in seconds, and in samples ``tau / dt``). A
delay of whole samples is exactly ``z^-d``; a fraction of a sample is read as ``e^{-j w
tau}``. ``inf`` when no eigenvalue reaches magnitude 1.

Everything is evaluated on a frequency grid (default `frequency_grid`, 2000 log-spaced points
up to Nyquist); a margin is the minimum over the grid, so a peak narrower than a grid step
can be missed (pass a denser ``freqs`` around a resonance). Pure JAX, batched over the
model's leading axes; worst case over a set of plants is the minimum over the batch
(`worst_case`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.analysis.frequency import (batched, finite_model, frequency_grid, frequency_response,
                                     nan_unless)
from fsmc.analysis.linear import LinearModel

REFINE = 24  # frequencies at which disk_margins minimises the D-scaling fully
MU_STEPS = 60  # iterations of the D-scaling minimisation per frequency
MU_SHARPNESS = (2.0, 8.0, 32.0, 128.0)  # continuation of the smooth maximum of the singular values
MU_POLISH = (512.0, 262144.0)  # then Newton's method, its sharpness growing between these
MU_NEWTON_STEPS = 24


# Where the loop is broken: the channels (input group, output group) of H = -(I + L)^-1 L.
# "input": a force at the plant input against the command in force; "output": a perturbation
# of the position sensors' reading against what they read (the loop's only measurement with
# the sensor model: the controller filters its velocity from the positions).
OPENINGS = {"input": ("f_in", "force"), "output": ("noise", "sensed")}


def _check_model(model, who: str) -> None:
    if not isinstance(model, LinearModel):
        raise ValueError(f"{who} needs a linearised loop (a fsmc.analysis.LinearModel from "
                         f"fsmc.linearize), got {type(model).__name__}")


def check_opening(model: LinearModel, opening: str, who: str) -> None:
    """`ValueError` naming what is missing for the loop broken at ``opening``."""
    _check_model(model, who)
    if opening not in OPENINGS:
        raise ValueError(f"{who}: opening must be one of {tuple(OPENINGS)}, got {opening!r}")
    ins, outs = OPENINGS[opening]
    if not model.names(ins) or not model.names(outs, "output"):
        raise ValueError(f"{who} at the plant {opening} needs a linearised loop with the "
                         f"channels {ins} and {outs} (a model from fsmc.linearize)")
    if opening == "output" and not isinstance(model.B, jax.core.Tracer):
        cols = [model.input_index(k) for k in model.names(ins)]
        if not np.any(np.asarray(model.B)[..., cols]) and not np.any(np.asarray(model.D)[..., cols]):
            raise ValueError(f"{who} at the plant output needs the position sensor in the loop: "
                             "this model reads the true state (Controller(ideal_sensor=True)), "
                             "so there is no measurement to perturb; linearise with "
                             "ideal_sensor=False")


def loop_transfer(model: LinearModel, freqs, opening: str = "input") -> jax.Array:
    """``H = -(I + L)^-1 L`` at the plant ``opening`` at ``freqs`` [Hz]: complex
    (..., n_f, n, n) (`OPENINGS`)."""
    ins, outs = OPENINGS[opening]
    return frequency_response(model, freqs, inputs=model.names(ins),
                              outputs=model.names(outs, "output"))


def input_transfer(model: LinearModel, freqs) -> jax.Array:
    """``H = force / f_in`` at ``freqs`` [Hz]: complex (..., n_f, n, n)."""
    return loop_transfer(model, freqs, "input")


def sensitivity(model: LinearModel, freqs, opening: str = "input") -> jax.Array:
    """``S = (I + L)^-1 = I + H`` at the plant ``opening``: complex (..., n_f, n, n)."""
    h = loop_transfer(model, freqs, opening)
    return h + jnp.broadcast_to(jnp.eye(h.shape[-1], dtype=h.dtype), h.shape)


def input_sensitivity(model: LinearModel, freqs) -> jax.Array:
    """``S = (I + L)^-1 = I + H`` at the plant input: complex (..., n_f, n, n)."""
    return sensitivity(model, freqs, "input")


def input_loop(model: LinearModel, freqs) -> jax.Array:
    """The loop transfer at the plant input ``L = (I + H)^-1 - I``: complex (..., n_f, n, n)."""
    s = input_sensitivity(model, freqs)
    eye = jnp.broadcast_to(jnp.eye(s.shape[-1], dtype=s.dtype), s.shape)
    return jnp.linalg.solve(s, eye) - eye


def loop_state_space(model: LinearModel, opening: str = "input") -> tuple:
    """``(A, B, C, D)`` of the loop transfer ``L`` at the plant ``opening`` (one model):
    ``L = (I + H)^-1 - I`` with ``H`` the closed loop between the opening's channels,
    realised by the inverse system and balanced (a diagonal state scaling). Needs scipy (a
    dependency of python-control)."""
    group_in, group_out = OPENINGS[opening]
    ins, outs = model.names(group_in), model.names(group_out, "output")
    m = model.select(ins, outs)
    A, B, C, D = (np.asarray(x, dtype=float) for x in (m.A, m.B, m.C, m.D))
    n = D.shape[0]
    E = np.linalg.inv(np.eye(n) + D)  # (I + H)^-1 = (A - B E C, B E, -E C, E)
    A, B, C = A - B @ E @ C, B @ E, -E @ C
    # The loop's states span many orders of magnitude (metres against newtons against kg):
    # a diagonal similarity that balances A (scipy's matrix_balance, exact in floating point:
    # powers of 2) lets python-control evaluate and close the loop to round-off.
    from scipy.linalg import matrix_balance

    _, T = matrix_balance(A, permute=False, separate=True)
    t = np.asarray(T[0], dtype=float)
    return A * (1.0 / t)[:, None] * t[None, :], B / t[:, None], C * t[None, :], E - np.eye(n)


@jax.custom_jvp
def _eigvalsh(a: jax.Array) -> jax.Array:
    """Eigenvalues of a Hermitian matrix whose derivative stays finite where they are
    repeated (``jnp.linalg.eigvalsh`` differentiates the eigenvectors too, and their
    1/(w_i - w_j) turns every gradient through a repeated eigenvalue into NaN)."""
    return jnp.linalg.eigvalsh(a)


@_eigvalsh.defjvp
def _eigvalsh_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    w, v = jnp.linalg.eigh(a)
    return w, jnp.real(jnp.einsum("ji,jk,ki->i", v.conj(), da, v))


@functools.partial(jax.jit, static_argnames=("steps", "polish"))
def mu_upper(m: jax.Array, steps: int = MU_STEPS, polish: bool = True) -> jax.Array:
    """An upper bound on the structured singular value of the complex (n, n) matrix ``m``
    for a diagonal complex perturbation: ``min_D sigma_max(D m D^-1)`` over positive diagonal
    D (log-scalings found by gradient steps on a smooth maximum of the singular values with
    increasing sharpness; the value returned is sigma_max at the scaling found, a valid bound
    for any D). Its derivative is that of sigma_max(D m D^-1) at the scaling found, D held
    (the envelope theorem: exact at the minimising D), finite also where singular values
    are repeated."""
    n = m.shape[-1]
    if n == 1:
        return jnp.abs(m[0, 0])
    value_of = m
    m = jax.lax.stop_gradient(m)  # the scaling is found without derivatives

    def sv2(d, m=m):  # squared singular values of D m D^-1, D = diag(exp(d))
        e = jnp.exp(d)
        a = m * (e[:, None] / e[None, :])
        return _eigvalsh(a.conj().T @ a)

    def smooth_max(d, t):
        s = sv2(d)
        top = jnp.max(s)
        return top * (1.0 + jnp.log(jnp.sum(jnp.exp(t * (s / top - 1.0)))) / t)

    # Osborne's balancing as a start (row and column norms equal: the Frobenius-optimal D).
    # A row or column without off-diagonal entries (exact zeros, as float32 rounds a weak
    # coupling) would send its scaling to infinity; the floor and the bound on the
    # log-scalings (exp(2 bound) times the entries stays finite) keep it a finite, valid D.
    real = jnp.real(m).dtype
    tiny, bound = jnp.finfo(real).tiny, 0.125 * float(np.log(jnp.finfo(real).max))

    def osborne(d, _):
        e = jnp.exp(d)
        a = jnp.abs(m) * (e[:, None] / e[None, :])
        off = a * (1.0 - jnp.eye(n))
        r, c = jnp.sum(off**2, axis=1), jnp.sum(off**2, axis=0)
        return jnp.clip(d + 0.25 * (jnp.log(c + tiny) - jnp.log(r + tiny)), -bound, bound), None

    d = jax.lax.scan(osborne, jnp.zeros(n, real), None, length=20)[0]
    d = d - d[0]
    if steps == 0:  # Osborne's scaling only: a valid, slightly conservative bound
        return jnp.sqrt(jnp.max(sv2(d, value_of)))
    for t in MU_SHARPNESS:
        grad = jax.grad(smooth_max)

        def step(carry, _):
            x, lr = carry
            g = grad(x, t)
            g = g - jnp.mean(g)
            x_new = x - lr * g / (jnp.sqrt(jnp.sum(g * g)) + 1e-30)
            better = smooth_max(x_new, t) < smooth_max(x, t)
            return (jnp.where(better, x_new, x), jnp.where(better, lr * 1.2, lr * 0.5)), None

        d = jax.lax.scan(step, (d, jnp.asarray(0.5, d.dtype)), None, length=steps)[0][0]
    if polish:
        d = _newton_polish(m, d, sv2)
    return jnp.sqrt(jnp.max(sv2(jax.lax.stop_gradient(d), value_of)))


def _newton_polish(m, d, sv2):
    """Damped Newton steps on the smooth maximum (in log form) over the n - 1 free
    log-scalings, its sharpness raised from `MU_POLISH[0]` to `MU_POLISH[1]`: where two
    singular values meet at the optimum (the usual case) the gradient stages stop about 1e-5
    short of the minimum; these reach about 1e-8 (measured against slycot's AB13MD)."""
    n = m.shape[-1]

    def smooth_log_max(x, t):
        s = sv2(jnp.concatenate([jnp.zeros(1, x.dtype), x]))
        top = jnp.max(s)
        return jnp.log(top) + jnp.log(jnp.sum(jnp.exp(t * (s / top - 1.0)))) / t

    grad, hess = jax.grad(smooth_log_max), jax.hessian(smooth_log_max)
    eye = jnp.eye(n - 1, dtype=d.dtype)
    trials = jnp.asarray((1.0, 0.5, 0.25, 0.125, 0.0), d.dtype)
    # one loop whose sharpness grows geometrically: one copy of the Newton step in the program
    lo, hi = MU_POLISH
    sharpness = jnp.geomspace(lo, hi, MU_NEWTON_STEPS).astype(d.dtype)

    def step(x, t):
        g, h = grad(x, t), hess(x, t)
        dx = -jnp.linalg.solve(h + (1e-9 + 1e-6 * jnp.trace(h)) * eye, g)
        dx = jnp.where(jnp.all(jnp.isfinite(dx)), dx, 0.0)  # a singular step: stay
        cands = x[None, :] + trials[:, None] * dx[None, :]
        vals = jax.vmap(lambda c: smooth_log_max(c, t))(cands)
        vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
        return cands[jnp.argmin(vals)], None  # the best of a short backtracking line

    x = jax.lax.scan(step, (d - d[0])[1:], sharpness)[0]
    return jnp.concatenate([jnp.zeros(1, x.dtype), x])


def disk_gain_phase(alpha, skew):
    """The disk-based gain margin [dB] and phase margin [deg] of disk margin ``alpha`` with
    ``skew`` (python-control's conventions: gain ``min(1/gamma_min, gamma_max)``)."""
    alpha = jnp.asarray(alpha)
    g_min = (1 - 0.5 * alpha * (1 - skew)) / (1 + 0.5 * alpha * (1 + skew))
    den = 1 - 0.5 * alpha * (1 + skew)
    g_max = jnp.where(den > 0, (1 + 0.5 * alpha * (1 - skew)) / jnp.where(den > 0, den, 1.0),
                      jnp.inf)
    gm = 20 * jnp.log10(jnp.minimum(jnp.where(g_min > 0, 1 / jnp.where(g_min > 0, g_min, 1.0),
                                                  jnp.inf), g_max))
    c = (1 + g_min * g_max) / (g_min + g_max)
    pm = jnp.where(jnp.isinf(g_max), 90.0,
                   jnp.where(jnp.abs(c) >= 1, jnp.inf,
                             jnp.degrees(jnp.arccos(jnp.clip(jnp.where(jnp.isinf(g_max), 0.0, c),
                                                             -1, 1)))))
    return gm, pm


class DiskMargins(NamedTuple):
    """Disk margins at the plant input (module docstring); leading axes: the model's batch.

    loop_at_a_time (..., n): per input channel, the others closed; multiloop (...): every
    channel at once. ``*_gain_db`` and ``*_phase_deg``: their disk-based gain [dB] and phase
    [deg] margins. ``*_frequency`` [Hz]: where the margin is smallest. ``alpha_loop`` (...,
    n_f, n) and ``alpha_multi`` (..., n_f): the margins per frequency; ``freqs`` (n_f,) [Hz].
    ``stable``: whether the nominal closed loop is stable (else every margin is 0).
    """

    loop_at_a_time: jax.Array
    multiloop: jax.Array
    loop_gain_db: jax.Array
    loop_phase_deg: jax.Array
    multiloop_gain_db: jax.Array
    multiloop_phase_deg: jax.Array
    loop_frequency: jax.Array
    multiloop_frequency: jax.Array
    alpha_loop: jax.Array
    alpha_multi: jax.Array
    freqs: jax.Array
    stable: jax.Array
    skew: float
    opening: str = "input"  # where the loop is broken: "input" (forces) or "output" (sensors)


def _stable(model: LinearModel) -> jax.Array:
    z = jnp.linalg.eigvals(model.A)
    return jnp.max(jnp.abs(z)) < 1.0


@batched("skew", "multiloop", "refine", "opening")
def _disk(model: LinearModel, freqs, skew: float, multiloop: bool, refine: int,
          opening: str = "input"):
    s = sensitivity(model, freqs, opening)  # (n_f, n, n)
    n = s.shape[-1]
    shift = 0.5 * (skew - 1.0)
    m = s + shift * jnp.broadcast_to(jnp.eye(n, dtype=s.dtype), s.shape)
    a_loop = 1.0 / jnp.abs(jnp.diagonal(m, axis1=-2, axis2=-1))  # (n_f, n)
    if not multiloop:
        a_multi = jnp.min(a_loop, axis=-1)
    else:
        # Osborne's scaling at every frequency (a valid bound), the full D-scaling at the
        # ``refine`` frequencies where that bound is largest (all of them with refine >= n_f)
        mu0 = jax.vmap(lambda x: mu_upper(x, 0))(m)
        k = min(int(refine), m.shape[0])
        if k >= m.shape[0]:
            mu = jax.vmap(mu_upper)(m)
        else:
            top = jnp.argsort(-mu0)[:k]
            mu = mu0.at[top].set(jax.vmap(mu_upper)(m[top]))
        a_multi = 1.0 / jnp.minimum(mu, mu0)
    stable = _stable(model)
    return (jnp.where(stable, a_loop, 0.0), jnp.where(stable, a_multi, 0.0), stable)


def disk_margins(model: LinearModel, skew: float = 0.0, freqs=None, *,
                 multiloop: bool = True, refine: int = REFINE,
                 opening: str = "input") -> DiskMargins:
    """Loop-at-a-time and multiloop disk margins at the plant input (module docstring), or
    at the plant output with ``opening="output"`` (the position sensors' channels: a gain
    and phase change of each sensor's reading).

    ``model``: a linearised loop (`fsmc.linearize`; any batch of them). ``skew``: the disk's
    skew sigma (0 balanced). ``freqs`` [Hz]: the grid (default `frequency_grid` of the
    model's dt). ``multiloop=False`` skips the mu bound (``multiloop`` is then the smallest
    loop-at-a-time margin). ``refine``: the number of frequencies (those of the largest
    Osborne-scaled bound) at which the D-scaling is minimised; elsewhere ``alpha_multi`` is
    the Osborne-scaled bound, a valid but slightly conservative margin (the multiloop margin
    itself is exact whenever the worst frequency is among them; pass ``refine=len(freqs)``
    for every frequency).

    Example:
        >>> lin = fsmc.linearize(plant, gains, controller=ctrl)
        >>> dm = fsmc.analysis.disk_margins(lin)
        >>> dm.loop_at_a_time, dm.multiloop, dm.multiloop_phase_deg
    """
    check_opening(model, opening, "disk_margins")
    if isinstance(skew, (bool, str, bytes)) or np.ndim(skew) != 0:
        raise ValueError(f"disk_margins: skew must be a finite number, got {skew!r}")
    skew = float(skew)
    if not np.isfinite(skew):
        raise ValueError(f"disk_margins: skew must be a finite number, got {skew!r}")
    dt = jnp.reshape(model.dt, (-1,))[0]
    f = frequency_grid(dt) if freqs is None else jnp.atleast_1d(jnp.asarray(freqs, model.A.dtype))
    if isinstance(refine, bool) or not isinstance(refine, int) or refine < 1:
        raise ValueError(f"disk_margins: refine must be a positive int, got {refine!r}")
    a_loop, a_multi, stable = _disk(model, f, skew, bool(multiloop), refine, opening)
    lat = jnp.min(a_loop, axis=-2)
    mul = jnp.min(a_multi, axis=-1)
    lg, lp = disk_gain_phase(lat, skew)
    mg, mp = disk_gain_phase(mul, skew)
    # a NaN model (invalid inputs under tracing) has NaN margins, not those of an unstable loop
    lat, mul, lg, lp, mg, mp, lf, mf, a_loop, a_multi = nan_unless(finite_model(model), (
        lat, mul, lg, lp, mg, mp, f[jnp.argmin(a_loop, axis=-2)], f[jnp.argmin(a_multi, axis=-1)],
        a_loop, a_multi))
    return DiskMargins(lat, mul, lg, lp, mg, mp, lf, mf, a_loop, a_multi, f, stable, skew,
                       opening)


class SigmaPeaks(NamedTuple):
    """The peaks over frequency of the largest singular value of S and of T at the plant
    input (...), and where they are [Hz]."""

    s_peak: jax.Array
    t_peak: jax.Array
    s_frequency: jax.Array
    t_frequency: jax.Array


def sigma_peaks(model: LinearModel, freqs=None, *, opening: str = "input") -> SigmaPeaks:
    """``max_f sigma_max(S)`` and ``max_f sigma_max(T)`` at the plant input (or ``opening=
    "output"``, the position sensors) (grid maxima)."""
    check_opening(model, opening, "sigma_peaks")
    dt = jnp.reshape(model.dt, (-1,))[0]
    f = frequency_grid(dt) if freqs is None else jnp.atleast_1d(jnp.asarray(freqs, model.A.dtype))
    s = sensitivity(model, f, opening)
    t = jnp.broadcast_to(jnp.eye(s.shape[-1], dtype=s.dtype), s.shape) - s
    ss = jnp.linalg.svd(s, compute_uv=False)[..., 0]
    ts = jnp.linalg.svd(t, compute_uv=False)[..., 0]
    return SigmaPeaks(*nan_unless(finite_model(model), (
        jnp.max(ss, -1), jnp.max(ts, -1), f[jnp.argmax(ss, -1)], f[jnp.argmax(ts, -1)])))


class DelayMargin(NamedTuple):
    """The delay margin at the plant input: ``seconds`` and ``samples`` (extra delay, the
    same on every channel, that puts a closed-loop pole on the unit circle), and the
    crossover ``frequency`` [Hz] where it happens. 0 for an unstable loop; inf when no
    eigenvalue of L reaches magnitude 1."""

    seconds: jax.Array
    samples: jax.Array
    frequency: jax.Array


@batched()
def _delay(model: LinearModel, f):
    loop = input_loop(model, f)  # (n_f, n, n)
    lam = jnp.linalg.eigvals(loop)  # (n_f, n)
    # pair the eigenvalues of neighbouring frequencies by sorting on the angle of the
    # eigenvalues is fragile; take instead every |lambda| - 1 sign change of each sorted
    # magnitude track (a crossing of |lambda| = 1 by some eigenvalue)
    order = jnp.argsort(jnp.abs(lam), axis=-1)
    lam = jnp.take_along_axis(lam, order, axis=-1)
    g = jnp.log(jnp.abs(lam))
    w = 2 * jnp.pi * f
    cross = (g[:-1] * g[1:] <= 0) & (g[:-1] != g[1:])
    t = jnp.where(cross, g[:-1] / jnp.where(cross, g[:-1] - g[1:], 1.0), 0.0)  # in [0, 1]
    wc = w[:-1, None] + t * (w[1:, None] - w[:-1, None])
    ang0, ang1 = jnp.angle(lam[:-1]), jnp.angle(lam[1:])
    dang = jnp.angle(jnp.exp(1j * (ang1 - ang0)))
    ang = ang0 + t * dang
    tau = jnp.mod(jnp.pi + ang, 2 * jnp.pi) / wc
    tau = jnp.where(cross, tau, jnp.inf)
    k = jnp.argmin(tau.reshape(-1))
    best = tau.reshape(-1)[k]
    fc = (wc.reshape(-1)[k]) / (2 * jnp.pi)
    stable = _stable(model)
    best = jnp.where(stable, best, 0.0)
    return best, jnp.where(jnp.isfinite(best), fc, jnp.nan)


def delay_margin(model: LinearModel, freqs=None) -> DelayMargin:
    """The delay margin at the plant input (module docstring), in seconds and samples.

    Example:
        >>> fsmc.analysis.delay_margin(fsmc.linearize(plant, gains, controller=ctrl)).samples
    """
    _check_model(model, "delay_margin")
    if not model.names("f_in"):
        raise ValueError("delay_margin needs a linearised loop with the plant-input channels "
                         "f_in (a model from fsmc.linearize)")
    dt = jnp.reshape(model.dt, (-1,))[0]
    f = (frequency_grid(dt, n=8000) if freqs is None
         else jnp.atleast_1d(jnp.asarray(freqs, model.A.dtype)))
    tau, fc = nan_unless(finite_model(model), _delay(model, f))
    return DelayMargin(tau, tau / model.dt, fc)


def worst_case(values, *, larger_is_better: bool = True) -> jax.Array:
    """The worst value over a batch of models (a set of plants): the minimum of margins (the
    maximum of peaks with ``larger_is_better=False``) over all leading axes."""
    v = jnp.asarray(values)
    return jnp.min(v) if larger_is_better else jnp.max(v)


__all__ = ["DiskMargins", "DelayMargin", "SigmaPeaks", "disk_margins", "delay_margin",
           "sigma_peaks", "input_sensitivity", "input_loop", "input_transfer", "OPENINGS",
           "loop_transfer", "sensitivity", "check_opening",
           "loop_state_space", "mu_upper", "disk_gain_phase", "worst_case"]
