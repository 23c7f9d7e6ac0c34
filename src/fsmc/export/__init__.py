"""From tuned gains to the machine: the controller as portable C, and its verification.

- `c_controller(machine_or_plant, gains, controller, dt, out_dir)` writes the controller the
  simulator runs as dependency-free C99 (``fsmc_controller.h``, ``fsmc_controller.c``), a
  replay program (``replay.c``) and a ``Makefile``, and ``export.json`` (what produced it);
- `verify(export, scenario)` compiles them with the system's C compiler, replays a simulated
  run's measurements through the compiled controller and compares its forces with the
  simulator's `Trajectory.force`, sample by sample.

A computation delay (`Controller(delay=d)`) and roles (a bilateral pair's force coordinate)
are written too: with a delay ``fsmc_step`` returns each command as it computes it and keeps
the d commands in flight for its estimator (``FSMC_DELAY``).

Example:
    >>> m = fsmc.machines.get("paper")
    >>> ex = fsmc.export.c_controller(m, m.gains, m.controller(), 1e-4, "controller")
    >>> report = fsmc.export.verify(ex, fsmc.paper_scenario(horizon=1.0))
    >>> report.max_rel_error            # about 2e-15: the simulator's forces in C
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from pathlib import Path

import numpy as np

from fsmc._version import __version__
from fsmc.export import c_code, harness
from fsmc.export.files import render
from fsmc.export.verification import Verification, verify
from fsmc.model.controller import Controller
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant

FILES = (c_code.HEADER, c_code.SOURCE, harness.REPLAY, harness.MAKEFILE, "export.json")
MANIFEST_FORMAT = "fsmc.Export/1"


@dataclasses.dataclass(frozen=True, eq=False)
class Export:
    """An exported controller: where its files are and what they were made from."""

    out_dir: Path
    files: tuple[str, ...]
    plant: Plant
    gains: Gains
    controller: Controller
    dt: float
    force_loop: bool
    float32: bool
    f_ref: np.ndarray
    source: str

    @property
    def n(self) -> int:
        return self.plant.n

    def texts(self) -> dict[str, str]:
        """What the export wrote (`fsmc.export.files.render` of its fields)."""
        return render(self.plant, self.gains, self.controller, self.dt,
                      force_loop=self.force_loop, f_ref=self.f_ref, float32=self.float32,
                      source=self.source)

    def code_size(self) -> dict[str, int]:
        """Bytes of the controller's header and source."""
        return {f: (self.out_dir / f).stat().st_size for f in (c_code.HEADER, c_code.SOURCE)}


def _unbatched(record, what: str, n: int, float32: bool = False) -> None:
    """One record of n axes whose every value keeps its rule (`fsmc._pytree.RULES`), also
    once rounded to float32 for a ``float`` export (1e39 is inf there, 1e-50 is 0)."""
    from fsmc._pytree import RULES

    for name, sp in type(record).specs().items():
        v = np.asarray(getattr(record, name))
        want = (n,) if sp.per_axis else ()
        if v.shape != want:
            raise ValueError(f"fsmc.export: {what}.{name} has shape {v.shape}; the exported "
                             f"controller takes one {what} of {n} axes (shape {want})")
        rule, says = RULES[sp.rule]
        if not np.all(np.isfinite(v)) or not np.all(np.asarray(rule(v))):
            raise ValueError(f"fsmc.export: {what}.{name} must be finite and {says}, got "
                             f"{v.tolist()}")
        if float32:
            with np.errstate(over="ignore", under="ignore"):
                r = np.asarray(v, np.float64).astype(np.float32)
            if not np.all(np.isfinite(r)) or not np.all(np.asarray(rule(r))):
                raise ValueError(
                    f"fsmc.export: {what}.{name} = {v.tolist()} is out of float's range: "
                    f"rounded to float32 it is {r.tolist()}, which must be finite and {says} "
                    "(export in double, or rescale)")


def _is_float32(record) -> bool:
    return any(np.asarray(getattr(record, f)).dtype == np.float32 for f in type(record).specs())


