"""Poles, frequency responses, sensitivities and margins of a `LinearModel`, in JAX.

Everything here is a pure JAX function of the model's arrays: differentiable (in the gains,
through `linearize`), `jit`-able, and batched: a model with leading batch axes (from
``jax.vmap(linearize)``) is mapped over them, and the results carry the same leading axes.
Frequencies are in hertz, on the unit circle ``z = exp(j 2 pi f dt)``; poles in rad/s.
A loop of n axes has n function coordinates: the per-coordinate and per-axis transfers are
(..., n_f, n) arrays, one column per coordinate (axis) in the model's order
(``model.coordinates``, ``model.axes``).

**Loops, per function coordinate (loop-at-a-time, broken at the plant input).** With a
function-space force ``d_in[c]`` entering at the plant input, with the command (leg forces
``mass_nominal J^-1 d_in``, positive opposing the motion, added where ``f_in`` is: after
the computation delay, before an actuator lag, at the motor of a two-inertia axis) and the
command seen in function space, ``u[c] = J F / mass_nominal``, read at the same point, the
closed-loop transfer

    T_c(z) = u[c] / d_in[c]          (all other loops closed)

is the complementary sensitivity at the plant input: it is 1 at DC, where the controller
balances the disturbance. On a rigid axis without lag ``d_in`` and the disturbance
``d_phi`` (which acts with the disturbance forces, after a lag) are the same input; with a
lag or a compliant axis only ``d_in`` breaks the loop at one point, where ``u`` is read
(``u / d_phi`` then leaves the lag out of the loop, and its margins would read too large).
The input sensitivity is ``S_c = 1 - T_c`` and the loop gain of coordinate c with the other
loops closed is ``L_c = T_c / (1 - T_c)`` (negative feedback,
``T = L/(1 + L)``). With an exact model (true mass = nominal, linear map) the coordinates
decouple and ``L_c`` is the coordinate's own loop.

**Margins** (the conventions of python-control's ``stability_margins``):

- gain margin ``gm = 1/|L|`` at a phase crossover (``L`` real and negative, ``0 < f <=
  f_Nyquist``; the Nyquist frequency, where ``L`` is real, counts if ``L < 0`` there); of
  several, the one with the smallest ``|log gm|``; ``inf`` if there is none;
- phase margin ``pm = mod(angle(L), 360 deg) - 180 deg`` at a gain crossover (``|L| = 1``);
  of several, the one with the smallest ``|pm|``; ``inf`` if there is none.

How: ``L`` is evaluated on a log-spaced grid (`frequency_grid`, 2000 points from 0.01 Hz to
just below Nyquist), sign changes bracket the crossings, and each bracketed crossing is
refined by Newton steps in ``log f`` (derivatives of the response in closed form from one
LU factorisation of ``zI - A``). Differentiated through the steps, the last one, taken from
the converged point, gives the implicit-function derivative of the crossover frequency, so
``d pm / d gains`` includes the moving crossover (tested against central differences to
1e-8). The refined crossings are exact to the solver's precision (tested against
python-control's polynomial root-finding). A pair of crossings closer together than one
grid step (0.66 % in frequency) can be missed.

**Peak sensitivity** ``Ms_c = max_f |S_c|``: the grid maximum (the Nyquist frequency
included), refined by Newton steps on ``d log|S| / d log f = 0`` within the neighbouring grid
points. Its gradient is the partial derivative at the peak frequency (envelope theorem).
Error: the refined peak is exact to the solver's precision when the peak is resolved by the
grid; a peak narrower than a grid step can be missed.

**Bandwidth** of coordinate c: the first frequency at which ``|S_c|`` rises through
``1/sqrt(2)`` (-3 dB) from below: up to it, the loop rejects at least half the power of an
input disturbance. Refined like the crossovers; ``inf`` if ``|S_c|`` stays below -3 dB.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.analysis._compile import fast_jit
from fsmc.analysis.linear import LinearModel

N_GRID = 2000  # points of the default frequency grid
F_MIN = 0.01  # Hz, lowest frequency of the default grid
NYQUIST_GAP = 1e-4  # the grid stops this fraction below the Nyquist frequency
NEWTON = 4  # Newton steps to each refined point (one more carries the gradient)
MAX_CROSSINGS = 8  # crossings refined per loop and kind
Z_TOL = 1e-5  # |z| below this is a pure delay (z = 0), not a continuous-equivalent pole


def batched(*static: str):
    """Map ``fn(model, ...)`` over the model's leading batch axes, jitted (``static``: the
    names of the arguments that are static: names, flags, tolerances)."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(model: LinearModel, *args, **kwargs):
            f = lambda m: fn(m, *args, **kwargs)
            for _ in range(jnp.ndim(model.A) - 2):
                f = jax.vmap(f)
            return f(model)

        return fast_jit(wrapper, static_argnames=static)

    return deco


