"""The closed loop's exact discrete-time linearisation: `linearize` and `LinearModel`.

`linearize` differentiates (`jax.jacfwd`) the one closed-loop step the simulator runs,
`fsmc.rollout.step.Loop.step`, about an operating point, and returns the state-space model

    x_(k+1) = A x_k + B u_k,      y_k = C x_k + D u_k,      sample time dt,

of the deviations from that point. Nothing of the loop is re-derived here: the state vector
is the loop's own `State` pytree flattened (`jax.flatten_util.ravel_pytree`), and the
outputs are read from the step's `Sample`. What the linearisation does to the model:

- the smooth friction ``tanh(qd / v_s)`` and the smooth saturation are linearised at the
  operating point (at rest: a viscous coefficient ``viscous + coulomb / v_s``, and a unit
  slope of the saturation when the force is far from the limit);
- the position quantiser is the identity (``plant.quantum = 0``) and the plant's own position
  noise is off (``pos_noise = 0``); sensor noise is an *input* instead (``noise[i]``, [m],
  added to the measured position before the quantiser, at the measurement that ends the
  sample). With ``Controller(ideal_sensor=True)`` the sensor is not used and these columns
  are zero.

Inputs (per sample, held over the sample like the simulator's signals):

- ``f_dis[i]`` [N]: leg disturbance force (positive opposes positive q, as in eq. 1);
- ``d_phi[c]`` [m/s^2]: function-space disturbance, applied as the leg forces
  ``mass_nominal * J^-1 d_phi`` (`fsmc.function_disturbance`; J the map's Jacobian at the
  operating point);
- ``noise[i]`` [m]: position-sensor noise;
- ``ref[c]`` [m], ``ref_vel[c]`` [m/s], ``ref_acc[c]`` [m/s^2]: the function-space reference
  channels phi_ref, phid_ref, phidd_ref (`reference_response` combines them);
- ``f_in[i]`` [N]: a force added at the plant input, to the force in force (after the
  computation delay, before the actuator lag), unknown to the controller: the loop's input
  break point. The closed-loop transfer ``H`` from ``f_in`` to ``force`` gives the loop
  transfer there, ``L = (I + H)^-1 - I`` (`LinearModel.to_control(opening="input")`,
  `fsmc.analysis.disk_margins`).
- ``f_ext[i]`` [N]: an external force on axis i in the contact force's sign (positive opposes
  positive q) that the force sensor measures, as the operator's hand and the environment are
  measured: the terminals of a bilateral pair (`fsmc.analysis.hybrid_matrix`; the operator's
  force on the master is ``-f_ext[master]``, the environment's on the slave ``f_ext[slave]``).
- ``d_in[c]`` [m/s^2]: ``d_phi[c]`` entering at the input break point instead, with the
  command (as ``f_in``: after the computation delay, before the actuator lag, at the motor
  of a two-inertia axis), in d_phi's sign. The loop-at-a-time transfers are read from it:
  ``T_c = u[c] / d_in[c]``, ``S_c = 1 - T_c``, ``L_c = T_c / S_c`` break coordinate c's loop
  at one point, where ``u`` is read. On a rigid axis without lag its columns equal d_phi's.

Outputs: ``error[c]`` [m] (``phi(q) - phi_ref`` of the true state, the simulator's
``Trajectory.phi - phi_ref``), ``force[i]`` [N] (the leg force command in force, after
the delay), ``d_hat[i]`` [N] (the
DOB's estimate per leg; zero rows for "previous" and "none") and ``u[c]`` [m/s^2] (the applied
force in function space, ``J F / mass_nominal``: the controller's output at the plant input
seen in function coordinates, used for the loop-at-a-time sensitivities), ``velocity[i]`` [m/s] (the true axis velocity) and ``sensed[i]``
[m] (the position the sensor reads at the end of the sample, the motor or the load side,
before the noise input and the quantiser: with ``noise[i]``, the loop's output break point;
``H = sensed / noise`` is ``-(I + L)^-1 L`` for the loop transfer ``L`` at the plant output).
The machine has n
axes (n read from the plant, ``plant.n``) and n function coordinates: coordinates ``c`` are
``z``, ``AM3``, ``BM2`` for the paper's map (eq. 26) and ``phi1 .. phin`` otherwise, axes
``i`` are ``0 .. n-1``; ``linearize(..., coordinates=..., axes=...)`` names them otherwise
(a machine's own names).

**Duplicated states.** With an ideal sensor the loop carries the measured positions and
velocities next to the true ones, and they are equal at every sample. `linearize` removes
them (``reduce=True``, the default): the reduced state holds q, qd and the estimator's state,
and the model is exact on the subspace every trajectory lives in. Without the reduction
those states are eigenvalues at z = 0 of A. With the (non-ideal) sensor model the measured
position is one sample of the noise input ahead of the true one: its n modes at z = 0 (one
per axis) are genuine pure delays and stay. Eq. 8 keeps the previous sample's sigma and
force: more pure delays. `fsmc.analysis.poles` reports discrete poles at |z| < z_tol as delays and
gives continuous equivalents ``log(z)/dt`` only for the others.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fsmc.analysis._compile import fast_jit
from fsmc.model.controller import Controller
from fsmc.model.function_map import EQ26
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.model.lanes import each, split, zeros
from fsmc.rollout import metrics
from fsmc.rollout.step import Inputs, Loop, State
from fsmc.rollout.validate import check_environment, check_gains, check_plant

DEFAULT_DT = 1e-4  # s, the paper's sample time (used when no scenario is given)
PAPER_COORDINATES = ("z", "AM3", "BM2")  # eq. 26's coordinates, as signal names
INPUT_GROUPS = ("f_dis", "d_phi", "noise", "ref", "ref_vel", "ref_acc", "f_in", "f_ext", "d_in")
OUTPUT_GROUPS = ("error", "force", "d_hat", "u", "velocity", "sensed")
PER_AXIS = frozenset({"f_dis", "noise", "force", "d_hat", "f_in", "f_ext", "velocity", "sensed"})
# (the other groups: per coordinate)
NEWTON_STEPS = 4  # Newton iterations to the fixed point before the one that linearises there


def is_paper_map(function_map) -> bool:
    """Whether ``function_map`` is the paper's eq. 26 (a linear (3, 3) map equal to `EQ26`)."""
    fm = function_map
    return bool(fm.is_linear and np.shape(fm.matrix) == np.shape(EQ26)
                and np.allclose(np.asarray(fm.matrix), np.asarray(EQ26)))


