"""A dual-drive gantry (n = 2): two linear motors, one on each side, carrying one beam.

The role map controls the beam's common position ``(x1 + x2) / 2`` and its skew
``x1 - x2`` [m], so a skew error is corrected by opposite forces on the two sides however the
common motion goes. Representative numbers, not one datasheet: each side carries its motor
and half of a 16 kg beam, and the 10 kg cross carriage sits off centre, so the sides move
12 and 14 kg (the controller assumes 13 kg each); guide friction 30 N s/m and 3 / 3.5 N,
600 N peak force per motor, 0.1 um encoders. The beam is rigid here: its torsion between
the two drives is not modelled.
"""

from __future__ import annotations

import functools

from fsmc.machines.machine import Machine, Name, function_sine
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant

MAP = ((0.5, 0.5), (1.0, -1.0))  # common position, skew
# Coulomb friction smoothed over 1 mm/s: a light axis with the paper's 1e-5 m/s would make the
# friction at rest stiffer than RK4 at 0.1 ms integrates (dt coulomb / (v_s mass) > 2.8)
V_S = 1e-3  # m/s
SOURCE = "representative H-gantry: two ironless linear motors, 16 kg beam, 10 kg carriage"


def machine() -> Machine:
    plant = Plant.create(mass=[12.0, 14.0], mass_nominal=13.0, force_limit=600.0,
                         viscous=30.0, coulomb=[3.0, 3.5], quantum=1e-7, v_s=V_S)
    fm = FunctionMap.linear(MAP)
    return Machine(
        name="gantry", plant=plant, function_map=fm, gains=Gains.create(2),
        scenario=function_sine(fm, [5e-3, 0.0], horizon=2.0, dis_std=5.0),
        scenario_of=functools.partial(function_sine, fm, [5e-3, 0.0], dis_std=5.0),
        axes=(Name("x1", "m"), Name("x2", "m")),
        coordinates=(Name("position", "m"), Name("skew", "m")), source=SOURCE)