def _seconds(dt, float32: bool) -> float:
    """dt as a Python float; a float32 value in a double export is read as the shortest
    decimal that float32 rounds to it (a machine built at JAX's default precision holds
    1e-4 s as 9.9999997e-05)."""
    if isinstance(dt, (bool, np.bool_)) or isinstance(dt, str):
        raise ValueError(f"fsmc.export: dt must be a number of seconds, got {dt!r}")
    try:
        a = np.asarray(dt)
    except Exception:  # noqa: BLE001  (anything that is not array-like)
        raise ValueError(f"fsmc.export: dt must be a number of seconds, got {dt!r}") from None
    if a.ndim != 0 or a.dtype.kind not in "iuf":
        raise ValueError(f"fsmc.export: dt must be a real number of seconds, got {dt!r}")
    if a.dtype == np.float32 and not float32:
        value = float(np.format_float_positional(np.float32(a), unique=True, trim="-"))
    else:
        value = float(a)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"fsmc.export: dt must be a positive number of seconds, got {dt!r}")
    if float32:
        with np.errstate(over="ignore", under="ignore"):
            r = float(np.float32(value))
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"fsmc.export: dt = {value!r} s is out of float's range (float32 "
                             f"rounds it to {r!r}); export in double")
    return value


# The Controller fields the generated code implements; a field added to the controller later
# (and not taught to the generator) is refused by name unless it keeps its default.
EXPORTED_FIELDS = ("estimator", "reaching", "saturation", "ideal_sensor", "smoothing",
                   "function_map", "force_sensor", "contact_threshold", "dob_discretisation",
                   # where the sensor sits changes the plant, not the controller's code
                   "sensor_location",
                   # the computation delay: the commands in flight, the estimator's input
                   "delay",
                   # a coordinate's role: a force coordinate's sliding variable has no
                   # position term and its force loop runs at every sample
                   "roles")


def check_exportable(plant: Plant, gains: Gains, controller: Controller, dt,
                     float32: bool = False) -> float:
    """`ValueError` naming what cannot be exported; returns dt as a float."""
    if not isinstance(controller, Controller):
        raise ValueError(f"fsmc.export: controller must be a fsmc.Controller, got "
                         f"{type(controller).__name__}")
    for f in dataclasses.fields(controller):
        if f.name not in EXPORTED_FIELDS and getattr(controller, f.name) != f.default:
            raise ValueError(f"fsmc.export: Controller.{f.name}={getattr(controller, f.name)!r} "
                             "is not written as C yet; export a controller with its default")
    fm = controller.function_map
    if not fm.is_linear:
        name = getattr(fm.phi_fn, "__qualname__", None) or repr(fm.phi_fn)
        raise ValueError(
            f"fsmc.export: the function map is a nonlinear map given as a Python function "
            f"({name}); only a constant (linear) map, FunctionMap.linear(J), can be written "
            "as C")
    if controller.ideal_sensor:
        raise ValueError("fsmc.export: Controller(ideal_sensor=True) reads the true velocity, "
                         "which a real controller does not have; export ideal_sensor=False (the "
                         "controller then filters its velocity from the measured positions)")
    if not isinstance(plant, Plant):
        raise ValueError(f"fsmc.export: machine_or_plant must be a fsmc.Machine or fsmc.Plant, "
                         f"got {type(plant).__name__}")
    if not isinstance(gains, Gains):
        raise ValueError(f"fsmc.export: gains must be a fsmc.Gains, got {type(gains).__name__}")
    n = plant.n
    fm.check_size(n, "the plant")
    _unbatched(plant, "plant", n, float32)
    _unbatched(gains, "gains", n, float32)
    from fsmc.rollout.validate import check_roles

    check_roles(controller, gains, n)  # a force coordinate needs a force loop, named
    return _seconds(dt, float32)


