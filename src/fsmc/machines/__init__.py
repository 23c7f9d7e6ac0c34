"""The catalogue of machines: each a plant, a role map, default gains, axis and coordinate
names with units and a default scenario, bundled as a `Machine`.

    >>> import fsmc
    >>> fsmc.machines.names()
    ('paper', 'single_axis', 'gantry', 'stewart', 'bilateral')
    >>> m = fsmc.machines.get("gantry")
    >>> traj = fsmc.simulate(m.plant, m.gains, m.scenario, controller=m.controller())

Each machine lives in a small module of this package that states where its numbers come from.
A machine of your own is a `Machine` built the same way (or a study's ``[plant]`` and
``[function_map]`` tables, `fsmc.studies.schema`).
"""

from __future__ import annotations

from fsmc.machines.machine import Machine, Name
from fsmc.machines import bilateral, gantry, paper, single_axis, stewart

_BUILDERS = {
    "paper": paper.machine,
    "single_axis": single_axis.machine,
    "gantry": gantry.machine,
    "stewart": stewart.machine,
    "bilateral": bilateral.machine,
}


def names() -> tuple[str, ...]:
    """The names of the shipped machines."""
    return tuple(_BUILDERS)


def get(name: str) -> Machine:
    """The shipped machine ``name`` (one of `names()`); a `ValueError` lists them otherwise."""
    if not isinstance(name, str) or name not in _BUILDERS:
        raise ValueError(f"no machine {name!r} in the catalogue; machines are {', '.join(_BUILDERS)}")
    return _BUILDERS[name]()


__all__ = ["Machine", "Name", "get", "names"]