def finite_model(model: LinearModel) -> jax.Array:
    """Whether every entry of a model's matrices (and dt) is finite, per model of a batch (the
    batch shape): a loop whose inputs break their rules under tracing is linearised to NaN
    (`fsmc.linearize`), and its margins are then NaN too, not numbers that read as a verdict
    on the loop. Checked explicitly, not left to NaN propagation: XLA:CPU (jaxlib 0.10.2)
    drops NaN from min and max reductions over a few thousand elements (README "Known
    issues"), such as a margin's minimum over a frequency grid."""
    ok = jnp.isfinite(jnp.asarray(model.dt))  # () or the batch shape (...)
    for a in (model.A, model.B, model.C, model.D):
        ok = ok & jnp.all(jnp.isfinite(a), axis=(-2, -1))
    return ok


def nan_unless(ok, tree):
    """``tree`` with every floating leaf NaN where ``ok`` (the batch shape, leading the
    leaves' shapes) is False; other leaves kept."""
    ok = jnp.asarray(ok)

    def put(v):
        v = jnp.asarray(v)
        if not jnp.issubdtype(v.dtype, jnp.inexact):
            return v
        return jnp.where(jnp.reshape(ok, ok.shape + (1,) * (v.ndim - ok.ndim)), v, jnp.nan)
    return jax.tree_util.tree_map(put, tree)


def frequency_grid(dt, n: int = N_GRID, f_min: float = F_MIN) -> jax.Array:
    """``n`` log-spaced frequencies [Hz] from ``f_min`` to just below Nyquist ``1/(2 dt)``."""
    f_max = (1.0 - NYQUIST_GAP) * 0.5 / jnp.asarray(dt)
    return jnp.exp(jnp.linspace(jnp.log(f_min), jnp.log(f_max), n))


def _z(f, dt):
    return jnp.exp(1j * 2.0 * jnp.pi * f * dt)


def response_at(A, B, C, D, dt, f):
    """``C (zI - A)^-1 B + D`` at one frequency ``f`` [Hz], ``z = exp(j 2 pi f dt)``, from the
    matrices of one model (complex (p, m); the kernel of `frequency_response`)."""
    n = A.shape[-1]
    z = _z(f, dt)
    x = jnp.linalg.solve(z * jnp.eye(n, dtype=z.dtype) - A.astype(z.dtype), B.astype(z.dtype))
    return C @ x + D


def frequency_response(model: LinearModel, freqs, inputs=None, outputs=None) -> jax.Array:
    """The transfer matrices at ``freqs`` [Hz] (finite, in [0, Nyquist]): complex (..., n_f,
    n_outputs, n_inputs).

    ``inputs``/``outputs``: names (default all, in the model's order).
    """
    check_freqs(freqs, model.dt)
    return _frequency_response(model, freqs, inputs=inputs, outputs=outputs)


@batched("inputs", "outputs")
def _frequency_response(model: LinearModel, freqs, inputs=None, outputs=None) -> jax.Array:
    m = model.select(inputs, outputs) if (inputs is not None or outputs is not None) else model
    f = jnp.atleast_1d(jnp.asarray(freqs, dtype=m.A.dtype))
    return jax.vmap(lambda fi: response_at(m.A, m.B, m.C, m.D, m.dt, fi))(f)