def coordinate_names(controller: Controller, n: int | None = None) -> tuple[str, ...]:
    """Default names of the function coordinates: ``("z", "AM3", "BM2")`` for the paper's
    map (eq. 26), else ``phi1 .. phin`` (`fsmc.rollout.metrics.coordinate_names`). ``n``:
    the number of coordinates (default: the size of a linear map; needed for a nonlinear one)."""
    fm = controller.function_map
    if is_paper_map(fm):
        return PAPER_COORDINATES
    n = fm.n if n is None else int(n)
    if n is None:
        raise ValueError("coordinate_names: a nonlinear function map needs n, the number of axes")
    return metrics.coordinate_names(n)


def axis_names(n: int) -> tuple[str, ...]:
    """Default names of n axes as they appear in signal names: ``"0" .. "n-1"``
    (``f_dis[0]``, ``force[2]``)."""
    return tuple(str(i) for i in range(int(n)))


def axis_labels(axes, coordinates=()) -> tuple[str, ...]:
    """Names of the axes for figures and tables: ``leg 1 .. leg 3`` for the paper's
    machine, ``axis 1 .. axis n`` for default names (`axis_names`), else the names."""
    axes = tuple(axes)
    if axes != axis_names(len(axes)):
        return axes
    word = "leg" if tuple(coordinates) == PAPER_COORDINATES else "axis"
    return tuple(f"{word} {i + 1}" for i in range(len(axes)))


