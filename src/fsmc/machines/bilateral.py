"""A bilateral master-slave pair (n = 2): the operator's hand on the master, the slave against
an environment, coordinated in function space (the paper's section 3 and Fig. 1).

The role map ``J = [[1, -1], [1, 1]]`` takes the pair's differential mode ``x1 - x2`` and its
common mode ``x1 + x2``. The differential mode has the role **motion** (reference 0: the slave
follows the master, eq. 3 with C, Q); the common mode has the role **force**: its sliding
variable has no position term, ``sigma = Q (phid - phid_ref) - theta + Gamma f_phi``, with
``f_phi = f_1 + f_2`` the sum of the measured forces (the hand's reaction on the master and the
environment's on the slave, both in the contact force's sign) and ``theta`` integrating
``K_f (f_ref - f_phi)`` at every sample. In sliding mode ``Q phid = theta - Gamma f_phi``, so
the common mode moves until ``f_phi = 0``: the operator's force equals the environment's
(action and reaction, ``F_h = F_e``).

What the operator feels in free motion follows from that manifold: with ``x1 = x2 = x`` the
common-mode velocity is ``2 x'``, and ``F_h = -f_1``, so ``2 Q x'' = K_f F_h + Gamma F_h'``:
an impedance ``F_h / x' = 2 Q s / (Gamma s + K_f)``, a virtual mass ``2 Q / K_f`` [kg] below
``K_f / Gamma`` [rad/s] and a virtual damper ``2 Q / Gamma`` [N s/m] above it
(`virtual_impedance`). Against a wall of stiffness ``k_e`` held by a hand of stiffness
``k_h``, the force error ``f_phi`` obeys ``f'' + (k Gamma / 2Q) f' + (k K_f / 2Q) f = 0`` with
``k = k_h + k_e`` (`force_poles`, which adds the hand's and the wall's damping): the rate
the force gains set.

Representative numbers, not one datasheet: two ironless linear motors on air or crossed-roller
guides as in the linear-motor bilateral rigs of motion-control laboratories (moving masses
0.6 kg with the handle and 0.5 kg with the slave's tool), 2 N s/m viscous and 0.3 N Coulomb
friction, 50 N peak force, 0.1 um encoders, sampled at 0.1 ms. The operator's hand: 400 N/m
and 8 N s/m, within the range measured for a relaxed human arm (a few hundred N/m). Walls:
soft 2 kN/m (a compliant object), stiff 50 kN/m.
"""

from __future__ import annotations

import numpy as np

from fsmc.machines.machine import Machine, Name
from fsmc.model.environment import Environment, Operator
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import (Scenario, finite_number, positive_number,
                                 whole_samples)

MAP = ((1.0, -1.0), (1.0, 1.0))  # differential mode (position), common mode (force)
ROLES = ("motion", "force")
V_S = 1e-3  # m/s, Coulomb friction smoothed over 1 mm/s (light axes, as for single_axis)
HAND_STIFFNESS, HAND_DAMPING = 400.0, 8.0  # N/m, N s/m
SOFT_WALL, STIFF_WALL = 2e3, 5e4  # N/m
WALL_DAMPING = 5.0  # N s/m
WALL_POSITION = 0.01  # m, where the slave meets the wall in the default scenario
SOURCE = ("representative linear-motor master-slave pair (0.6 / 0.5 kg, 0.1 um encoders); "
          "hand 400 N/m, 8 N s/m")

# Start gains: the differential mode a stiff position loop, the common mode a force loop of
# virtual mass 2 Q / K_f = 0.5 kg and virtual damping 2 Q / Gamma = 100 N s/m (a force
# coordinate has no position term: its C is not used).
GAINS = dict(C=(300.0, 300.0), Q=(1.0, 1.0), D=(1000.0, 1000.0), g=(1000.0, 1000.0),
             g_v=(3000.0, 3000.0), Gamma=(0.0, 0.02), K_f=(0.0, 4.0))


def plant() -> Plant:
    """The pair: master (axis 0) and slave (axis 1)."""
    return Plant.create(mass=[0.6, 0.5], force_limit=50.0, viscous=2.0, coulomb=0.3,
                        quantum=1e-7, v_s=V_S)


def gains(**overrides) -> Gains:
    """The start gains (`GAINS`) with ``overrides``."""
    return Gains.create(2, **dict(GAINS, **overrides))


def operator(stiffness: float = HAND_STIFFNESS, damping: float = HAND_DAMPING) -> Operator:
    return Operator.create(stiffness=stiffness, damping=damping, axis=0)


def wall(stiffness: float = STIFF_WALL, *, position: float = WALL_POSITION,
         damping: float = WALL_DAMPING, mode: str = "exact") -> Environment:
    """A wall under the slave at ``position`` [m] (the master touches nothing but the hand)."""
    return Environment.create(position=[1.0, position], stiffness=[0.0, stiffness],
                              damping=[0.0, damping], mode=mode)


