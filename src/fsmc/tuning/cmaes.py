"""CMA-ES (mu/mu_w, lambda) in JAX, ask/tell over a whole generation.

`ask` returns the generation's lambda points (one batched rollout evaluates them all);
`tell` takes their losses. The state is a pytree of arrays and both functions are jitted,
so the optimiser costs microseconds next to the rollouts. The search space is the unit
cube [0, 1]^d, handled by repair and penalty (Hansen 2016, appendix B): a sample outside is
evaluated at its projection into the cube (`repair`) and told with its own coordinates and
the loss plus ``BOUND_PENALTY`` times its squared distance to the cube. So the mean can settle
on a face of the cube where the optimum lies there (high gains often are best up to the
box's 10x limit); reflecting samples back into the cube, the earlier scheme, kept the mean
about a step size inside.

Standard parameters and update (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016):
weighted recombination of the best mu = lambda/2, cumulative step-size adaptation, rank-one
and rank-mu covariance updates. A restart (in `fsmc.tune`) is a fresh `init` with a new mean
and a doubled population (IPOP).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def population_size(d: int) -> int:
    """CMA-ES's default population ``4 + 3 ln d``, rounded up to a multiple of 4 (whole batches
    of four on every device count this package shards over)."""
    return int(4 * math.ceil((4 + 3 * math.log(max(d, 1))) / 4))


class CMAState(NamedTuple):
    mean: jax.Array  # (d,)
    sigma: jax.Array  # ()
    C: jax.Array  # (d, d)
    pc: jax.Array  # (d,)
    ps: jax.Array  # (d,)
    gen: jax.Array  # () int
    key: jax.Array


class CMAParams(NamedTuple):
    lam: int
    mu: int
    weights: tuple
    mueff: float
    cc: float
    cs: float
    c1: float
    cmu: float
    damps: float
    chiN: float


def params(d: int, lam: int) -> CMAParams:
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w = w / w.sum()
    mueff = 1.0 / np.sum(w ** 2)
    cc = (4 + mueff / d) / (d + 4 + 2 * mueff / d)
    cs = (mueff + 2) / (d + mueff + 5)
    c1 = 2 / ((d + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((d + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (d + 1)) - 1) + cs
    chiN = math.sqrt(d) * (1 - 1 / (4 * d) + 1 / (21 * d * d))
    return CMAParams(lam, mu, tuple(float(v) for v in w), float(mueff), float(cc), float(cs),
                     float(c1), float(cmu), float(damps), float(chiN))


def init(mean, sigma, key, cov=None) -> CMAState:
    mean = jnp.asarray(mean, jnp.float32)
    d = mean.shape[0]
    C = jnp.eye(d, dtype=jnp.float32) if cov is None else jnp.asarray(cov, jnp.float32)
    z = jnp.zeros(d, jnp.float32)
    return CMAState(mean, jnp.float32(sigma), C, z, z, jnp.int32(0), key)


BOUND_PENALTY = 10.0  # loss units (log of the objective) per squared unit-box distance


def repair(x) -> tuple[np.ndarray, np.ndarray]:
    """Points ``x`` (lam, d) projected into [0, 1]^d, and the penalty (lam,) to add to their
    losses when they are told (module docstring)."""
    x = np.asarray(x, dtype=float)
    xc = np.clip(x, 0.0, 1.0)
    return xc, BOUND_PENALTY * np.sum((x - xc) ** 2, axis=-1)


def answer(state: CMAState) -> np.ndarray:
    """The distribution mean projected into the cube: the point a run reports."""
    return np.clip(np.asarray(state.mean, dtype=float), 0.0, 1.0)


def _sqrtm(C):
    evals, B = jnp.linalg.eigh(0.5 * (C + C.T))
    D = jnp.sqrt(jnp.maximum(evals, 1e-20))
    return B, D


def ask(state: CMAState, p: CMAParams):
    """(new state with advanced key, points (lam, d), not yet repaired into the box)."""
    key, sub = jax.random.split(state.key)
    d = state.mean.shape[0]
    z = jax.random.normal(sub, (p.lam, d), jnp.float32)
    B, D = _sqrtm(state.C)
    x = state.mean[None, :] + state.sigma * (z * D[None, :]) @ B.T
    return state._replace(key=key), x


def tell(state: CMAState, p: CMAParams, x, losses) -> CMAState:
    """Update with the evaluated points x (lam, d) and their losses (lam,) (inf allowed)."""
    d = state.mean.shape[0]
    losses = jnp.asarray(losses, jnp.float32)
    losses = jnp.where(jnp.isfinite(losses), losses, jnp.finfo(jnp.float32).max)
    order = jnp.argsort(losses)
    xs = jnp.asarray(x, jnp.float32)[order[: p.mu]]
    w = jnp.asarray(p.weights, jnp.float32)
    old = state.mean
    mean = w @ xs
    y = (xs - old[None, :]) / state.sigma  # (mu, d)
    yw = (mean - old) / state.sigma
    B, D = _sqrtm(state.C)
    invsqrtC = (B / D[None, :]) @ B.T
    ps = (1 - p.cs) * state.ps + math.sqrt(p.cs * (2 - p.cs) * p.mueff) * (invsqrtC @ yw)
    gen = state.gen + 1
    norm_ps = jnp.linalg.norm(ps)
    hsig = (norm_ps / jnp.sqrt(1 - (1 - p.cs) ** (2 * gen)) / p.chiN) < (1.4 + 2 / (d + 1))
    hsig = hsig.astype(jnp.float32)
    pc = (1 - p.cc) * state.pc + hsig * math.sqrt(p.cc * (2 - p.cc) * p.mueff) * yw
    rank_mu = (y * w[:, None]).T @ y
    C = ((1 - p.c1 - p.cmu) * state.C
         + p.c1 * (jnp.outer(pc, pc) + (1 - hsig) * p.cc * (2 - p.cc) * state.C)
         + p.cmu * rank_mu)
    sigma = state.sigma * jnp.exp((p.cs / p.damps) * (norm_ps / p.chiN - 1))
    sigma = jnp.clip(sigma, 1e-6, 1.0).astype(jnp.float32)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return CMAState(f32(mean), sigma, f32(0.5 * (C + C.T)), f32(pc), f32(ps), gen, state.key)


ask_jit = jax.jit(ask, static_argnums=1)
tell_jit = jax.jit(tell, static_argnums=1)


def axis_ratio(state: CMAState) -> float:
    ev = np.linalg.eigvalsh(np.asarray(state.C))
    return float(np.sqrt(max(ev.max(), 1e-30) / max(ev.min(), 1e-30)))


def coordinate_sd(state: CMAState) -> np.ndarray:
    """Marginal standard deviations sigma*sqrt(diag C) in u units."""
    return float(state.sigma) * np.sqrt(np.maximum(np.diag(np.asarray(state.C)), 0.0))
