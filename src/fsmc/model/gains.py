"""Controller gains (arrays, one entry per function coordinate unless noted).

Every field is declared once, with its rule (`fsmc._pytree.RULES`), unit, whether the tuner
may move it and its paper default (`DEFAULTS`); validation, tuning and the command line read
them from here.
"""

from __future__ import annotations

import jax

import numpy as np

from fsmc._pytree import AXES, Record, coerce, record, spec


@record
class Gains(Record):
    """Tunable gains of the function-space SMC (each (n,), one per function coordinate).

    Example:
        >>> gains = fsmc.paper_gains().replace(C=40.0, g=[500.0, 200.0, 200.0])
        >>> gains2 = fsmc.Gains.create(2, C=50.0, D=[80.0, 60.0])    # a two-axis machine
    """

    C: jax.Array = spec(AXES, "pos", unit="1/s", tunable=True,
                        doc="manifold position weight (eq. 3; with Q = 1); pole at -C/Q")
    Q: jax.Array = spec(AXES, "pos", unit="1", tunable=True, doc="manifold velocity weight (eq. 3)")
    D: jax.Array = spec(AXES, "nonneg", unit="1/s", tunable=True,
                        doc="linear reaching gain (eq. 7); pole at -D")
    rho: jax.Array = spec(AXES, "nonneg", unit="(m/s)^(1-alpha)/s", tunable=True,
                          doc="power reaching gain")
    alpha: jax.Array = spec(AXES, "unit", unit="1", tunable=True,
                            doc="power reaching exponent, alpha = 2 delta - 1 in [0, 1)")
    g: jax.Array = spec(AXES, "pos", unit="rad/s", tunable=True,
                        doc="DOB cutoff, per function coordinate (dob_function) or per axis (dob_robot)")
    g_v: jax.Array = spec(AXES, "pos", unit="rad/s", tunable=True,
                          doc="velocity filter cutoff, per axis")
    Gamma: jax.Array = spec(AXES, "nonneg", unit="m/(N s)", tunable=True,
                            doc="compliance (eq. 13); virtual spring C/Gamma")
    K_f: jax.Array = spec(AXES, "nonneg", unit="m/(N s^2)", tunable=True,
                          doc="force-loop integral gain (eq. 13's theta)")

    @classmethod
    def create(cls, n: int, **overrides) -> "Gains":
        """The default gains (`DEFAULTS`) for n function coordinates; keyword overrides are
        numbers or (n,) arrays.

        Example:
            >>> fsmc.Gains.create(1, C=40.0).C
            Array([40.], dtype=float32)
        """
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"Gains.create n must be an int >= 1 (the number of coordinates), got {n!r}")
        unknown = sorted(set(overrides) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"Gains has no field {unknown[0]!r}; fields are {sorted(DEFAULTS)}")
        fields = {k: coerce(v, AXES, f"Gains.{k}", int(n)) for k, v in dict(DEFAULTS, **overrides).items()}
        for k, v in fields.items():
            if tuple(v.shape) != (n,):
                raise ValueError(f"Gains.{k} has shape {tuple(v.shape)} but the machine has n = {n} "
                                 f"coordinates; give a number or ({n},) values")
        return cls(**fields)


# The paper's gains C = 30, D = 50, g = 500 rad/s; the rest are choices (docs/model.md).
DEFAULTS = dict(C=30.0, Q=1.0, D=50.0, rho=50.0, alpha=0.5, g=500.0, g_v=1000.0, Gamma=0.0, K_f=0.0)
FIELDS = tuple(Gains.specs())


def label(name: str) -> str:
    """A gain field with its unit, for axes and tables: ``"C [1/s]"``."""
    unit = Gains.specs()[name].unit
    return name if unit in ("", "1") else f"{name} [{unit}]"
TUNABLE = tuple(n for n, s in Gains.specs().items() if s.tunable)


def paper_gains(**overrides) -> Gains:
    """The paper's gains C = 30, D = 50, g = 500 rad/s, with Q = 1, g_v = 1000 rad/s,
    rho = 50, alpha = 0.5, Gamma = K_f = 0, for its three coordinates (eq. 26); keyword
    overrides broadcast per coordinate. `Gains.create` gives the same for any n.

    Example:
        >>> fsmc.paper_gains(D=80.0).D
        Array([80., 80., 80.], dtype=float32)
    """
    return Gains.create(3, **overrides)
