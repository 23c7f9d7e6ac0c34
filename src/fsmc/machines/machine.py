"""`Machine`: a named bundle of everything that describes one machine to fsmc."""

from __future__ import annotations

import dataclasses

import numpy as np

from fsmc.model.controller import Controller
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class Name:
    """An axis or coordinate name with its unit (``"m"``, ``"rad"``)."""

    name: str
    unit: str = "m"

    @property
    def label(self) -> str:
        """``"z [m]"``."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name

    @property
    def force_unit(self) -> str:
        """The unit of the generalised force along it: N for metres, N m for radians."""
        return {"m": "N", "rad": "N m"}.get(self.unit, f"N ({self.unit})")


def names_of(names, n: int, default: str, what: str, unit: str = "m") -> tuple[Name, ...]:
    """``names`` (strings or `Name`) as n `Name`s; default ``"{default} 1" .. "{default} n"``."""
    if names is None:
        return tuple(Name(f"{default}{i + 1}", unit) for i in range(n))
    out = tuple(x if isinstance(x, Name) else Name(str(x), unit) for x in names)
    if len(out) != n:
        raise ValueError(f"Machine {what} has {len(out)} names but the machine has n = {n} axes")
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Machine:
    """A machine of n single-DOF axes controlled in n function coordinates.

    Fields: ``name``; ``plant`` (`fsmc.Plant`, n axes); ``function_map`` (the role map,
    `fsmc.FunctionMap`); ``gains`` (default `fsmc.Gains`); ``scenario`` (a default
    `fsmc.Scenario`); ``axes`` and ``coordinates`` (n `Name`s each, with units); ``source``
    (where the numbers come from); ``roles``, ``operator``, ``environment``: the roles of the
    coordinates (`fsmc.Controller.roles`) and the default operator and environment of a machine
    that interacts (the bilateral pair), else None; ``scenario_of``: a function
    ``(horizon=, dt=, n_sub=) -> Scenario`` that builds the default scenario at another horizon
    and sample time (what a study's ``[scenario] horizon`` or ``fsmc tune --horizon`` changes),
    or None.

    Example:
        >>> m = fsmc.machines.get("single_axis")
        >>> m.n, m.axes[0].label
        (1, 'x [m]')
    """

    name: str
    plant: Plant
    function_map: FunctionMap
    gains: Gains
    scenario: Scenario
    axes: tuple[Name, ...]
    coordinates: tuple[Name, ...]
    source: str = ""
    roles: tuple[str, ...] | None = None  # the coordinates' roles (None: all "motion")
    operator: object = None  # a default `fsmc.Operator` (the hand on the master), or None
    environment: object = None  # a default `fsmc.Environment`, or None
    # builds `scenario` at another horizon, dt and n_sub: ``scenario_of(horizon=, dt=, n_sub=)``
    # (a study that changes only those keeps the machine's scenario); None: not offered
    scenario_of: object = None

    def __post_init__(self):
        n = self.plant.n
        self.function_map.check_size(n, f"machine {self.name!r}'s plant")
        for what, rec in (("gains", self.gains), ("scenario", self.scenario)):
            if rec.n != n:
                raise ValueError(f"machine {self.name!r}: its {what} have n = {rec.n} but its plant "
                                 f"has n = {n} axes")
        object.__setattr__(self, "axes", names_of(self.axes, n, "axis ", "axes"))
        object.__setattr__(self, "coordinates",
                           names_of(self.coordinates, n, "phi", "coordinates"))

    @property
    def n(self) -> int:
        """The number of axes (and of function coordinates)."""
        return self.plant.n

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.coordinates)

    def controller(self, **options) -> Controller:
        """A `fsmc.Controller` with this machine's role map, its roles and ``options``."""
        if self.roles is not None:
            options.setdefault("roles", self.roles)
        options.setdefault("function_map", self.function_map)  # another map may be given
        return Controller(**options)

    def replace(self, **fields) -> "Machine":
        return dataclasses.replace(self, **fields)

    def references_from_function(self, phi) -> np.ndarray:
        """Axis references (..., n) that put the function coordinates at ``phi`` (..., n)
        (linear maps: ``inv(J) @ phi``)."""
        if not self.function_map.is_linear:
            raise ValueError("references_from_function needs a linear function map")
        inv = np.linalg.inv(np.asarray(self.function_map.matrix))
        return np.asarray(phi, dtype=float) @ inv.T


def function_sine(function_map: FunctionMap, amplitude, *, horizon: float, dt: float = 1e-4,
                  frequency: float = 1.0, dis_std: float = 0.0, dis_hold_time: float = 1e-3,
                  n_sub: int = 1) -> Scenario:
    """Each function coordinate c follows ``amplitude[c] * sin(frequency t)`` (axis references
    ``inv(J) phi_ref``), against held white noise of std ``dis_std`` [N] on every axis."""
    from fsmc.model.scenario import sine_scenario

    amp = np.asarray(amplitude, dtype=float)
    n = amp.shape[0]
    unit = sine_scenario(n, horizon, dt=dt, amplitude=1.0, frequency=frequency, dis_std=dis_std,
                         dis_hold_time=dis_hold_time, n_sub=n_sub)
    inv = np.linalg.inv(np.asarray(function_map.matrix))
    axis_amp = inv @ amp  # the axes' amplitudes of a common-phase sine
    sig = {k: np.asarray(getattr(unit, k)) * axis_amp for k in ("q_ref", "qd_ref", "qdd_ref")}
    return unit.replace(**sig, q0=sig["q_ref"][0], qd0=sig["qd_ref"][0])