def check_freqs(freqs, dt, who: str = "freqs") -> None:
    """`ValueError` naming the value unless ``freqs`` [Hz] is a number or a 1-D array of
    finite frequencies in [0, Nyquist] of the sample time ``dt`` (a sampled loop's response
    above Nyquist is an alias of one below it, and below 0 the conjugate). Traced values are
    not checked."""
    if isinstance(freqs, jax.core.Tracer):
        return
    try:
        f = np.asarray(freqs)
        ok = f.dtype.kind in "iuf" and f.ndim <= 1
    except Exception:  # noqa: BLE001 - not array-like at all
        ok = False
    if not ok:
        raise ValueError(f"{who} must be a frequency or a 1-D array of frequencies [Hz], got "
                         f"{freqs!r}")
    f = f.astype(float)
    if not np.all(np.isfinite(f)) or np.any(f < 0):
        bad = f[~(np.isfinite(f) & (f >= 0))][0]
        raise ValueError(f"{who} must be finite and >= 0 [Hz], got {bad!r}")
    if isinstance(dt, jax.core.Tracer):
        return
    nyquist = 0.5 / float(np.max(np.asarray(dt)))
    if f.size and np.max(f) > nyquist * (1 + 1e-6):
        raise ValueError(f"{who} must be at most the Nyquist frequency {nyquist:g} Hz of the "
                         f"sample time {float(np.max(np.asarray(dt))):g} s, got {float(np.max(f))!r}")


def transfer(model: LinearModel, freqs, output: str, input: str) -> jax.Array:
    """One transfer function ``output / input`` at ``freqs`` [Hz]: complex (..., n_f)."""
    return frequency_response(model, freqs, inputs=(input,), outputs=(output,))[..., 0, 0]


def _diagonal(model: LinearModel, freqs, out_group: str, in_group: str) -> jax.Array:
    """(..., n_f, n): the transfers out_group[k] / in_group[k] for the n entries k."""
    ins, outs = model.names(in_group), model.names(out_group, "output")
    h = frequency_response(model, freqs, inputs=ins, outputs=outs)
    return jnp.diagonal(h, axis1=-2, axis2=-1)


def reference_response(model: LinearModel, freqs, output_group: str = "error") -> jax.Array:
    """Response of the outputs of ``output_group`` to a sinusoidal reference of each function
    coordinate: complex (..., n_f, n outputs, n coordinates).

    The reference enters through its position, velocity and acceleration channels at once,
    ``H_ref = H_ref + s H_ref_vel + s^2 H_ref_acc`` with ``s = j 2 pi f``. This is exact (not
    an approximation of the sampled system) for references whose velocity and acceleration
    channels are the sampled analytic derivatives, as in `fsmc.paper_scenario`: sampled,
    ``r_k = R z^k`` has the derivatives ``s R z^k`` and ``s^2 R z^k`` exactly.
    """
    coords = model.coordinates
    outs = model.names(output_group, "output")
    f = jnp.atleast_1d(jnp.asarray(freqs, dtype=model.A.dtype))
    s = (1j * 2.0 * jnp.pi * f)[:, None, None]
    h = [frequency_response(model, f, inputs=tuple(f"{g}[{c}]" for c in coords), outputs=outs)
         for g in ("ref", "ref_vel", "ref_acc")]
    return h[0] + s * h[1] + s * s * h[2]


def complementary_sensitivity(model: LinearModel, freqs) -> jax.Array:
    """``T_c = u[c] / d_in[c]`` per function coordinate, the loop broken at the command
    (`LinearModel.loop_input`; equal to ``u[c] / d_phi[c]`` on rigid axes without lag):
    complex (..., n_f, n)."""
    return _diagonal(model, freqs, "u", model.loop_input)


def sensitivity(model: LinearModel, freqs) -> jax.Array:
    """Input sensitivity ``S_c = 1 - T_c`` per function coordinate: complex (..., n_f, n)."""
    return 1.0 - complementary_sensitivity(model, freqs)


def loop_gain(model: LinearModel, freqs) -> jax.Array:
    """Loop-at-a-time loop gain ``L_c = T_c / (1 - T_c)``: complex (..., n_f, n)."""
    t = complementary_sensitivity(model, freqs)
    return t / (1.0 - t)


def disturbance_to_error(model: LinearModel, freqs, legs: bool = False) -> jax.Array:
    """Error per unit disturbance: ``error[c] / d_phi[c]`` [m/(m/s^2)] per coordinate, or
    with ``legs=True`` the full ``error / f_dis`` [m/N] (..., n_f, n coordinates, n axes)."""
    if legs:
        return frequency_response(model, freqs, inputs=model.names("f_dis"),
                                  outputs=model.names("error", "output"))
    return _diagonal(model, freqs, "error", "d_phi")


