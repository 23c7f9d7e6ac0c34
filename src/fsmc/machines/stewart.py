"""A six-leg Stewart platform (n = 6): six prismatic legs between a base and a platform.

Geometry (a 6-6 platform): base joints on a circle of radius 0.25 m at angles
-15, 15, 105, 135, 225, 255 deg; platform joints on a circle of radius 0.15 m at -45, 45,
75, 165, 195, 285 deg; home pose 0.30 m above the base, level. Leg i joins base joint i and
platform joint i. The role map is the platform's pose ``(x, y, z, roll, pitch, yaw)``
[m, m, m, rad, rad, rad] as a function of the leg extensions from home, linearised at the
home pose: ``phi = inv(J_ik) q`` with ``J_ik = d(leg lengths)/d(pose)``, the leg Jacobian of
the inverse kinematics (its rows ``[u_i, (R p_i) x u_i]``, ``u_i`` the leg's unit vector),
exact for small motions about home. Legs: representative electric linear actuators (1.5 kg
moving mass with the reflected rotor inertia, 50 N s/m and 5 N friction, 500 N peak force,
1 um encoders) carrying a 20 kg platform, its weight shared equally (the legs' inclination
is neglected in that share).
"""

from __future__ import annotations

import functools

import numpy as np

from fsmc.machines.machine import Machine, Name, function_sine
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant

BASE_RADIUS, PLATFORM_RADIUS, HOME_HEIGHT = 0.25, 0.15, 0.30  # m
BASE_ANGLES = (-15.0, 15.0, 105.0, 135.0, 225.0, 255.0)  # deg
PLATFORM_ANGLES = (-45.0, 45.0, 75.0, 165.0, 195.0, 285.0)  # deg
PLATFORM_MASS = 20.0  # kg
# Coulomb friction smoothed over 1 mm/s: a light axis with the paper's 1e-5 m/s would make the
# friction at rest stiffer than RK4 at 0.1 ms integrates (dt coulomb / (v_s mass) > 2.8)
V_S = 1e-3  # m/s
SOURCE = ("6-6 Stewart platform of the module's geometry; representative electric linear "
          "actuators; role map = inverse of the leg Jacobian at the home pose")


def _circle(radius: float, angles_deg) -> np.ndarray:
    a = np.deg2rad(np.asarray(angles_deg, dtype=float))
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=1)


BASE = _circle(BASE_RADIUS, BASE_ANGLES)  # (6, 3) m, in the base frame
PLATFORM = _circle(PLATFORM_RADIUS, PLATFORM_ANGLES)  # (6, 3) m, in the platform frame


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def leg_lengths(pose) -> np.ndarray:
    """Inverse kinematics: the six leg lengths [m] at ``pose`` (x, y, z offsets from home [m],
    roll, pitch, yaw [rad])."""
    pose = np.asarray(pose, dtype=float)
    p = np.array([pose[0], pose[1], HOME_HEIGHT + pose[2]])
    r = rotation(*pose[3:])
    return np.linalg.norm(p + PLATFORM @ r.T - BASE, axis=1)


def leg_jacobian() -> np.ndarray:
    """``J_ik = d(leg lengths)/d(pose)`` (6, 6) at the home pose, in closed form."""
    p = np.array([0.0, 0.0, HOME_HEIGHT])
    legs = p + PLATFORM - BASE
    u = legs / np.linalg.norm(legs, axis=1, keepdims=True)
    return np.concatenate([u, np.cross(PLATFORM, u)], axis=1)


def machine() -> Machine:
    plant = Plant.create(mass=[1.5] * 6, force_limit=500.0, viscous=50.0, coulomb=5.0,
                         gravity_load=PLATFORM_MASS * 9.81 / 6, quantum=1e-6,
                         v_s=V_S)
    fm = FunctionMap.linear(np.linalg.inv(leg_jacobian()))
    names = (("x", "m"), ("y", "m"), ("z", "m"), ("roll", "rad"), ("pitch", "rad"), ("yaw", "rad"))
    return Machine(
        name="stewart", plant=plant, function_map=fm, gains=Gains.create(6),
        # heave 2 mm and a 5 mrad roll, in phase
        scenario=function_sine(fm, [0.0, 0.0, 2e-3, 5e-3, 0.0, 0.0], horizon=2.0, dis_std=2.0),
        scenario_of=functools.partial(function_sine, fm, [0.0, 0.0, 2e-3, 5e-3, 0.0, 0.0],
                                      dis_std=2.0),
        axes=tuple(Name(f"leg {i + 1}", "m") for i in range(6)),
        coordinates=tuple(Name(a, u) for a, u in names), source=SOURCE)
