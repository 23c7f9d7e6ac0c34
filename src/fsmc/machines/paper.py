"""The paper's machine: a three-legged parallel manipulator (Sabanovic et al., IFAC 2007).

Numbers: the paper's motor (Faulhaber 2642 012 CR: rotor inertia 11e-7 kg m^2, torque
constant 16.9 mN m/A) and its Ku, with the reading choices of docs/model.md ("Plant"); the
role map is the paper's eq. 26 (translation along z and two rotations, each in metres of leg
travel); gains C = 30, D = 50, g = 500 rad/s are the paper's.
"""

from __future__ import annotations

from fsmc.machines.machine import Machine, Name
from fsmc.model.function_map import PAPER_MAP
from fsmc.model.gains import paper_gains
from fsmc.model.plant import paper_plant
from fsmc.model.scenario import paper_scenario

SOURCE = ("Sabanovic et al., IFAC 2007: Faulhaber 2642 012 CR motor, the paper's Ku and gains, "
          "eq. 26 role map; the reading choices of docs/model.md")


def machine() -> Machine:
    return Machine(
        name="paper", plant=paper_plant(), function_map=PAPER_MAP, gains=paper_gains(),
        scenario=paper_scenario(),
        axes=tuple(Name(f"leg {i}", "m") for i in (1, 2, 3)),
        # eq. 26's rows sum and difference leg displacements: each coordinate is in metres
        coordinates=(Name("z", "m"), Name("rot_AM3", "m"), Name("rot_BM2", "m")),
        source=SOURCE)
