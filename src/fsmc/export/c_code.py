"""The controller as C99: one sample of the closed loop's controller, written out.

`c_controller` writes ``fsmc_controller.h`` and ``fsmc_controller.c``: the controller half of
`fsmc.rollout.step.Loop.step` (velocity filter, force loop, sliding variable, reaching law,
equivalent-control estimate, map back to the axes, saturation, estimator update), with every
gain and constant baked in as a literal (its name and unit in a comment), the same operations
in the same order as the simulator, so that a replay of a simulated run's measurements gives
the simulator's forces to round-off. No dynamic memory, nothing beyond ``<math.h>``, one
state struct. `fsmc.export.harness` adds the replay program and its Makefile;
`fsmc.export.verification.verify` compiles and checks them.

The header is::

    #define FSMC_N <n>            /* axes */
    #define FSMC_DT <dt>          /* s */
    typedef struct { ... } fsmc_state;
    void fsmc_init(fsmc_state *s, const double q_meas0[FSMC_N], const double qd0[FSMC_N]);
    void fsmc_step(fsmc_state *s, const double q_meas[FSMC_N], const double q_ref[FSMC_N],
                   const double qd_ref[FSMC_N], const double qdd_ref[FSMC_N],
                   const double f_meas[FSMC_N], double force[FSMC_N]);

(``float`` for ``double`` with ``float32=True``). ``q_meas`` is the measured (quantised)
position of this sample; the controller filters its own velocity from it exactly as the
simulator does (``qd0`` is the velocity estimate of sample 0). ``f_meas`` is the measured
interaction force per axis, read only by a force loop with a force sensor (it may be NULL
otherwise). The function-space force reference of eq. 13 is the state's ``f_ref`` field
(`fsmc_init` sets it to the exported value; write it before a step to change it).
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from fsmc._version import __version__
from fsmc.model.controller import Controller
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant

# float: the simulator's float32 tanh is not <math.h>'s tanhf but XLA:CPU's rational
# approximation (Eigen's fast tanh, evaluated with fused multiply-adds); measured bit-exact
# against jnp.tanh on 400,000 float32 inputs (tests/test_export.py). The float code uses the
# same, so that it keeps to a float32 simulation whose DOB integrates every rounding
# difference (tanhf instead: 1.0e-5 relative after 10,000 samples, against 1e-6).
FLOAT_FUNCTIONS = {"tanh": "fsmc_tanhf"}
FAST_TANH = """/* tanh in float, as the float32 simulation computes it (XLA:CPU's rational approximation) */
static float fsmc_tanhf(float x)
{
    static const float num[7] = {-2.76076847742355e-16f, 2.00018790482477e-13f,
        -8.60467152213735e-11f, 5.12229709037114e-08f, 1.48572235717979e-05f,
        6.37261928875436e-04f, 4.89352455891786e-03f};
    static const float den[4] = {1.19825839466702e-06f, 1.18534705686654e-04f,
        2.26843463243900e-03f, 4.89352518554385e-03f};
    const float limit = 7.99881172180175781f;
    float c = x > limit ? limit : (x < -limit ? -limit : x);
    float z = c * c, p = num[0], q = den[0];
    int i;
    if (fabsf(x) < 0.0004f) return x;
    for (i = 1; i < 7; ++i) p = fmaf(p, z, num[i]);
    for (i = 1; i < 4; ++i) q = fmaf(q, z, den[i]);
    return (p * c) / q;
}
"""

HEADER = "fsmc_controller.h"
SOURCE = "fsmc_controller.c"


@dataclasses.dataclass(frozen=True)
class Constants:
    """Everything `fsmc_step` needs, as per-axis (or per-coordinate) tuples of floats."""

    n: int
    dt: float
    controller: Controller
    force_loop: bool
    float32: bool
    values: dict  # name -> (tuple of n floats | float, unit, what)


def _c_literal(x: float, float32: bool) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write the non-finite constant {x!r} into C")
    if float32:
        s = np.format_float_scientific(np.float32(x), unique=True, trim="0", exp_digits=2)
        text = s + "f"
    else:
        text = repr(x)
        if "e" not in text and "." not in text:
            text += ".0"
    return f"({text})" if text.startswith("-") else text


class _Writer:
    """C text in one precision: literals, math functions, the map products."""

    def __init__(self, k: Constants):
        self.k = k
        self.real = "float" if k.float32 else "double"
        self.fn = (lambda name: FLOAT_FUNCTIONS.get(name, name + "f")) if k.float32 else (lambda name: name)

    def lit(self, x: float) -> str:
        return _c_literal(x, self.k.float32)

    # A product and the sum that uses it. Double: the two roundings C's expression has (the
    # Makefile's -ffp-contract=off keeps them). Float: one fused multiply-add, where the
    # float32 simulation computes one (XLA:CPU on a host with FMA: LLVM contracts a product
    # into the sum or difference that uses it). An open-loop replay integrates every rounding
    # difference (the DOB's z and eq. 8's previous control are integrators inside the
    # controller): without the fused forms the float code drifts from the float32 simulation
    # by up to 2e-5 of the force in 10,000 samples (eq. 8), with them by 1e-9 (the DOBs: from
    # 1e-5 to 1e-6). On a target without hardware FMA, fmaf is a slower library call.

    def mul_add(self, a: str, b: str, c: str) -> str:
        """``a * b + c``."""
        return f"fmaf({a}, {b}, {c})" if self.k.float32 else f"{a} * {b} + {c}"

    def add_mul(self, c: str, a: str, b: str) -> str:
        """``c + a * b``."""
        return f"fmaf({a}, {b}, {c})" if self.k.float32 else f"{c} + {a} * {b}"

    def sub_mul(self, c: str, a: str, b: str) -> str:
        """``c - a * b``."""
        return f"fmaf(-{a}, {b}, {c})" if self.k.float32 else f"{c} - {a} * {b}"

    def matvec(self, matrix, x: str) -> list[str]:
        """The rows of ``matrix @ x`` as C expressions over ``x[j]``: the simulator's sums in
        its order (`fsmc.model.function_map.matvec_rows`: unit coefficients as additions,
        zeros left out)."""
        rows = []
        fused = self.k.float32  # float: the products fused into the sums as the simulator does
        for row in matrix:
            acc = product = None  # product: (c, x) while acc is one bare product
            for j, c in enumerate(row):
                if c == 0.0:
                    continue
                e = f"{x}[{j}]"
                if acc is None:
                    acc = e if c == 1.0 else (f"(-{e})" if c == -1.0 else f"{self.lit(c)} * {e}")
                    product = (self.lit(c), e) if c not in (1.0, -1.0) else None
                    continue
                if fused and product is not None:
                    rest = e if c == 1.0 else (f"-{e}" if c == -1.0 else f"{self.lit(c)} * {e}")
                    acc = self.mul_add(product[0], product[1], rest)
                elif fused and c not in (1.0, -1.0):
                    acc = self.add_mul(acc, self.lit(c), e)
                elif c == 1.0:
                    acc = f"{acc} + {e}"
                elif c == -1.0:
                    acc = f"{acc} - {e}"
                else:
                    acc = f"{acc} + {self.lit(c)} * {e}"
                product = None
            rows.append(acc)
        return rows


def constants(plant: Plant, gains: Gains, controller: Controller, dt: float, *,
              force_loop: bool, f_ref, float32: bool) -> Constants:
    """The run's constants, computed by the simulator's own functions in the export's
    precision (``float32``: float32, else float64), so the literals are the simulator's
    values bit for bit."""
    import jax
    import jax.numpy as jnp

    from fsmc.model import sensor
    from fsmc.model.estimators import ESTIMATORS
    from fsmc.model.lanes import split
    from fsmc.model.smc import REACHING

    n = plant.n
    with jax.enable_x64(not float32):
        dtype = jnp.float32 if float32 else jnp.float64
        arr = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype)
        dt_a = arr(dt)
        gn = {f: split(arr(getattr(gains, f))) for f in Gains.specs()}
        est = ESTIMATORS[controller.estimator]
        filt = est.constants(gn["g"], dt_a, controller.dob_discretisation)
        reach = REACHING[controller.reaching].constants(gn, controller.smoothing)
        a_v = tuple(sensor.velocity_pole(g, dt_a) for g in gn["g_v"])
        to_floats = lambda lanes: tuple(float(np.asarray(v)) for v in lanes)
        per_axis = lambda f: to_floats(split(arr(getattr(plant, f))))
        roles = controller.roles_for(n)
        # a force coordinate has no position term (in eq. 3 and in eq. 6): its C is 0
        C = tuple(0.0 if r == "force" else v for v, r in zip(to_floats(gn["C"]), roles))
        values = {
            "MASS_NOMINAL": (per_axis("mass_nominal"), "kg", "nominal axis mass m_n"),
            "FORCE_LIMIT": (per_axis("force_limit"), "N", "actuator limit"),
            "A_V": (to_floats(a_v), "1", "velocity filter pole exp(-g_v dt)"),
            "C": (C, "1/s", "manifold position weight (eq. 3" +
                  ("; 0 on a force coordinate)" if "force" in roles else ")")),
            "Q": (to_floats(gn["Q"]), "1", "manifold velocity weight (eq. 3)"),
        }
        if controller.reaching == "linear":
            values["D"] = (to_floats(reach[0]), "1/s", "linear reaching gain (eq. 7)")
        else:
            rho, expo, eps2 = reach
            values["RHO"] = (to_floats(rho), "(m/s)^(1-alpha)/s", "power reaching gain")
            values["EXPO"] = (to_floats(expo), "1", "(alpha - 1)/2 of the power law")
            values["EPS2"] = (to_floats(eps2), "(m/s)^2", "smoothing^2 of the power law")
        if est.is_observer:
            values["OBS_A"] = (to_floats(filt.a), "1", "observer filter pole exp(-g dt)")
            values["OBS_B"] = (to_floats(filt.b), "1", "1 - exp(-g dt)")
            values["OBS_L"] = (to_floats(filt.L), "rad/s",
                               f"observer velocity gain ({controller.dob_discretisation})")
        observer = controller.force_sensor == "observer"
        if force_loop:
            values["GAMMA"] = (to_floats(gn["Gamma"]), "m/(N s)", "compliance (eq. 13)")
            values["K_F"] = (to_floats(gn["K_f"]), "m/(N s^2)", "force-loop integral gain (eq. 13)")
            fr = np.broadcast_to(np.asarray(f_ref, dtype=np.float64), (n,))
            values["F_REF0"] = (to_floats(split(arr(fr))), "N",
                                "function-space force reference at start")
            values["CONTACT_THRESHOLD"] = (float(np.asarray(arr(controller.contact_threshold))), "N",
                                           "summed measured force above which contact counts")
        if observer:
            values["GRAVITY_LOAD"] = (per_axis("gravity_load"), "N", "modelled gravity load")
            values["VISCOUS"] = (per_axis("viscous"), "N s/m", "modelled viscous friction")
            values["COULOMB"] = (per_axis("coulomb"), "N", "modelled Coulomb friction")
            values["V_S"] = (float(np.asarray(arr(plant.v_s))), "m/s", "Coulomb tanh smoothing")
        dt_value = float(np.asarray(dt_a))
    for name, (value, unit, what) in values.items():  # a derived constant out of range, named
        vals = value if isinstance(value, tuple) else (value,)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(
                f"fsmc.export: the constant {name} ({what}) is {list(vals)} [{unit}] in "
                f"{'float' if float32 else 'double'}: a gain or plant value it is computed "
                "from is out of range" + ("; export in double" if float32 else ""))
    return Constants(n, dt_value, controller, force_loop, float32,
                     values)


def _array_decl(w: _Writer, name: str, value, unit: str, what: str) -> str:
    if isinstance(value, tuple):
        body = ", ".join(w.lit(v) for v in value)
        return f"static const {w.real} {name}[FSMC_N] = {{{body}}}; /* [{unit}] {what} */"
    return f"static const {w.real} {name} = {w.lit(value)}; /* [{unit}] {what} */"


def _state_fields(k: Constants) -> list[tuple[str, str]]:
    est = k.controller.estimator
    fields = [("q_prev", "m, measured positions of the previous sample"),
              ("qd_meas", "m/s, filtered velocities of the previous sample (qd0 before the first)")]
    if est == "dob_function":
        fields.append(("z", "m/s^2, observer state per function coordinate"))
    elif est == "dob_robot":
        fields.append(("z", "N, observer state per axis"))
    elif est == "previous":
        fields += [("force_prev", "N, force applied over the previous sample (eq. 8)"),
                   ("sigma_prev", "sliding variable of the previous sample (eq. 8)")]
    if k.force_loop:
        fields += [("theta", "force-loop integral of eq. 13"),
                   ("f_ref", "N, function-space force reference (write it to change it)")]
    if k.controller.force_sensor == "observer":
        fields.append(("z_load", "the observer's filtered model of the known loads"))
    if _fifo(k.controller):
        fields.append(("fifo", "N, the commands not yet in force, oldest first (the delay)"))
    return fields


def _fifo(c: Controller) -> bool:
    """Whether the code keeps the commands in flight: a delay and an estimator that reads the
    command in force (without one the controller's output does not depend on them)."""
    return bool(c.delay) and c.estimator != "none"


def _field_decl(real: str, name: str) -> str:
    dims = "[FSMC_DELAY][FSMC_N]" if name == "fifo" else "[FSMC_N]"
    return f"{real} {name}{dims}"


def _signatures(real: str) -> tuple[str, str]:
    init = (f"void fsmc_init(fsmc_state *s, const {real} q_meas0[FSMC_N], "
            f"const {real} qd0[FSMC_N])")
    step = (f"void fsmc_step(fsmc_state *s, const {real} q_meas[FSMC_N], "
            f"const {real} q_ref[FSMC_N],\n"
            f"               const {real} qd_ref[FSMC_N], const {real} qdd_ref[FSMC_N],\n"
            f"               const {real} f_meas[FSMC_N], {real} force[FSMC_N])")
    return init, step


def provenance(k: Constants, gains: Gains, source: str) -> list[str]:
    c = k.controller
    lines = [f"Generated by fsmc {__version__} (fsmc.export.c_controller); do not edit.",
             f"Source: {source or 'fsmc.export.c_controller (no study named)'}",
             f"Controller: estimator={c.estimator}, reaching={c.reaching}, "
             f"saturation={c.saturation}, dob_discretisation={c.dob_discretisation}, "
             f"force_sensor={c.force_sensor}, force loop {'on' if k.force_loop else 'off'}"
             + (f", delay={c.delay} samples" if c.delay else "")
             + (f", roles={list(c.roles)}" if c.has_force_role else ""),
             f"Precision: {'float' if k.float32 else 'double'}; n = {k.n} axes; dt = {k.dt!r} s",
             "Gains:"]
    for f in Gains.specs():
        lines.append(f"  {f} = {[float(v) for v in np.asarray(getattr(gains, f))]}")
    return lines


DELAY_DOC = """#define FSMC_DELAY {d}        /* samples from a command's computation until the axes apply it */
/* The computation delay is the hardware's: fsmc_step returns the command computed from this
 * sample's measurements, to be sent at once; the axes apply it FSMC_DELAY samples later. The
 * controller keeps the commands still in flight, and its estimator uses the one in force. */
"""


def header_text(k: Constants, gains: Gains, source: str) -> str:
    w = _Writer(k)
    delay_define = DELAY_DOC.format(d=k.controller.delay) if k.controller.delay else ""
    init, step = _signatures(w.real)
    fields = "\n".join(f"    {_field_decl(w.real, name)}; /* {doc} */" for name, doc in _state_fields(k))
    prov = "\n".join(" * " + ln for ln in provenance(k, gains, source))
    return f"""/*
{prov}
 *
 * One sample of the function-space sliding-mode controller, exactly as the simulator runs
 * it. Call fsmc_init once with the first measured positions and the velocity estimate to
 * start from, then fsmc_step once per sample with that sample's measured positions and
 * references (axis space); it writes the axis forces [N] to apply over the sample.
 */
#ifndef FSMC_CONTROLLER_H
#define FSMC_CONTROLLER_H

#define FSMC_N {k.n}            /* axes */
#define FSMC_DT {w.lit(k.dt)}          /* s */
{delay_define}
typedef struct {{
{fields}
    int started; /* 0 until the first fsmc_step after fsmc_init */
}} fsmc_state;

#ifdef __cplusplus
extern "C" {{            /* callable from C++ (an EtherCAT master, a ROS node) */
#endif
{init};
{step};
#ifdef __cplusplus
}}
#endif

#endif /* FSMC_CONTROLLER_H */
"""


def source_text(k: Constants, gains: Gains, source: str) -> str:
    w = _Writer(k)
    c = k.controller
    est = c.estimator
    observer = c.force_sensor == "observer"
    R, lit, fn = w.real, w.lit, w.fn
    one, zero = lit(1.0), lit(0.0)
    init_sig, step_sig = _signatures(R)
    decls = "\n".join(_array_decl(w, name, *v) for name, v in k.values.items())
    if c.has_force_role:
        flags = ", ".join("1" if r == "force" else "0" for r in c.roles_for(k.n))
        decls += (f"\nstatic const int FORCE_ROLE[FSMC_N] = {{{flags}}}; /* 1: the coordinate's "
                  "role is force (its loop runs at every sample) */")

    def mapping(name: str, matrix, what: str) -> str:
        rows = "\n".join(f"    y[{i}] = {e};" for i, e in enumerate(w.matvec(matrix, "x")))
        return f"/* {what} */\nstatic void {name}(const {R} x[FSMC_N], {R} y[FSMC_N])\n{{\n{rows}\n}}\n"

    fm = c.function_map
    maps = mapping("map_to_function", fm.matrix, "y = J x: axis space to function space") + "\n"
    maps += mapping("map_to_axes", fm.inverse_matrix, "y = inv(J) x: function space back to the axes")

    # fsmc_init
    init = ["    int i, j;" if _fifo(c) else "    int i;", "    for (i = 0; i < FSMC_N; ++i) {",
            "        s->q_prev[i] = q_meas0[i];", "        s->qd_meas[i] = qd0[i];"]
    if est == "previous":
        init += [f"        s->force_prev[i] = {zero};", f"        s->sigma_prev[i] = {zero};"]
    if est == "dob_robot":
        init.append("        s->z[i] = OBS_L[i] * (MASS_NOMINAL[i] * qd0[i]);")
    if k.force_loop:
        init += [f"        s->theta[i] = {zero};", "        s->f_ref[i] = F_REF0[i];"]
    if observer:
        init.append(f"        s->z_load[i] = {zero};")
    if _fifo(c):
        init.append(f"        for (j = 0; j < FSMC_DELAY; ++j) s->fifo[j][i] = {zero};")
    init.append("    }")
    if est == "dob_function":
        init += ["    {", f"        {R} phid0[FSMC_N];", "        map_to_function(qd0, phid0);",
                 "        for (i = 0; i < FSMC_N; ++i) s->z[i] = OBS_L[i] * phid0[i];", "    }"]
    init.append("    s->started = 0;")

    power_gain = f"RHO[i] * {fn('pow')}({w.mul_add('sigma[i]', 'sigma[i]', 'EPS2[i]')}, EXPO[i])"
    L = []  # fsmc_step body (its arrays are declared below, those it uses)
    a = L.append
    if k.force_loop:
        a(f"    {R} total;")
        a("    int in_contact;")
    a("    int i, j;" if _fifo(c) else "    int i;")
    if not k.force_loop or observer:
        a("    (void)f_meas;")
    a("")
    a("    /* the velocity estimate: filtered backward difference of the measured positions */")
    a("    for (i = 0; i < FSMC_N; ++i)")
    a("        qd[i] = !s->started ? s->qd_meas[i]")
    a("                : " + w.mul_add("A_V[i]", "s->qd_meas[i]",
                                    f"({one} - A_V[i]) * (q_meas[i] - s->q_prev[i]) / FSMC_DT") + ";")
    a("    map_to_function(qd, phid);")
    a("")
    if est == "dob_function":
        a("    /* disturbance estimate of the observer in function space */")
        a("    for (i = 0; i < FSMC_N; ++i) d_phi[i] = " + w.sub_mul("s->z[i]", "OBS_L[i]", "phid[i]") + ";")
    elif est == "dob_robot":
        a("    /* disturbance estimate of the observer on each axis, then in function space */")
        a("    for (i = 0; i < FSMC_N; ++i) {")
        a("        mom[i] = OBS_L[i] * (MASS_NOMINAL[i] * qd[i]);")
        a("        d_axes[i] = s->z[i] - mom[i];")
        a("        t[i] = d_axes[i] / MASS_NOMINAL[i];")
        a("    }")
        a("    map_to_function(t, d_phi);")
    if k.force_loop:
        a("")
        a("    /* the force loop (eq. 13): measured force, contact switch, theta */")
        if observer:
            a("    /* reaction-force observer: the DOB estimate less the filtered load model */")
            if est == "dob_function":
                a("    for (i = 0; i < FSMC_N; ++i) t[i] = d_phi[i] - s->z_load[i];")
                a("    map_to_axes(t, x);")
                a("    for (i = 0; i < FSMC_N; ++i) f_m[i] = MASS_NOMINAL[i] * x[i];")
            else:
                a("    for (i = 0; i < FSMC_N; ++i) f_m[i] = d_axes[i] - s->z_load[i];")
        else:
            a("    for (i = 0; i < FSMC_N; ++i) f_m[i] = f_meas[i];")
        a("    total = f_m[0];")
        a("    for (i = 1; i < FSMC_N; ++i) total = total + f_m[i];")
        a("    in_contact = total > CONTACT_THRESHOLD;")
        a("    map_to_function(f_m, f_phi);")
        a("    for (i = 0; i < FSMC_N; ++i) {")
        theta = w.add_mul("s->theta[i]", "FSMC_DT * K_F[i]", "(s->f_ref[i] - f_phi[i])")
        if c.has_force_role:  # a force coordinate's loop runs at every sample
            a(f"        if (!in_contact && !FORCE_ROLE[i]) f_phi[i] = {zero};")
            a(f"        s->theta[i] = (in_contact || FORCE_ROLE[i]) ? {theta} : {zero};")
        else:
            a(f"        if (!in_contact) f_phi[i] = {zero};")
            a(f"        s->theta[i] = in_contact ? {theta} : {zero};")
        a("    }")
    a("")
    a("    /* sliding variable (eq. 3, 13), reaching law (eq. 7), desired acceleration (eq. 6) */")
    a("    map_to_function(q_meas, phi);")
    a("    map_to_function(q_ref, phi_ref);")
    a("    map_to_function(qd_ref, phid_ref);")
    if est != "previous":
        a("    map_to_function(qdd_ref, phidd_ref);")
    else:
        a("    (void)qdd_ref; /* eq. 8 needs no acceleration reference */")
    a("    for (i = 0; i < FSMC_N; ++i) {")
    a("        ed[i] = phid[i] - phid_ref[i];")
    a("        e[i] = phi[i] - phi_ref[i];")
    a("        sigma[i] = " + w.mul_add("C[i]", "e[i]", "Q[i] * ed[i]") + ";")
    if k.force_loop:
        a("        sigma[i] = " + w.add_mul("sigma[i] - s->theta[i]", "GAMMA[i]", "f_phi[i]") + ";")
    if est == "previous" and k.float32:
        pass  # eq. 8 fuses the reaching law into its increment below
    elif c.reaching == "linear":
        a("        psi[i] = D[i] * sigma[i];")
    else:
        a(f"        psi[i] = {power_gain} * sigma[i];")
    if est != "previous":  # eq. 8 corrects the previous control instead
        a("        phidd_des[i] = phidd_ref[i] - (" + w.mul_add("C[i]", "ed[i]", "psi[i]") + ") / Q[i];")
    a("    }")
    a("")
    a("    /* control in function space: equivalent-control estimate plus the desired acceleration */")
    if est in ("dob_function", "dob_robot"):
        a("    for (i = 0; i < FSMC_N; ++i) u[i] = phidd_des[i] + d_phi[i];")
    elif est == "previous":
        a("    /* eq. 8: the previous applied control corrected by the sliding-variable increment */")
        a("    for (i = 0; i < FSMC_N; ++i) t[i] = s->force_prev[i] / MASS_NOMINAL[i];")
        a("    map_to_function(t, x);")
        a("    for (i = 0; i < FSMC_N; ++i)")
        step = "(sigma[i] - (!s->started ? sigma[i] : s->sigma_prev[i])) / FSMC_DT"
        if k.float32:  # the simulator fuses psi's last product into this sum
            gain = "D[i]" if c.reaching == "linear" else power_gain
            a(f"        u[i] = x[i] - {w.add_mul(step, gain, 'sigma[i]')} / Q[i];")
        else:
            a(f"        u[i] = x[i] - ({step} + psi[i]) / Q[i];")
    else:
        a("    for (i = 0; i < FSMC_N; ++i) u[i] = phidd_des[i];")
    a("")
    a("    /* back to the axes, times the nominal mass, limited */")
    a("    map_to_axes(u, x);")
    a("    for (i = 0; i < FSMC_N; ++i) {")
    a(f"        {R} f = MASS_NOMINAL[i] * x[i];")
    if c.saturation == "smooth":
        a(f"        force[i] = FORCE_LIMIT[i] * {fn('tanh')}(f / FORCE_LIMIT[i]);")
    else:
        a("        force[i] = f < -FORCE_LIMIT[i] ? -FORCE_LIMIT[i] : (f > FORCE_LIMIT[i] ? FORCE_LIMIT[i] : f);")
    a("    }")
    applied = "force"
    if _fifo(c):
        applied = "applied"
        a("")
        a("    /* the computation delay: the command computed now is in force FSMC_DELAY samples")
        a("       later; the one in force now was computed FSMC_DELAY samples ago (zeros before) */")
        a("    for (i = 0; i < FSMC_N; ++i) {")
        a("        applied[i] = s->fifo[0][i];")
        a("        for (j = 0; j + 1 < FSMC_DELAY; ++j) s->fifo[j][i] = s->fifo[j + 1][i];")
        a("        s->fifo[FSMC_DELAY - 1][i] = force[i];")
        a("    }")
    a("")
    a("    /* the estimator's update (with the force in force) */" if _fifo(c) else
      "    /* the estimator's update */")
    if est == "dob_function":
        a(f"    for (i = 0; i < FSMC_N; ++i) t[i] = {applied}[i] / MASS_NOMINAL[i];")
        a("    map_to_function(t, x);")
        inner = w.add_mul("x[i]", "OBS_L[i]", "phid[i]")
        a("    for (i = 0; i < FSMC_N; ++i) s->z[i] = "
          + w.mul_add("OBS_A[i]", "s->z[i]", f"OBS_B[i] * ({inner})") + ";")
    elif est == "dob_robot":
        a("    for (i = 0; i < FSMC_N; ++i) s->z[i] = "
          + w.mul_add("OBS_A[i]", "s->z[i]", f"OBS_B[i] * ({applied}[i] + mom[i])") + ";")
    elif est == "previous":
        a("    for (i = 0; i < FSMC_N; ++i) {")
        a(f"        s->force_prev[i] = {applied}[i];")
        a("        s->sigma_prev[i] = sigma[i];")
        a("    }")
    if observer:
        a("    /* the modelled loads (gravity, friction at the estimated velocity), filtered */")
        a("    for (i = 0; i < FSMC_N; ++i)")
        load = w.add_mul(w.add_mul("GRAVITY_LOAD[i]", "VISCOUS[i]", "qd[i]"), "COULOMB[i]",
                         f"{fn('tanh')}(qd[i] / V_S)")
        a(f"        t[i] = {load};")
        if est == "dob_function":
            a("    for (i = 0; i < FSMC_N; ++i) t[i] = t[i] / MASS_NOMINAL[i];")
            a("    map_to_function(t, x);")
            a("    for (i = 0; i < FSMC_N; ++i) s->z_load[i] = "
              + w.mul_add("OBS_A[i]", "s->z_load[i]", "OBS_B[i] * x[i]") + ";")
        else:
            a("    for (i = 0; i < FSMC_N; ++i) s->z_load[i] = "
              + w.mul_add("OBS_A[i]", "s->z_load[i]", "OBS_B[i] * t[i]") + ";")
    a("")
    a("    for (i = 0; i < FSMC_N; ++i) {")
    a("        s->q_prev[i] = q_meas[i];")
    a("        s->qd_meas[i] = qd[i];")
    a("    }")
    a("    s->started = 1;")

    arrays = ("qd", "phid", "t", "u", "x", "phi", "phi_ref", "phid_ref", "phidd_ref", "e", "ed",
              "sigma", "psi", "phidd_des", "d_phi", "mom", "d_axes", "f_m", "f_phi", "applied")
    text = "\n".join(L)
    code = re.sub(r"/\*.*?\*/", "", text)
    used = [v for v in arrays if re.search(rf"(?<![\w>.]){v}\b", code)]
    L.insert(0, f"    {R} " + ", ".join(f"{v}[FSMC_N]" for v in used) + ";")
    prov = "\n".join(" * " + ln for ln in provenance(k, gains, source))
    body = "\n".join(L)
    init_body = "\n".join(init)
    return f"""/*
{prov}
 */
#include <math.h>

#include "{HEADER}"

/* The constants of the run (the simulator's values, bit for bit) */
{decls}
{FAST_TANH if k.float32 and "fsmc_tanhf(" in body else ""}
{maps}
{init_sig}
{{
{init_body}
}}

{step_sig}
{{
{body}
}}
"""