def c_controller(machine_or_plant, gains: Gains | None = None, controller: Controller | None = None,
                 dt: float | None = None, out_dir="fsmc_controller", *, force_loop: bool = False,
                 f_ref=0.0, float32: bool = False, source: str = "") -> Export:
    """Write the controller the simulator runs as C99 into ``out_dir``.

    ``machine_or_plant``: a `fsmc.Machine` (its plant; its gains, controller and sample time
    where those are not given) or a `fsmc.Plant`. ``gains``: one set of n gains. The
    controller's function map must be linear (a Python function cannot be written as C), and
    its sensor the quantised, filtered one (``ideal_sensor=False``). ``force_loop``: include
    eq. 13's force loop, which the simulator runs when an environment is given (it is always
    on with ``force_sensor="observer"`` and with a coordinate in the ``"force"`` role, such as
    a bilateral pair's common mode); ``f_ref`` [N] its function-space force reference
    (a number or n values; the state's ``f_ref`` field). ``float32``: ``float`` arithmetic
    and constants for targets without double. ``source``: the study or result that produced
    the gains, named in the files.

    Writes `FILES` (atomically, nothing outside ``out_dir``) and returns an `Export`. A value
    that cannot be exported is a `ValueError` naming it, before anything is written.
    """
    from fsmc._files import OutputDir
    from fsmc.machines.machine import Machine

    if not isinstance(out_dir, (str, os.PathLike)) or not str(out_dir).strip():
        raise ValueError(f"fsmc.export: out_dir must be a folder path, got {out_dir!r} (an empty "
                         "path would write into the current folder)")
    if isinstance(machine_or_plant, Machine):
        m = machine_or_plant
        plant = m.plant
        gains = m.gains if gains is None else gains
        controller = m.controller() if controller is None else controller
        dt = np.asarray(m.scenario.dt) if dt is None else dt
        source = source or f"machine {m.name!r}"
    else:
        plant = machine_or_plant
        controller = Controller() if controller is None else controller
        if gains is None or dt is None:
            raise ValueError("fsmc.export.c_controller: give gains and dt with a plant (a "
                             "fsmc.Machine supplies its own)")
    for name, flag in (("force_loop", force_loop), ("float32", float32)):
        if not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"fsmc.export: {name} must be True or False, got {flag!r}")
    force_loop, float32 = bool(force_loop), bool(float32)
    dt = check_exportable(plant, gains, controller, dt, float32)
    if not float32 and (_is_float32(plant) or _is_float32(gains)):
        import warnings

        warnings.warn("fsmc.export: the plant or the gains hold float32 values (JAX's default "
                      "precision); the double code bakes them in as they are. Enable "
                      "jax.config.update('jax_enable_x64', True) before building them for "
                      "their float64 values", UserWarning, stacklevel=2)
    if not isinstance(source, str):
        raise ValueError(f"fsmc.export: source must be a string, got {type(source).__name__}")
    # the force loop is always on with the observer, and with a coordinate in the force role
    force_loop = force_loop or controller.force_sensor == "observer" or controller.has_force_role
    try:
        fr = np.asarray(f_ref, dtype=float)
    except (TypeError, ValueError):
        fr = np.asarray(np.nan)
    if fr.shape not in ((), (plant.n,)) or not np.all(np.isfinite(fr)):
        raise ValueError(f"fsmc.export: f_ref must be a finite number or {plant.n} numbers [N], "
                         f"got {f_ref!r}")
    fr = np.broadcast_to(fr, (plant.n,)).copy()
    texts = render(plant, gains, controller, dt, force_loop=force_loop, f_ref=fr,
                   float32=float32, source=source)
    from fsmc.tuning.result import gains_dict

    manifest = {
        "format": MANIFEST_FORMAT, "fsmc": __version__, "source": source,
        "n": plant.n, "dt": dt, "precision": "float" if float32 else "double",
        "force_loop": force_loop, "f_ref": fr.tolist(),
        "controller": {f.name: getattr(controller, f.name) for f in dataclasses.fields(controller)
                       if f.name != "function_map"},
        "function_map": [list(r) for r in controller.function_map.matrix],
        "gains": gains_dict(gains),
        "files": {name: hashlib.sha256(t.encode()).hexdigest() for name, t in texts.items()},
    }
    with OutputDir(out_dir, FILES) as out:
        for name, text in texts.items():
            out.write_text(name, text)
        out.write_json("export.json", manifest)
        path = out.path
    return Export(Path(path), FILES, plant, gains, controller, dt, force_loop, float32, fr, source)


__all__ = ["c_controller", "verify", "Export", "Verification", "FILES", "check_exportable"]
