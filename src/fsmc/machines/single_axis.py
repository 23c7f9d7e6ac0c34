"""A single linear stage (n = 1): one ironless linear motor on a linear guide.

Representative numbers of a small direct-drive stage, not one datasheet: 2 kg moving mass,
20 N s/m viscous and 1.5 N Coulomb friction of the guide and cable chain, 150 N peak force,
a 1 nm optical linear encoder; horizontal, so no gravity load. The role map is the identity
(the stage's position is its one function).
"""

from __future__ import annotations

import functools

from fsmc.machines.machine import Machine, Name, function_sine
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant

# Coulomb friction smoothed over 1 mm/s: a light axis with the paper's 1e-5 m/s would make the
# friction at rest stiffer than RK4 at 0.1 ms integrates (dt coulomb / (v_s mass) > 2.8)
V_S = 1e-3  # m/s
SOURCE = "representative direct-drive linear stage (ironless motor, 1 nm encoder)"


def machine() -> Machine:
    plant = Plant.create(mass=[2.0], force_limit=150.0, viscous=20.0, coulomb=1.5,
                         quantum=1e-9, v_s=V_S)
    fm = FunctionMap.identity(1)
    return Machine(
        name="single_axis", plant=plant, function_map=fm, gains=Gains.create(1),
        scenario=function_sine(fm, [1e-3], horizon=2.0, dis_std=0.5),
        scenario_of=functools.partial(function_sine, fm, [1e-3], dis_std=0.5),
        axes=(Name("x", "m"),), coordinates=(Name("x", "m"),), source=SOURCE)