def _min_jerk(t, start, end, t0, duration):
    u = np.clip((t - t0) / duration, 0.0, 1.0)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    ds = (30 * u**2 - 60 * u**3 + 30 * u**4) / duration
    inside = (t > t0) & (t < t0 + duration)
    return start + (end - start) * s, np.where(inside, (end - start) * ds, 0.0)


def hand_scenario(hand_path, dt: float = 1e-4, *, hand_velocity=None, n_sub: int = 1,
                  dis_std: float = 0.0, dis_hold_time: float = 1e-3) -> Scenario:
    """A scenario of the pair for a hand path (N,) [m]: references zero (the slave follows the
    master; the force reference is zero), both axes start at the path's first value."""
    path = np.asarray(hand_path, dtype=float)
    if path.ndim != 1 or path.shape[0] < 2:
        raise ValueError(f"hand_scenario hand_path must have shape (N,) with N >= 2, got "
                         f"{path.shape}")
    z = np.zeros((path.shape[0], 2))
    sc = Scenario.from_arrays(dt, z, z, z, z, n_sub=n_sub, q0=[path[0], path[0]], qd0=0.0,
                              hand_path=path, hand_velocity=hand_velocity)
    if dis_std:
        sc = sc.replace(dis_std=float(dis_std),
                        dis_hold=whole_samples("hand_scenario dis_hold_time", dis_hold_time, dt))
    return sc


def push(horizon: float = 1.0, dt: float = 1e-4, *, depth: float = 2 * WALL_POSITION,
         duration: float = 0.4, t0: float = 0.05, **kw) -> Scenario:
    """The hand moves from 0 to ``depth`` [m] (minimum jerk over ``duration`` s from ``t0``) and
    holds: against `wall` at `WALL_POSITION` the slave stops at the wall and the hand presses."""
    horizon, dt = positive_number("push horizon", horizon), positive_number("push dt", dt)
    t = np.arange(whole_samples("push horizon", horizon, dt)) * dt
    depth = finite_number("push depth", depth)
    x, v = _min_jerk(t, 0.0, depth, positive_number("push t0", t0, allow_zero=True),
                     positive_number("push duration", duration))
    return hand_scenario(x, dt, hand_velocity=v, **kw)


def exploration(horizon: float = 2.0, dt: float = 1e-4, *, amplitude: float = 0.01,
                frequency: float = 2.0, **kw) -> Scenario:
    """A sinusoidal exploration: the hand follows ``amplitude sin(2 pi f t)`` [m]."""
    horizon, dt = positive_number("exploration horizon", horizon), positive_number("exploration dt", dt)
    t = np.arange(whole_samples("exploration horizon", horizon, dt)) * dt
    w = 2 * np.pi * positive_number("exploration frequency", frequency)
    amplitude = finite_number("exploration amplitude", amplitude)
    return hand_scenario(amplitude * np.sin(w * t), dt, hand_velocity=amplitude * w * np.cos(w * t),
                         **kw)


def virtual_impedance(gains: Gains, freqs, *, coordinate: int = 1, Q=None):
    """The impedance ``F_h / v`` [N s/m] (complex, at ``freqs`` [rad/s]) the operator feels in
    free motion in ideal sliding mode, ``2 Q s / (Gamma s + K_f)`` for the map `MAP`, and the
    virtual mass ``2 Q / K_f`` [kg] (inf without a force gain)."""
    G = float(np.asarray(gains.Gamma)[coordinate])
    K = float(np.asarray(gains.K_f)[coordinate])
    q = float(np.asarray(gains.Q)[coordinate]) if Q is None else float(Q)
    s = 1j * np.asarray(freqs, dtype=float)
    return 2 * q * s / (G * s + K), (2 * q / K if K > 0 else np.inf)


def force_poles(gains: Gains, stiffness: float, damping: float = 0.0, *, coordinate: int = 1):
    """The poles [1/s] of the force error ``F_h - F_e`` in ideal sliding mode when the pair is
    held between a hand and a wall of total stiffness ``stiffness`` = k_h + k_e [N/m] and
    total damping ``damping`` = b_h + b_e [N s/m]: with the common mode ``x_c``,
    ``f = (k x_c + b x_c') / 2``, ``Q x_c' = theta - Gamma f`` and ``theta' = -K_f f`` give the
    roots of ``(2Q + b Gamma) s^2 + (k Gamma + b K_f) s + k K_f``."""
    G = float(np.asarray(gains.Gamma)[coordinate])
    K = float(np.asarray(gains.K_f)[coordinate])
    q = float(np.asarray(gains.Q)[coordinate])
    k, b = float(stiffness), float(damping)
    return np.roots([2 * q + b * G, k * G + b * K, k * K])


def machine() -> Machine:
    fm = FunctionMap.linear(MAP)
    return Machine(
        name="bilateral", plant=plant(), function_map=fm, gains=gains(), scenario=push(),
        scenario_of=push,
        axes=(Name("master", "m"), Name("slave", "m")),
        coordinates=(Name("difference", "m"), Name("sum", "m")), source=SOURCE,
        roles=ROLES, operator=operator(), environment=wall())
