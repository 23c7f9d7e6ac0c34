"""Function space: the role map Phi(q) from axis coordinates to controlled functions.

A machine of n single-DOF axes is controlled in n function coordinates ``phi = Phi(q)``
(paper section 3). The paper's three-legged platform uses the linear map of eq. 26,
``phi = Tm @ q`` with

    Tm = [[1, 1, 1],     translation along z      (eq. 21)
          [1,-1, 0],     rotation about AM3       (eq. 23)
          [1, 0,-1]]     rotation about BM2       (eq. 25)

The virtual plants are ``phidd = J (F / mass) + Jdot qd - d``. The control is unique only if
``rank(Q_Phi @ J) = n`` (paper section 3); with diagonal positive Q that is ``rank(J) = n``,
checked here: a rank-deficient map raises `ValueError` naming its rank.

Every method takes axis quantities either as arrays whose last axis holds the n axes
(``(..., n)``, returning the same) or as *lanes*, tuples of n arrays of any common batch
shape (returning a lane tuple): the closed loop works on lanes, one array per axis or
coordinate. A constant map is applied as sums of the entries scaled by Python floats.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model.lanes import join, split

EQ26 = ((1.0, 1.0, 1.0), (1.0, -1.0, 0.0), (1.0, 0.0, -1.0))


def _real_matrix(matrix) -> np.ndarray:
    """``matrix`` as a float array; complex entries are refused by name (cast to float, a
    complex matrix would silently drop its imaginary part)."""
    try:
        raw = np.asarray(matrix)
        m = None if np.iscomplexobj(raw) else raw.astype(float)
    except (TypeError, ValueError):
        raise ValueError(f"FunctionMap matrix must be an (n, n) array of numbers, got {matrix!r}") from None
    if m is None:
        raise ValueError(f"FunctionMap matrix must be real, got complex entries {matrix!r}")
    if raw.dtype == bool:
        raise ValueError(f"FunctionMap matrix must hold numbers, not booleans, got {matrix!r}")
    return m


def _square(m: np.ndarray) -> np.ndarray:
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 1:
        raise ValueError(f"FunctionMap matrix must be square, (n, n) with n >= 1, got shape {m.shape}")
    return m


def _check_rank(matrix: np.ndarray, what: str) -> None:
    n = matrix.shape[0]
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{what} must be finite, got {matrix.tolist()}")
    rank = int(np.linalg.matrix_rank(matrix))
    if rank != n:
        raise ValueError(
            f"{what} has rank {rank}, but rank {n} is needed for a unique control "
            f"(paper sec. 3: rank(Q_Phi J) = n); got {matrix.tolist()}"
        )


DENSE_DOT = 10  # a dense map of this many coordinates or more is applied as one dot (measured:
# at n = 12 a dot is 1.4x faster than the elementwise sums, at n = 8 the sums are 1.3x faster)


def matvec_rows(matrix: tuple[tuple[float, ...], ...], entries) -> tuple:
    """The rows of ``matrix @ v`` for a constant matrix, from the entries ``v[j]`` (arrays of
    any shape): sums of entries scaled by Python floats, unit coefficients as plain additions.

    The same products and sums as a dot, but elementwise: a (B, 3) x (3, 3) dot is a small
    matmul that XLA:CPU runs several times slower than the fused elementwise form. A dense map
    of `DENSE_DOT` or more coordinates (n^2 terms) is applied as one dot instead.
    """
    if len(matrix) >= DENSE_DOT and all(c != 0.0 for row in matrix for c in row):
        x = jnp.stack(jnp.broadcast_arrays(*entries), axis=-1)
        y = x @ jnp.asarray(matrix, dtype=x.dtype).T
        return tuple(y[..., i] for i in range(len(matrix)))
    rows = []
    for row in matrix:
        acc = None
        for c, x in ((c, entries[j]) for j, c in enumerate(row) if c != 0.0):
            if acc is None:
                acc = x if c == 1.0 else (-x if c == -1.0 else c * x)
            elif c == 1.0:
                acc = acc + x
            elif c == -1.0:
                acc = acc - x
            else:
                acc = acc + c * x
        rows.append(acc)
    return tuple(rows)


def solve_rows(a, b) -> tuple:
    """``x`` with ``A x = b`` for lanes: ``a`` the rows of A (n tuples of n arrays), ``b`` n
    arrays, all of one batch shape; Gaussian elimination with partial pivoting, unrolled
    elementwise over the batch.

    The nonlinear map's control is ``J(q)^-1 u`` at every sample for every configuration: a
    batch of small solves. `jnp.linalg.solve` runs them as LAPACK calls over the batch, which
    XLA:CPU cannot fuse with the loop around them; the unrolled form is n^3 / 3 fused
    multiply-adds per configuration, the same arithmetic as LAPACK's (row swaps by `where`).
    """
    n = len(b)
    a = [list(r) for r in a]
    b = list(b)
    for k in range(n):
        for i in range(k + 1, n):  # the largest |a[i][k]| (i >= k) to row k
            swap = jnp.abs(a[i][k]) > jnp.abs(a[k][k])
            a[k], a[i] = ([jnp.where(swap, x, y) for x, y in zip(a[i], a[k])],
                          [jnp.where(swap, y, x) for x, y in zip(a[i], a[k])])
            b[k], b[i] = jnp.where(swap, b[i], b[k]), jnp.where(swap, b[k], b[i])
        for i in range(k + 1, n):
            f = a[i][k] / a[k][k]
            for j in range(k + 1, n):
                a[i][j] = a[i][j] - f * a[k][j]
            b[i] = b[i] - f * b[k]
    x = [None] * n
    for i in reversed(range(n)):
        acc = b[i]
        for j in range(i + 1, n):
            acc = acc - a[i][j] * x[j]
        x[i] = acc / a[i][i]
    return tuple(x)


def _flat(method):
    """Run a nonlinear map's lane method on one flat batch axis: every lane (all of one batch
    shape after broadcasting) reshaped to (size,), the results reshaped back.

    The loop's lanes carry the batch's shape, (B, K) in a sweep. Stacked into (B, K, n)
    arrays for the user's ``phi`` (written for (n,) vectors) and its derivatives, a batch with
    a trailing axis of 1 or 2 ran the map up to seven times slower than the same batch as one
    axis (XLA:CPU on (4096, 1) against (4096,): the solve of `to_robot` 226 ms against 34 ms
    for 2000 steps)."""

    @functools.wraps(method)
    def wrapper(self, *lanes):
        if self.is_linear:
            return method(self, *lanes)
        shape = jnp.broadcast_shapes(*(jnp.shape(v) for ls in lanes for v in ls))
        flat = [tuple(jnp.broadcast_to(v, shape).reshape(-1) for v in ls) for ls in lanes]
        return tuple(v.reshape(shape) for v in method(self, *flat))

    return wrapper


def _both(method):
    """Let a lane-based method also take and return (..., n) arrays."""

    @functools.wraps(method)
    def wrapper(self, *args):
        if all(isinstance(a, tuple) for a in args):
            return method(self, *args)
        return join(method(self, *(split(jnp.asarray(a)) for a in args)))

    return wrapper


@dataclasses.dataclass(frozen=True)
class FunctionMap:
    """A role map Phi: R^n -> R^n (static, hashable; lives in `Controller.function_map`).

    Build one with `FunctionMap.linear(matrix)` for any full-rank (n, n) matrix (default:
    eq. 26, n = 3) or `FunctionMap.nonlinear(phi)` for a smooth ``phi(q)`` ((n,) -> (n,))
    whose Jacobian comes from `jax.jacfwd`.

    Example:
        >>> fm = fsmc.FunctionMap.linear([[1, 1, 1], [1, -1, 0], [0, 1, -1]])
    """

    matrix: tuple[tuple[float, ...], ...] | None = EQ26
    phi_fn: Callable[[jax.Array], jax.Array] | None = None

    def __post_init__(self):
        if (self.matrix is None) == (self.phi_fn is None):
            raise ValueError("FunctionMap needs exactly one of matrix or phi_fn")
        if self.matrix is not None:
            m = _square(_real_matrix(self.matrix))
            _check_rank(m, "FunctionMap matrix")
            object.__setattr__(self, "matrix", tuple(tuple(float(x) for x in r) for r in m))
        elif not callable(self.phi_fn):
            raise ValueError(f"FunctionMap phi_fn must be callable, got {type(self.phi_fn).__name__}")

    @classmethod
    def linear(cls, matrix=EQ26) -> "FunctionMap":
        """A constant map ``phi = matrix @ q`` for any (n, n) matrix; rejects a rank-deficient
        one, naming its rank."""
        m = _square(_real_matrix(matrix))
        return cls(matrix=tuple(tuple(r) for r in m))

    @classmethod
    def identity(cls, n: int) -> "FunctionMap":
        """``phi = q``: every axis controlled on its own (n axes)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"FunctionMap.identity n must be an int >= 1, got {n!r}")
        return cls.linear(np.eye(int(n)))

    @classmethod
    def nonlinear(cls, phi: Callable[[jax.Array], jax.Array]) -> "FunctionMap":
        """A smooth map ``phi(q)`` (n,) -> (n,); rank is checked at the scenario's q0."""
        return cls(matrix=None, phi_fn=phi)

    @property
    def is_linear(self) -> bool:
        return self.matrix is not None

    @property
    def n(self) -> int | None:
        """The number of coordinates of a linear map (None for a nonlinear one: its size is
        that of the q it is evaluated at)."""
        return None if self.matrix is None else len(self.matrix)

    def check_size(self, n: int, where: str = "the plant") -> None:
        """`ValueError` naming both sizes if this map does not act on ``n`` axes."""
        if self.matrix is not None and len(self.matrix) != n:
            m = len(self.matrix)
            hint = (" (the default map is the paper's eq. 26 for three legs: give "
                    "Controller(function_map=fsmc.FunctionMap.linear(J)) with an (n, n) J)"
                    if self.matrix == EQ26 else "")
            raise ValueError(f"the function map is ({m}, {m}) but {where} has n = {n} axes{hint}")
        if self.matrix is None:  # a nonlinear map: the shape phi gives an (n,) q, traced only
            try:
                out = jax.eval_shape(self.phi_fn, jax.ShapeDtypeStruct((n,), jnp.result_type(float)))
            except Exception as e:  # noqa: BLE001 - the user's function failed on an (n,) q
                raise ValueError(f"the nonlinear function map fails on a q of {where}'s n = {n} "
                                 f"axes: {type(e).__name__}: {e}") from None
            shape = getattr(out, "shape", None)
            if shape != (n,):
                raise ValueError(f"the nonlinear function map gives phi of shape {shape} for a q "
                                 f"of shape ({n},), but {where} has n = {n} axes: phi must map "
                                 f"(n,) to (n,)")
            dtype = getattr(out, "dtype", None)
            if dtype is None or not jnp.issubdtype(dtype, jnp.floating):
                raise ValueError(f"the nonlinear function map gives phi of dtype {dtype} for a real "
                                 f"q of dtype {jnp.result_type(float)}: phi must return real "
                                 "floating-point values")

    @functools.cached_property
    def inverse_matrix(self) -> tuple[tuple[float, ...], ...]:
        """inv(matrix) as nested Python floats (linear maps)."""
        return tuple(tuple(float(x) for x in r) for r in np.linalg.inv(np.asarray(self.matrix)))

    # --- the nonlinear map on stacked (..., 3) arrays -------------------------------------

    def _vec(self, fn, signature):
        return jnp.vectorize(fn, signature=signature)

    def _jvp(self, q, v):
        return jax.jvp(self.phi_fn, (q,), (v,))[1]

    # --- lane-based core (arrays (..., n) accepted too) ---------------------------------

    @_both
    @_flat
    def phi(self, q):
        """Function coordinates of leg positions q."""
        if self.is_linear:
            return matvec_rows(self.matrix, q)
        return split(self._vec(self.phi_fn, "(n)->(n)")(join(q)))

    def jacobian(self, q: jax.Array) -> jax.Array:
        """J = dPhi/dq (..., n, n) at q (..., n)."""
        q = jnp.asarray(q)
        if self.is_linear:
            n = len(self.matrix)
            return jnp.broadcast_to(jnp.asarray(self.matrix, dtype=q.dtype), q.shape[:-1] + (n, n))
        return self._vec(jax.jacfwd(self.phi_fn), "(n)->(n,n)")(q)

    @_both
    @_flat
    def velocity(self, q, qd):
        """phid = J(q) qd."""
        if self.is_linear:
            return matvec_rows(self.matrix, qd)
        return split(self._vec(self._jvp, "(n),(n)->(n)")(join(q), join(qd)))

    @_both
    def acceleration(self, q, qd, qdd):
        """phidd = J(q) qdd + Jdot(q, qd) qd."""
        if self.is_linear:
            return matvec_rows(self.matrix, qdd)
        jv = self.velocity(q, qdd)
        return tuple(a + b for a, b in zip(jv, self.curvature(q, qd)))

    @_both
    @_flat
    def curvature(self, q, qd):
        """The ``Jdot qd`` term (zeros for a linear map)."""
        if self.is_linear:
            return tuple(jnp.zeros_like(v) for v in qd)

        def curv(x, v):
            return jax.jvp(lambda y: self._jvp(y, v), (x,), (v,))[1]

        return split(self._vec(curv, "(n),(n)->(n)")(join(q), join(qd)))

    def to_function(self, q, v):
        """Map a leg-space increment v to function space: J(q) v."""
        return self.velocity(q, v)

    @_both
    @_flat
    def to_robot(self, q, u):
        """Solve J(q) x = u for x: function space back to leg space."""
        if self.is_linear:
            return matvec_rows(self.inverse_matrix, u)
        j = self.jacobian(join(q))
        n = len(u)
        return solve_rows(tuple(tuple(j[..., r, c] for c in range(n)) for r in range(n)), u)

    def check_precision(self) -> None:
        """`ValueError` if a linear map is too ill-conditioned for the run's precision
        (float32 unless jax_enable_x64): its rank is checked in float64 when it is made, but
        a matrix of condition number near 1 / eps rounds to a singular one in float32, and
        the run would look normal with the forces stuck at their limits."""
        if self.matrix is None:
            return
        dtype = jnp.result_type(float)
        cond = float(np.linalg.cond(np.asarray(self.matrix, dtype=float)))
        limit = 0.1 / float(jnp.finfo(dtype).eps)
        if not cond < limit:
            raise ValueError(f"the function map's condition number {cond:.3g} is too large for "
                             f"{jnp.dtype(dtype).name} (at most {limit:.3g}): the map is singular "
                             "at this precision; enable float64 (jax.config.update("
                             "\"jax_enable_x64\", True)) or give a better conditioned map")

    def check_rank_at(self, q) -> None:
        """Raise `ValueError` if J(q) is rank-deficient (used for nonlinear maps)."""
        if not self.is_linear:
            j = np.asarray(self.jacobian(jnp.asarray(q, dtype=float)))
            _check_rank(j, "FunctionMap Jacobian at q0")


PAPER_MAP = FunctionMap.linear(EQ26)
