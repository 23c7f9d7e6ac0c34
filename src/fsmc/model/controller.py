"""Static controller configuration: which estimator, reaching law, saturation, sensors."""

from __future__ import annotations

import dataclasses
import math
import numbers

from fsmc.model import estimators, smc
from fsmc.model.function_map import PAPER_MAP, FunctionMap

ESTIMATORS = tuple(estimators.ESTIMATORS)
REACHING = tuple(smc.REACHING)
SATURATION = tuple(smc.SATURATION)
FORCE_SENSORS = ("ideal", "observer")
DOB_DISCRETISATIONS = estimators.DISCRETISATIONS
SENSOR_LOCATIONS = ("motor", "load")
MAX_DELAY = 64  # samples; a longer computation delay is refused (the FIFO is unrolled)
ROLES = ("motion", "force")  # what a function coordinate controls (section "Roles" of the docs)


def _choice(name: str, value, allowed) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"Controller.{name} must be one of {allowed}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Controller:
    """The static choices of the function-space SMC (hashable; a jit static argument).

    estimator: how the equivalent control is estimated (docs/model.md, "Controller"):
        "previous" (paper eq. 8), "dob_function", "dob_robot", or "none".
    reaching: "linear" ``D*sigma`` (eq. 7) or "power" (smoothed finite-time law).
    saturation: "smooth" (tanh) or "hard" (clip) actuator limit.
    ideal_sensor: use the true q, qd instead of the quantised, filtered measurement.
    smoothing: eps of the smoothed power law [same unit as sigma].
    function_map: the role map (default: paper eq. 26).
    force_sensor: "ideal" (true contact force) or "observer" (reaction-force observer on the
        DOB estimate; needs a DOB estimator).
    contact_threshold: [N] the summed measured leg force above which the platform counts as
        in contact (the force loop's theta runs only then).
    dob_discretisation: "exact" (velocity gain (1 - exp(-g dt))/dt: the observer adds one
        pole at exactly -g and leaves the others where they are; the default) or "sampled"
        (the continuous observer's gain g with its filter discretised exactly; it lowers the
        loop gain by (1 - exp(-g dt))/(g dt) and moves the poles).
    delay: a computation delay of d >= 0 whole samples: the force computed at sample k is
        applied from sample k + d on (zeros before); the estimators use the command in force.
    sensor_location: on a two-inertia axis, where the position sensor sits: "motor" (the
        default; collocated) or "load" (non-collocated). A rigid axis has one position.

    Example:
        >>> ctrl = fsmc.Controller(estimator="dob_robot", saturation="hard")
    """

    estimator: str = "dob_function"
    reaching: str = "linear"
    saturation: str = "smooth"
    ideal_sensor: bool = False
    smoothing: float = 1e-8
    function_map: FunctionMap = PAPER_MAP
    force_sensor: str = "ideal"
    contact_threshold: float = 0.05
    dob_discretisation: str = "exact"
    delay: int = 0
    sensor_location: str = "motor"
    roles: tuple[str, ...] | None = None

    def __post_init__(self):
        _choice("estimator", self.estimator, ESTIMATORS)
        _choice("dob_discretisation", self.dob_discretisation, DOB_DISCRETISATIONS)
        _choice("reaching", self.reaching, REACHING)
        _choice("saturation", self.saturation, SATURATION)
        _choice("force_sensor", self.force_sensor, FORCE_SENSORS)
        _choice("sensor_location", self.sensor_location, SENSOR_LOCATIONS)
        if (isinstance(self.delay, bool) or not isinstance(self.delay, numbers.Integral)
                or not 0 <= self.delay <= MAX_DELAY):
            raise ValueError(f"Controller.delay must be a whole number of samples in "
                             f"[0, {MAX_DELAY}], got {self.delay!r}")
        object.__setattr__(self, "delay", int(self.delay))  # a NumPy integer too, kept as int
        if self.roles is not None:
            if isinstance(self.roles, str) or not isinstance(self.roles, (tuple, list)):
                raise ValueError(f"Controller.roles must be a tuple of {ROLES} per function "
                                 f"coordinate or None, got {self.roles!r}")
            for c, r in enumerate(self.roles):
                if not isinstance(r, str) or r not in ROLES:
                    raise ValueError(f"Controller.roles[{c}] (coordinate {c + 1}) must be one of "
                                     f"{ROLES}, got {r!r}")
            object.__setattr__(self, "roles", tuple(self.roles))  # its size is checked
            # against the machine's n where the controller meets a plant
        if not isinstance(self.ideal_sensor, bool):
            raise ValueError(f"Controller.ideal_sensor must be a bool, got {self.ideal_sensor!r}")
        for name in ("smoothing", "contact_threshold"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"Controller.{name} must be a finite number, got {v!r}")
        if not self.smoothing > 0:
            raise ValueError(f"Controller.smoothing must be positive, got {self.smoothing!r}")
        if self.contact_threshold < 0:
            raise ValueError(
                f"Controller.contact_threshold must be >= 0, got {self.contact_threshold!r}"
            )
        if not isinstance(self.function_map, FunctionMap):
            raise ValueError(
                "Controller.function_map must be a fsmc.FunctionMap, got "
                f"{type(self.function_map).__name__}"
            )
        if self.force_sensor == "observer" and not estimators.ESTIMATORS[self.estimator].is_observer:
            raise ValueError(
                "Controller.force_sensor='observer' builds on the DOB estimate and needs "
                f"estimator 'dob_function' or 'dob_robot', got estimator={self.estimator!r}"
            )

    def roles_for(self, n: int) -> tuple[str, ...]:
        """The role of each of n coordinates (all ``"motion"`` when ``roles`` is None); a
        ``roles`` of another length is refused naming both sizes."""
        if self.roles is None:
            return ("motion",) * n
        if len(self.roles) != n:
            raise ValueError(f"Controller.roles has {len(self.roles)} entries but the machine has "
                             f"n = {n} function coordinates")
        return self.roles

    @property
    def has_force_role(self) -> bool:
        return self.roles is not None and "force" in self.roles

    def replace(self, **fields) -> "Controller":
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ValueError(f"Controller has no field {unknown[0]!r}; fields are {sorted(names)}")
        return dataclasses.replace(self, **fields)
