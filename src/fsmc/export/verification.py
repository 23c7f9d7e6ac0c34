"""`verify`: compile the exported controller and replay a simulated run through it.

The run is simulated in the export's precision (float64 for ``double``, float32 for
``float``); its measured positions, references, measured interaction forces and first
velocity estimate go to ``trajectory.csv`` in the export's folder (the record columns of
`fsmc.export.harness.COLUMNS`, and the simulator's forces ``F1..Fn``); the replay program,
built with the system's C compiler and the Makefile's flags (and, with ``sanitize``, the
address and undefined-behaviour sanitizers), writes ``forces.csv``; the two force histories
are compared sample by sample. Everything is written inside the export's folder. With a
computation delay of d samples the C returns each command as it computes it, and the
simulator's force is the command in force: the C's sample k is compared with the
simulator's k + d (N - d samples).
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import secrets
import shlex
import shutil
import subprocess

import numpy as np

from fsmc.export import c_code, harness

TOLERANCE = {"double": 1e-12, "float": 1e-5}  # max relative force error of a passing replay
VERIFY_FILES = ("trajectory.csv", "forces.csv", "replay")
SANITIZE = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g")


@dataclasses.dataclass(frozen=True)
class Verification:
    """What a replay of a simulated run through the compiled controller found.

    ``max_rel_error``: per axis, the largest force difference over the run divided by the
    largest force of that axis (absolute where an axis never pushes), the largest over the
    axes; ``ok`` when it is at most ``tolerance``. ``ns_per_step``: `fsmc_step`'s time per
    call on this machine (None when not timed). ``warnings``: the compiler's messages (empty
    when it had none).
    """

    samples: int
    n: int
    precision: str
    max_abs_error: float  # N
    max_rel_error: float
    tolerance: float
    ok: bool
    ns_per_step: float | None
    compiler: str
    warnings: str
    sanitize: bool
    code_bytes: int

    def __str__(self) -> str:
        t = f", fsmc_step {self.ns_per_step:.0f} ns" if self.ns_per_step is not None else ""
        return (f"{'OK' if self.ok else 'FAILED'}: {self.samples} samples x {self.n} axes "
                f"({self.precision}), max |dF| {self.max_abs_error:.3g} N, relative "
                f"{self.max_rel_error:.3g} (tolerance {self.tolerance:g}){t}; code "
                f"{self.code_bytes} bytes" + (f"; compiler said:\n{self.warnings}" if self.warnings else ""))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def find_compiler(cc: str | None = None) -> list[str]:
    """The C compiler's command (a list, e.g. ``["ccache", "gcc"]``): ``cc``, else $CC, else
    the first of cc, gcc, clang on the PATH. `ValueError` when there is none."""
    given = [("cc=", cc)] if cc else []
    if os.environ.get("CC"):
        given.append(("$CC", os.environ["CC"]))
    for where, text in given:
        words = shlex.split(text)
        if not words or shutil.which(words[0]) is None:
            raise ValueError(f"fsmc.export.verify: the C compiler {text!r} ({where}) is not found")
        return [shutil.which(words[0])] + words[1:]
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return [shutil.which(name)]
    raise ValueError("fsmc.export.verify: no C compiler found (cc, gcc or clang on the PATH, "
                     "or $CC); install one or give one (cc=, fsmc export --cc)")


def _columns(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i + 1}" for i in range(n)]


def _relative(err: np.ndarray, ref: np.ndarray) -> float:
    scale = np.max(np.abs(ref), axis=0)
    per_axis = np.where(scale > 0, np.max(err, axis=0) / np.where(scale > 0, scale, 1.0),
                        np.max(err, axis=0))
    return float(np.max(per_axis))


def verify(export, scenario, *, key=None, environment=None, cc: str | None = None,
           sanitize: bool = False, timing: bool = True, tolerance: float | None = None):
    """Replay ``scenario``, simulated with the export's plant, gains and controller (``key``
    draws its disturbance and sensor noise, default ``jax.random.key(0)``; ``environment``
    the surface it may touch), through the compiled controller; returns a `Verification`.

    A scenario whose sample time or number of axes differs from the export's, an environment
    with an export that has no force loop, or a run that diverges is a `ValueError`.
    """
    import jax

    from fsmc._files import OutputDir
    from fsmc.rollout.simulation import simulate

    n = export.n
    if int(scenario.n) != n:
        raise ValueError(f"fsmc.export.verify: the scenario has n = {scenario.n} axes, the "
                         f"export {n}")
    dt = np.asarray(scenario.dt)
    same = float(dt) == export.dt or (dt.dtype == np.float32 and dt == np.float32(export.dt))
    if not same:
        raise ValueError(f"fsmc.export.verify: the scenario's dt = {float(dt)!r} s differs from "
                         f"the export's {export.dt!r} s")
    scenario = scenario.replace(dt=np.asarray(export.dt))  # a float32 copy of it: the export's
    for name, text in export.texts().items():
        path = export.out_dir / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            raise ValueError(f"fsmc.export.verify: {path} is not what this export wrote (edited, "
                             "removed, or another export into the folder); export again")
    if environment is not None and not export.force_loop:
        raise ValueError("fsmc.export.verify: the simulator runs eq. 13's force loop with an "
                         "environment; export with force_loop=True to verify a run in contact")
    precision = "float" if export.float32 else "double"
    tol = TOLERANCE[precision] if tolerance is None else float(tolerance)
    compiler = find_compiler(cc)
    with jax.enable_x64(not export.float32):
        dtype = np.float32 if export.float32 else np.float64
        cast = lambda rec: jax.tree_util.tree_map(
            lambda a: np.asarray(a, dtype) if np.issubdtype(np.asarray(a).dtype, np.floating) else a, rec)
        traj = simulate(cast(export.plant), cast(export.gains), cast(scenario),
                        controller=export.controller, key=jax.random.key(0) if key is None else key,
                        environment=None if environment is None else cast(environment))
        traj = jax.tree_util.tree_map(np.asarray, traj)
    if bool(traj.invalid):
        raise ValueError("fsmc.export.verify: the simulation flagged an invalid input value")
    if bool(traj.diverged):
        raise ValueError("fsmc.export.verify: the simulated run diverged (the simulator freezes "
                         "it); verify on a run that stays bounded")

    wide = lambda a: np.asarray(a, np.float64)
    blocks = {"q": traj.q_meas, "q_ref": np.asarray(scenario.q_ref), "qd_ref": np.asarray(scenario.qd_ref),
              "qdd_ref": np.asarray(scenario.qdd_ref), "f_meas": traj.f_env}
    if export.force_loop:
        blocks["f_ref"] = np.asarray(scenario.f_ref)
    blocks["qd_meas"] = traj.qd_meas
    blocks["F"] = traj.force
    # the references as the simulator saw them (cast to its precision)
    for name in ("q_ref", "qd_ref", "qdd_ref", "f_ref"):
        if name in blocks:
            blocks[name] = np.asarray(blocks[name], dtype)
    header = ["t"] + [c for name in blocks for c in _columns(name, n)]
    table = np.column_stack([wide(traj.t)] + [wide(v) for v in blocks.values()])

    with OutputDir(export.out_dir, VERIFY_FILES) as out:
        buf = io.StringIO()
        np.savetxt(buf, table, fmt="%.17g", delimiter=",", header=",".join(header), comments="")
        out.write_text("trajectory.csv", buf.getvalue())
        folder = out.path
        tmp = f".fsmc-tmp-replay-{secrets.token_hex(6)}"
        cmd = [*compiler, *harness.FLAGS, *(SANITIZE if sanitize else ()), "-o", tmp,
               harness.REPLAY, c_code.SOURCE, "-lm"]
        built = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
        if built.returncode != 0:
            raise RuntimeError(f"fsmc.export.verify: the C compiler failed ({' '.join(cmd)}):\n"
                               f"{built.stderr}")
        os.replace(folder / tmp, folder / "replay")
        written = f".fsmc-tmp-forces-{secrets.token_hex(6)}.csv"  # renamed over forces.csv
        run = [os.path.join(".", "replay"), "trajectory.csv", written]
        if not timing or sanitize:
            run.append("--no-timing")
        env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=0",
                   UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
        ran = subprocess.run(run, cwd=folder, capture_output=True, text=True, env=env)
        if ran.returncode != 0:
            (folder / written).unlink(missing_ok=True)
            raise RuntimeError(f"fsmc.export.verify: the replay failed (exit {ran.returncode}):\n"
                               f"{ran.stderr}")
        os.replace(folder / written, folder / "forces.csv")
        forces = np.loadtxt(folder / "forces.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1:]
    ns = None
    m = re.search(r"fsmc_step: ([0-9.eE+-]+) ns per call", ran.stderr)
    if m:
        ns = float(m.group(1))
    sim = wide(traj.force)
    if forces.shape != sim.shape:
        raise RuntimeError(f"fsmc.export.verify: the replay wrote {forces.shape} forces, the "
                           f"simulator {sim.shape}")
    d = int(export.controller.delay)
    if d:  # the C returns the command it computes; the simulator's force is the one in force,
        # computed d samples earlier (its first d samples are the zeros before any command)
        forces, sim = forces[:len(forces) - d], sim[d:]
    err = np.abs(forces - sim)
    rel = _relative(err, sim)
    size = sum(export.code_size().values())
    return Verification(samples=int(sim.shape[0]), n=n, precision=precision,
                        max_abs_error=float(err.max()), max_rel_error=rel, tolerance=tol,
                        ok=bool(rel <= tol), ns_per_step=ns, compiler=" ".join([*compiler, *harness.FLAGS, *(SANITIZE if sanitize else ())]),
                        warnings=built.stderr.strip(), sanitize=bool(sanitize), code_bytes=size)