def _names(value, n: int, what: str, default) -> tuple[str, ...]:
    """``value`` (n distinct non-empty strings) as a tuple, or ``default`` when None."""
    if value is None:
        return tuple(default)
    if isinstance(value, str):
        raise ValueError(f"linearize {what} must be a sequence of {n} names, got the string "
                         f"{value!r}")
    names = tuple(getattr(v, "name", v) for v in value)  # strings, or objects with a .name
    if len(names) != n:
        raise ValueError(f"linearize {what} has {len(names)} names but the plant has n = {n} axes")
    if not all(isinstance(v, str) and v for v in names):
        raise ValueError(f"linearize {what} must be non-empty strings, got {list(names)!r}")
    if len(set(names)) != n:
        raise ValueError(f"linearize {what} must be distinct, got {list(names)!r}")
    return names


def _group_of(name: str) -> str:
    return name.split("[", 1)[0]


@dataclasses.dataclass(frozen=True)
class LinearModel:
    """A discrete-time state-space model ``(A, B, C, D, dt)`` with named inputs, outputs and
    states (a JAX pytree: the arrays are leaves, the names static).

    ``A`` (..., s, s), ``B`` (..., s, m), ``C`` (..., p, s), ``D`` (..., p, m), ``dt`` (...)
    for s states, m inputs and p outputs: a batch of models (from ``jax.vmap(linearize)``) has
    leading axes on every array; the functions of `fsmc.analysis` map over them.
    ``coordinates`` and ``axes``: the names of the n function coordinates and n axes of a
    linearised loop (the bracketed part of its signal names, ``error[z]``, ``f_dis[0]``).

    Example:
        >>> model = fsmc.linearize(plant, gains, controller=ctrl)
        >>> model.index("error[z]", "f_dis[0]")     # (output row, input column)
        >>> sys = model.to_control()                 # python-control StateSpace
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    dt: jax.Array
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    states: tuple[str, ...] = ()
    coordinates: tuple[str, ...] = PAPER_COORDINATES
    axes: tuple[str, ...] = ()

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(jnp.shape(self.A)[:-2])

    @property
    def n_axes(self) -> int:
        """The machine's number of axes n (= function coordinates); 0 for a model built from
        matrices."""
        return len(self.coordinates)

    @property
    def n_states(self) -> int:
        return int(jnp.shape(self.A)[-1])

    def input_index(self, name: str) -> int:
        try:
            return self.inputs.index(name)
        except ValueError:
            raise ValueError(f"LinearModel has no input {name!r}; inputs are {list(self.inputs)}") from None

    def output_index(self, name: str) -> int:
        try:
            return self.outputs.index(name)
        except ValueError:
            raise ValueError(f"LinearModel has no output {name!r}; outputs are {list(self.outputs)}") from None

    def index(self, output: str, input: str) -> tuple[int, int]:
        """(row, column) of the transfer from ``input`` to ``output``."""
        return self.output_index(output), self.input_index(input)

    def names(self, group: str, kind: str = "input") -> tuple[str, ...]:
        """The input (or output) names of a group, e.g. ``names("f_dis")``."""
        pool = self.inputs if kind == "input" else self.outputs
        return tuple(n for n in pool if _group_of(n) == group)

    @property
    def loop_input(self) -> str:
        """The input group at which the loop-at-a-time transfers break each coordinate's loop:
        ``"d_in"`` (`fsmc.linearize`'s models), else ``"d_phi"`` (a model built from matrices
        with d_phi as its break point, `fsmc.analysis.compare`)."""
        return "d_in" if self.names("d_in") else "d_phi"

    def select(self, inputs=None, outputs=None) -> "LinearModel":
        """The sub-model from the named ``inputs`` to the named ``outputs`` (default all)."""
        inputs = self.inputs if inputs is None else tuple(inputs)
        outputs = self.outputs if outputs is None else tuple(outputs)
        ci = np.array([self.input_index(n) for n in inputs], dtype=int)
        ro = np.array([self.output_index(n) for n in outputs], dtype=int)
        return dataclasses.replace(self, B=self.B[..., :, ci], C=self.C[..., ro, :],
                                   D=self.D[..., ro[:, None], ci[None, :]], inputs=inputs,
                                   outputs=outputs)

    def to_control(self, index: tuple[int, ...] | None = None, *, opening: str | None = None):
        """The model as python-control's ``StateSpace`` (``control.ss(A, B, C, D, dt,
        inputs=..., outputs=..., states=...)``), with this model's signal names.

        ``opening="input"``: instead, the loop transfer ``L`` at the plant input (square,
        from the input channels to minus the commands, negative feedback: ``L = (I + H)^-1
        - I`` with ``H`` the closed loop from ``f_in`` to ``force``), the system
        ``control.disk_margins`` and ``control.stability_margins`` take; ``opening="output"``
        the loop transfer at the plant output, the position sensors (``H`` from ``noise`` to
        ``sensed``; a model with the sensor, ``ideal_sensor=False``).
        A batch of models needs ``index``, the position in the batch. Needs the optional
        dependency python-control (``pip install "fsmc[control]"``).
        """
        try:
            import control
        except ImportError:
            raise ImportError(
                "LinearModel.to_control needs python-control, an optional dependency of fsmc: "
                'pip install "fsmc[control]" (or pip install "control>=0.10")') from None
        A, B, C, D, dt = (np.asarray(x, dtype=float) for x in (self.A, self.B, self.C, self.D, self.dt))
        if self.batch_shape:
            if index is None:
                raise ValueError(f"LinearModel.to_control: this is a batch of models "
                                 f"{self.batch_shape}; pass index=(i, ...) to pick one")
            A, B, C, D, dt = (x[tuple(index)] for x in (A, B, C, D, dt))
        if opening is not None:
            from fsmc.analysis.robustness import OPENINGS, check_opening, loop_state_space

            if opening not in OPENINGS:
                raise ValueError(f"LinearModel.to_control: opening must be one of {tuple(OPENINGS)} "
                                 f"or None, got {opening!r}")
            one = dataclasses.replace(self, A=A, B=B, C=C, D=D, dt=dt)
            check_opening(one, opening, "LinearModel.to_control")
            La, Lb, Lc, Ld = loop_state_space(one, opening)
            ins = OPENINGS[opening][0]
            return control.ss(La, Lb, Lc, Ld, float(dt), inputs=list(self.names(ins)),
                              outputs=[f"L{name[len(ins):]}" for name in self.names(ins)])
        return control.ss(A, B, C, D, float(dt), inputs=list(self.inputs),
                          outputs=list(self.outputs), states=list(self.states))

    def padded(self, n: int) -> "LinearModel":
        """The same transfer functions with ``n`` states: the extra states have no dynamics,
        input or output (eigenvalues at z = 0). Models of different estimators padded to
        one size share one compiled analysis (`loop_report`, `frequency_response`)."""
        k = n - self.n_states
        if k < 0:
            raise ValueError(f"padded: the model has {self.n_states} states, more than {n}")
        if k == 0:
            return self
        batch = self.batch_shape
        zeros = lambda *shape: jnp.zeros(batch + shape, self.A.dtype)
        A = jnp.concatenate([jnp.concatenate([self.A, zeros(self.n_states, k)], axis=-1),
                             zeros(k, n)], axis=-2)
        B = jnp.concatenate([self.B, zeros(k, self.B.shape[-1])], axis=-2)
        C = jnp.concatenate([self.C, zeros(self.C.shape[-2], k)], axis=-1)
        return dataclasses.replace(self, A=A, B=B, C=C,
                                   states=self.states + tuple(f"pad[{i}]" for i in range(k)))

    @classmethod
    def from_matrices(cls, A, B, C, D, dt, inputs=None, outputs=None, states=None) -> "LinearModel":
        """A model from matrices (default names ``u[j]``, ``y[i]``, ``x[k]``)."""
        A, B, C, D = (jnp.asarray(x, dtype=float) for x in (A, B, C, D))
        n, m, p = A.shape[-1], B.shape[-1], C.shape[-2]
        return cls(A, B, C, D, jnp.asarray(dt, dtype=float),
                   tuple(inputs or (f"u[{j}]" for j in range(m))),
                   tuple(outputs or (f"y[{i}]" for i in range(p))),
                   tuple(states or (f"x[{k}]" for k in range(n))), (), ())


jax.tree_util.register_dataclass(
    LinearModel, data_fields=["A", "B", "C", "D", "dt"],
    meta_fields=["inputs", "outputs", "states", "coordinates", "axes"])


class OperatingPoint(NamedTuple):
    """Where to linearise: the leg reference held at ``q_ref`` [m] and moving at the constant
    leg velocity ``qd_ref`` [m/s], under a constant leg disturbance ``f_dis`` [N] (each
    broadcast to (n,), n the plant's axes). The loop's state is the fixed point of the step
    there (found by Newton's method on the step itself), so gravity, friction and a constant
    load shape the operating point. A moving reference needs a linear map and no
    environment: the loop is then the same at every sample up to a shift of all positions.

    ``hand`` [m]: where the operator's hand (`fsmc.Operator`) rests, e.g. pressing the pair
    against a wall (default None: at the master's ``q_ref``, no hand force).

    Default: at rest on a zero reference, no disturbance.
    """

    q_ref: object = 0.0
    qd_ref: object = 0.0
    f_dis: object = 0.0
    hand: object = None


def _finite(x) -> bool:
    """Whether a concrete operating-point entry is all finite numbers (non-numbers pass here
    and are refused by the shape check that follows)."""
    try:
        return bool(np.all(np.isfinite(np.asarray(x, dtype=float))))
    except (TypeError, ValueError):
        return True


def _is_zero(x) -> bool:
    """Whether ``x`` is concretely all zeros (a traced value counts as non-zero)."""
    if isinstance(x, jax.core.Tracer):
        return False
    return bool(np.all(np.asarray(x) == 0))


def _state_names(state: State, controller: Controller, n: int,
                 extra: tuple[str, ...] = ()) -> tuple[str, ...]:
    """Names of the flattened state, ``q[0] .. q[n-1]``, ``qd[..]``, the estimator's (one per
    axis or coordinate, by index), the real axis's (``q_motor``, ``qd_motor``,
    ``force_actuator``) and the delayed commands (``F_delay1`` the oldest)."""
    est_names = {"previous": ("F_prev", "sigma_prev"), "dob_function": ("z_phi",),
                 "dob_robot": ("z_leg",), "none": ()}[controller.estimator]
    names = []
    for field in State._fields:
        value = getattr(state, field)
        if value is None:
            continue
        leaves = jax.tree_util.tree_leaves(value)
        if field == "extra":
            for g in extra:
                names += [f"{g}[{i}]" for i in range(n)]
        elif field == "fifo":
            for j in range(len(value)):
                names += [f"F_delay{j + 1}[{i}]" for i in range(n)]
        elif field == "est" and len(leaves) % n == 0:
            groups = est_names if len(est_names) * n == len(leaves) else tuple(
                f"est{j}" for j in range(len(leaves) // n))
            for g in groups:
                names += [f"{g}[{i}]" for i in range(n)]
        else:
            names += [f"{field}[{i}]" for i in range(len(leaves))]
    return tuple(names)


def io_names(coordinates, axes) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The input and output names of a linearised loop with these coordinate and axis names
    (`INPUT_GROUPS`, `OUTPUT_GROUPS`; the groups of `PER_AXIS` per axis, the others per
    coordinate)."""
    per = lambda g: axes if g in PER_AXIS else coordinates
    ins = tuple(f"{g}[{c}]" for g in INPUT_GROUPS for c in per(g))
    outs = tuple(f"{g}[{c}]" for g in OUTPUT_GROUPS for c in per(g))
    return ins, outs


def linearize(plant: Plant, gains: Gains, controller: Controller = Controller(),
              scenario: Scenario | None = None, environment=None,
              at: OperatingPoint | None = None, *, reduce: bool = True, coordinates=None,
              axes=None, operator=None) -> LinearModel:
    """The exact discrete-time linearisation of the closed loop (`LinearModel`).

    ``plant``, ``gains``: one configuration of n axes (n = ``plant.n``; vmap this function
    over a batch of gain sets; gradients with respect to any field flow through).
    ``controller``: static choices (its estimator, reaching law, saturation, sensor, map, DOB
    discretisation); its map must act on n axes. ``scenario``:
    only its sample time ``dt`` and RK4 substeps ``n_sub`` are used (default 1e-4 s, 1).
    ``environment``: an `fsmc.Environment` in contact at the operating point, or None;
    ``operator``: a `fsmc.Operator` whose hand holds the master at the operating point.
    ``at``: the `OperatingPoint` (default: at rest on a zero reference). The quantiser is
    the identity and the sensor noise an input (module docstring). ``coordinates``,
    ``axes``: n names each for the signal names (strings, or objects with a ``.name``, such
    as a machine's; default `coordinate_names` and `axis_names`).

    The linearisation is `jax.jacfwd` of `Loop.step` at the fixed point: its transfer
    functions equal the steady-state response of `fsmc.simulate` to small sinusoids
    (tested to 1e-6). Run it in float64 (``jax.config.update("jax_enable_x64", True)``):
    the sensitivities near DC are differences of numbers close to 1.

    Example:
        >>> ctrl = fsmc.Controller(estimator="dob_function", ideal_sensor=True)
        >>> model = fsmc.linearize(fsmc.paper_plant(), fsmc.paper_gains(), controller=ctrl)
        >>> fsmc.analysis.poles(model).s       # continuous-equivalent poles [1/s]
    """
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a fsmc.Controller, got {type(controller).__name__}")
    n = check_plant(plant)
    check_gains(gains, n=n)
    from fsmc.model.environment import Environment
    environment = Environment.combine(environment, operator, n)
    check_environment(environment, n)
    controller.function_map.check_size(n)
    coords = _names(coordinates, n, "coordinates", coordinate_names(controller, n))
    axes = _names(axes, n, "axes", axis_names(n))
    at = OperatingPoint() if at is None else at
    if not isinstance(at, OperatingPoint):
        raise ValueError(f"at must be a fsmc.analysis.OperatingPoint or None, got {type(at).__name__}")
    for name in ("q_ref", "qd_ref", "f_dis", "hand"):
        x = getattr(at, name)
        if x is not None and not isinstance(x, jax.core.Tracer) and not _finite(x):
            raise ValueError(f"linearize: the operating point's {name} must be finite, got "
                             f"{np.asarray(x).tolist()!r}")
    dt = DEFAULT_DT if scenario is None else scenario.dt
    n_sub = 1 if scenario is None else scenario.n_sub
    moving = not _is_zero(at.qd_ref)
    if moving and (environment is not None or not controller.function_map.is_linear):
        raise ValueError("linearize: a moving operating point (at.qd_ref != 0) needs a linear "
                         "function map and no environment")
    dtype = jnp.result_type(float)
    hand = at.hand
    try:
        at = OperatingPoint(*(jnp.broadcast_to(jnp.asarray(x, dtype), (n,)) for x in at[:3]))
        if hand is not None:
            hand = jnp.asarray(hand, dtype)
            if hand.ndim:
                raise ValueError("hand")
        at = at._replace(hand=hand)
    except (TypeError, ValueError):
        raise ValueError(f"linearize: the operating point's q_ref, qd_ref and f_dis must be "
                         f"numbers or ({n},) arrays for the plant's n = {n} axes and its hand a "
                         f"number, got shapes {[np.shape(x) for x in at]}") from None
    if not controller.function_map.is_linear and not isinstance(at.q_ref, jax.core.Tracer):
        controller.function_map.check_rank_at(at.q_ref)
    model = _linearize(plant, gains, jnp.asarray(dt, dtype), environment, at, controller, n_sub,
                       reduce, moving)
    if (coords, axes) == (model.coordinates, model.axes):
        return model
    # named outside the compiled program: one program for every naming
    inputs, outputs = io_names(coords, axes)
    return dataclasses.replace(model, inputs=inputs, outputs=outputs, coordinates=coords, axes=axes)


@fast_jit(static_argnames=("controller", "n_sub", "reduce", "moving"))
def _linearize(plant, gains, dt, environment, at, controller, n_sub, reduce, moving):
    """The model with the default names (`coordinate_names`, `axis_names`)."""
    dtype = jnp.result_type(float)
    fm = controller.function_map
    n_ax = int(jnp.shape(at.q_ref)[-1])
    coords, axes = coordinate_names(controller, n_ax), axis_names(n_ax)

    # The loop of the simulator, for a two-sample scenario without random disturbance.
    signal = np.zeros((2, n_ax))
    sc = Scenario.from_arrays(dt, signal, signal, signal, signal, n_sub=n_sub)
    plant = plant.replace(quantum=0.0, pos_noise=0.0)
    loop = Loop.of(controller, sc, environment)
    p = loop.prepare(plant, gains, sc, jax.random.key(0), environment)

    q_op, v_op, f_op = (split(x) for x in (at.q_ref, at.qd_ref, at.f_dis))
    zero = zeros(n_ax, (), dtype)
    phi_op = fm.phi(q_op)
    phid_op = fm.velocity(q_op, v_op)
    phidd_op = fm.acceleration(q_op, v_op, zero)
    mn = p.plant["mass_nominal"]

    # Initial guess of the fixed point: the simulator's own initial state on the reference.
    sc0 = sc.replace(q0=jnp.stack(q_op), qd0=jnp.stack(v_op))
    state0 = loop.init(p, sc0)
    ideal = controller.ideal_sensor
    if reduce and ideal:
        # an ideal sensor reads what the simulator's does: the motor side of a compliant axis
        # with sensor_location="motor", else the task output (`Loop._sensed`)
        project = lambda s: s._replace(q_meas=None, qd_meas=None)

        def embed(r):
            q_s, qd_s = loop._sensed(p, r.q, r.qd, r.extra)
            return r._replace(q_meas=q_s, qd_meas=qd_s)
    else:
        project = embed = lambda s: s
    x0, unravel = ravel_pytree(project(state0))
    n = x0.shape[0]  # states
    names_in, names_out = io_names(coords, axes)
    m = len(names_in)
    states = _state_names(project(state0), controller, n_ax, loop.axis_of(p).extra)

    # The shift of a moving operating point over one sample: every position moves by v dt.
    shift_state = project(jax.tree_util.tree_map(jnp.zeros_like, state0))._replace(
        q=each(lambda v: v * dt, v_op))
    if getattr(loop.axis_of(p), "compliant", False):  # the motor side moves with the load
        extra = shift_state.extra
        shift_state = shift_state._replace(extra=(each(lambda v: v * dt, v_op),) + extra[1:])
    if not (reduce and ideal):
        shift_state = shift_state._replace(q_meas=each(lambda v: v * dt, v_op))
    shift = ravel_pytree(shift_state)[0] if moving else jnp.zeros_like(x0)

    def closed_loop(x, u):
        """One sample of the loop in deviation-free coordinates: (x_next - shift, y)."""
        s = embed(unravel(x))
        f_dis, d_phi, noise, r, rv, ra, f_in, f_ext, d_in = (
            tuple(u[n_ax * j + i] for i in range(n_ax)) for j in range(len(INPUT_GROUPS)))
        hand = None
        if loop.operator_axis is not None:  # the hand rests where the master is held
            i = loop.operator_axis
            hand = (q_op[i] if at.hand is None else at.hand, v_op[i])
        f_fun = each(lambda mi, v: mi * v, mn, fm.to_robot(q_op, d_phi))
        # d_in: d_phi's forces where f_in enters, with the command (the loops' break point)
        f_in = each(lambda a, mi, v: a - mi * v, f_in, mn, fm.to_robot(q_op, d_in))
        inputs = Inputs(
            k=jnp.int32(1), q_ref=q_op,
            phi_ref=each(lambda a, b: a + b, phi_op, r),
            phid_ref=each(lambda a, b: a + b, phid_op, rv),
            phidd_ref=each(lambda a, b: a + b, phidd_op, ra),
            f_dis=each(lambda a, b, c: a + b + c, f_op, f_dis, f_fun), f_ref=zero, hand=hand)
        # the noise input adds to the measurement that ends the sample, before the
        # (identity) quantiser
        new, sample = loop.step(p, s, inputs, sensor_noise=None if ideal else noise,
                                force_input=f_in, force_external=f_ext)
        error = each(lambda a, b: a - b, fm.phi(sample.q), inputs.phi_ref)
        u_phi = fm.to_function(q_op, each(lambda f, mi: f / mi, sample.force, mn))
        sensed, _ = loop._sensed(p, new.q, new.qd, new.extra)
        y = jnp.concatenate([jnp.stack(t) for t in (error, sample.force, sample.d_hat, u_phi,
                                                     sample.qd, sensed)])
        return ravel_pytree(project(new))[0] - shift, y

    u0 = jnp.zeros((m,), dtype)
    eye = jnp.eye(n, dtype=dtype)
    def with_value(xu):
        out = closed_loop(xu[:n], xu[n:])
        return out, out[0]

    jacobian = jax.jacfwd(with_value, has_aux=True)  # -> ((d x_next, d y), x_next)

    def newton(_, carry):
        """One Newton step on x = f(x), and the Jacobians at the x it starts from."""
        x = carry[0]
        (ax, yx), fx = jacobian(jnp.concatenate([x, u0]))
        M, r = eye - ax[:, :n], x - fx
        # A loop with a free integrator (a bilateral pair's common-mode position without
        # operator or environment: every position is a fixed point) has a singular I - A; at
        # such a point the residual is zero and so is the step. The solve that decides it is
        # not differentiated, and the one that is sees a regular system either way (a solve of
        # the singular matrix would put NaN into every gradient through the where).
        trial = jnp.linalg.solve(jax.lax.stop_gradient(M), jax.lax.stop_gradient(r))
        regular = jnp.all(jnp.isfinite(trial))
        step = jnp.linalg.solve(jnp.where(regular, M, eye), jnp.where(regular, r, 0.0))
        return x - step, ax, yx

    # Newton's method on x = f(x); the last pass runs from the converged point, so its
    # Jacobians are those at the fixed point and (differentiated through the iterations)
    # carry the implicit-function derivative of the fixed point with respect to the
    # parameters. One copy of the step in the compiled program.
    init = (x0, jnp.zeros((n, n + m), dtype), jnp.zeros((len(names_out), n + m), dtype))
    _, Ax, yx = jax.lax.fori_loop(0, NEWTON_STEPS + 1, newton, init)
    # A bad plant, gain or environment value under a transformation (concrete ones are
    # refused before this): the model is NaN, so every pole, response and margin of it is
    # flagged rather than a plausible number (the simulator's `invalid`)
    bad = jnp.any(p.invalid)
    Ax, yx = jnp.where(bad, jnp.nan, Ax), jnp.where(bad, jnp.nan, yx)
    A, B = Ax[:, :n], Ax[:, n:]
    C, D = yx[:, :n], yx[:, n:]
    return LinearModel(A, B, C, D, jnp.asarray(dt, dtype), names_in, names_out, states,
                       coords, axes)