def noise_to_force(model: LinearModel, freqs) -> jax.Array:
    """Leg force per unit position noise on the same leg, ``force[i] / noise[i]`` [N/m]:
    complex (..., n_f, n). Zero for an ideal sensor."""
    return _diagonal(model, freqs, "force", "noise")


def estimate_response(model: LinearModel, freqs) -> jax.Array:
    """The DOB's estimate of a leg disturbance, ``d_hat[i] / f_dis[i]``: complex
    (..., n_f, n) (ideally ``g/(s + g)``; zero for "previous" and "none")."""
    return _diagonal(model, freqs, "d_hat", "f_dis")


# --- poles ----------------------------------------------------------------------------------


class Poles(NamedTuple):
    """Poles of a model, dominant first (sorted by decreasing |z|).

    ``z``: discrete eigenvalues of A (complex (..., s), s the number of states); ``s``:
    continuous equivalents
    ``log(z)/dt`` [1/s] where ``|z| >= z_tol``, ``-inf`` for the pure delays; ``delay``:
    bool, the eigenvalues at ``|z| < z_tol`` (a delay of the loop, or a state that
    duplicates another).
    """

    z: jax.Array
    s: jax.Array
    delay: jax.Array


@batched("z_tol")
def poles(model: LinearModel, z_tol: float = Z_TOL) -> Poles:
    """Discrete and continuous-equivalent poles (`Poles`). Differentiable where the
    eigenvalues are simple (the eigen-derivative of ``jnp.linalg.eig``)."""
    z = jnp.linalg.eigvals(model.A)
    mag = jnp.abs(z)
    order = jnp.lexsort((jnp.imag(z), -mag))
    z, mag = z[order], mag[order]
    delay = mag < z_tol
    safe = jnp.where(delay, jnp.ones_like(z), z)
    s = jnp.where(delay, -jnp.inf + 0j, jnp.log(safe) / model.dt)
    return Poles(z, s, delay)


@batched("temperature")
def spectral_abscissa(model: LinearModel, temperature: float = 0.0) -> jax.Array:
    """The largest real part of the continuous-equivalent poles, ``log(max |z|) / dt`` [1/s].

    ``temperature`` [1/s] > 0 gives the smooth upper bound ``tau log sum exp(Re s_i / tau)``
    (within ``tau log s`` of the maximum, s states), differentiable also where the dominant pole is
    repeated (identical coordinates); at 0 the exact maximum, differentiable where it is simple.
    """
    z = jnp.linalg.eigvals(model.A)
    # log |z|, safe (finite, with a finite gradient) at an eigenvalue exactly at 0
    r = 0.5 * jnp.log(jnp.real(z) ** 2 + jnp.imag(z) ** 2 + 1e-300) / model.dt
    if temperature and temperature > 0:
        return temperature * jax.nn.logsumexp(r / temperature)
    return jnp.max(r)


@batched("inputs", "outputs")
def white_noise_rms(model: LinearModel, inputs, std, outputs=None) -> jax.Array:
    """RMS of the outputs (default all) in steady state when each named input is white
    noise of standard deviation ``std`` (one per input, or one for all), independent from
    sample to sample and between inputs. Exact: the discrete Lyapunov equation
    ``P = A P A^T + B W B^T``, ``rms^2 = diag(C P C^T + D W D^T)`` (solved by Kronecker
    products; a stable A is needed)."""
    m = model.select(tuple(inputs), outputs)
    n = m.A.shape[-1]
    w = jnp.broadcast_to(jnp.asarray(std, m.A.dtype) ** 2, (len(m.inputs),))
    q = (m.B * w[None, :]) @ m.B.T
    kron = jnp.eye(n * n, dtype=m.A.dtype) - jnp.kron(m.A, m.A)
    p = jnp.linalg.solve(kron, q.reshape(-1)).reshape(n, n)
    var = jnp.diagonal(m.C @ p @ m.C.T) + jnp.sum((m.D ** 2) * w[None, :], axis=-1)
    return jnp.sqrt(jnp.maximum(var, 0.0))


def gain_db(h) -> jax.Array:
    """20 log10 |h| [dB]."""
    return 20.0 * jnp.log10(jnp.abs(h))


def phase_deg(h, axis: int = 0) -> np.ndarray:
    """Phase of ``h`` [deg], unwrapped along ``axis`` (the frequency axis)."""
    return np.degrees(np.unwrap(np.angle(np.asarray(h)), axis=axis))
