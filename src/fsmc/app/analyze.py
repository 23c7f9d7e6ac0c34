"""``fsmc analyze``: the closed loop in the frequency domain, for every estimator, DOB
discretisation and gain set.

`run_analysis` linearises the loop (`fsmc.linearize`: the simulator's own step, at rest) for
each configuration and gain set, for a machine of any n axes (n from the plant; the
coordinate and axis names of the study's machine where it has its own map), and writes to
``out_dir``:

- ``analysis.json``: settings, and per gain set and configuration the continuous-equivalent
  poles, the number of pure delays, and per function coordinate the gain and phase margins,
  the peak sensitivity and the bandwidth (`fsmc.analysis.compare.summarise`); for each gain
  set the sampled-data poles of eq. 7 per coordinate (closed form). Valid JSON: infinite
  margins (no crossover) and missing frequencies are ``null``;
- ``analysis.md``: the pole table and a margins table (a row per coordinate, coordinates with
  the same margins in one row);
- per gain set: ``bode_S_<set>.png``, ``bode_T_<set>.png``, ``bode_disturbance_error_<set>.png``
  (magnitude and phase per coordinate, every configuration) and ``poles_<set>.png``.

Example:
    >>> fsmc.analyze.run_analysis("results/analyze", {"paper": fsmc.paper_gains()},
    ...                           fsmc.analysis.compare.exact_model(fsmc.paper_plant()))
"""

from __future__ import annotations

from fsmc.app.args import file_path, out_dir

import dataclasses
import json
import math
import platform
import re
import time
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from fsmc._files import OutputDir
from fsmc.analysis import compare
from fsmc.analysis.linear import is_paper_map, linearize
from fsmc.model.controller import Controller
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import Gains
from fsmc.model.plant import AxisDynamics, Plant, paper_plant

DEFAULT_OUT = "results/analyze"
# States per axis of the largest loop of the four estimators (eq. 8 with the sensor model:
# q, qd, q_meas, qd_meas, F_prev, sigma_prev): every model is padded to 6 n states
PAD_STATES_PER_AXIS = 6
FIGURE_KINDS = {"S": "bode_S", "T": "bode_T", "disturbance_to_error": "bode_disturbance_error"}


def pad_states(n: int) -> int:
    """The number of states every model of an n-axis machine is padded to (one compiled
    analysis for every estimator)."""
    return PAD_STATES_PER_AXIS * int(n)


def default_gain_sets(n: int = 3) -> dict[str, Gains]:
    """The paper's gains and two fast sets (where the DOB's discretisation matters), for n
    coordinates (`fsmc.Gains.create`; n = 3: `fsmc.paper_gains`)."""
    return {"paper (C 30, D 50, g 500)": Gains.create(n),
            "C 400, D 600, g 2200": Gains.create(n, C=400.0, D=600.0, g=2200.0),
            "C 400, D 600, g 2000": Gains.create(n, C=400.0, D=600.0, g=2000.0)}


def slug(name: str) -> str:
    """A file-name fragment of a label: ``"C 400, D 600"`` -> ``"C400_D600"``."""
    s = re.sub(r"[^A-Za-z0-9]+", "_", name.replace(" ", "")).strip("_")
    return s or "gains"


def _labelled(controllers) -> dict[str, Controller]:
    if controllers is None:
        return compare.configurations()
    if isinstance(controllers, Mapping):
        return {str(k): v for k, v in controllers.items()}
    out = {}
    for c in controllers:
        out[compare.label(c)] = c
    return out


def _format_of(path: Path):
    """The ``"format"`` of a JSON file the package wrote (a saved result or gains), else None."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    f = data.get("format") if isinstance(data, Mapping) else None
    return f if isinstance(f, str) and f.startswith("fsmc.") else None


def load_gains(path, n: int = 3) -> dict[str, Gains]:
    """Gain sets of n coordinates: one set from a study or gains TOML or a file saved by
    `fsmc.TuneResult.save` or `fsmc.save_gains` (`fsmc.load_gains`, named after the file); or
    from a JSON file ``{"gains": {field: [n values], ...}}``
    (one set, named after the file; a number stands for n equal values), or the
    ``result.json`` of ``fsmc tune``, whose ``"gains"`` maps set names (``paper``,
    ``tuned`` and one per baseline it ran: ``random``, ``cmaes``, ``tpe``) to such mappings. Missing fields take the default values
    (`fsmc.Gains.create`, the paper's); an unknown field or a bad value is a `ValueError`
    naming it."""
    path = Path(path)
    if path.suffix.lower() == ".toml" or _format_of(path):
        # a study or gains TOML, a saved TuneResult or gains file: one set (`fsmc.load_gains`)
        from fsmc.tuning.result import load_gains as load_one

        try:
            return {path.stem: load_one(path, n)}
        except ValueError as err:
            raise ValueError(f"--gains {err}") from None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"--gains {path}: cannot read a JSON file ({err})") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("gains"), Mapping):
        raise ValueError(f"--gains {path}: expected a JSON object with a 'gains' mapping")
    g = data["gains"]
    sets = g if all(isinstance(v, Mapping) for v in g.values()) and g else {path.stem: g}
    out = {}
    for name, fields in sets.items():
        unknown = sorted(set(fields) - set(Gains.specs()))
        if unknown:
            raise ValueError(f"--gains {path}: set {name!r} has no gain {unknown[0]!r}; "
                             f"gains are {sorted(Gains.specs())}")
        try:
            out[str(name)] = Gains.create(n, **{k: np.asarray(v, dtype=float)
                                                for k, v in fields.items()})
        except (TypeError, ValueError) as err:
            raise ValueError(f"--gains {path}: set {name!r}: {err}") from None
        for k in fields:
            v = np.asarray(getattr(out[str(name)], k))
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise ValueError(f"--gains {path}: set {name!r} field {k!r} must be {n} finite "
                                 f"numbers, got {fields[k]!r}")
    return out


def _grouped(names, cells) -> list[tuple[str, object]]:
    """``[(names joined, cell), ...]``: the coordinates whose cells are equal, in one entry
    (in the order of their first appearance)."""
    groups: dict = {}
    for name, cell in zip(names, cells):
        groups.setdefault(cell, []).append(str(name))
    return [(", ".join(v), k) for k, v in groups.items()]


def _margins_table(records) -> str:
    head = ("| gain set | configuration | coordinates | phase margin [deg] "
            "| gain margin, increase [dB] | gain margin, decrease [dB] | Ms | bandwidth [Hz] |")
    rows = [head, "|" + "---|" * 8]
    fmt = lambda v, p=1: "none" if v is None or not math.isfinite(v) else f"{v:.{p}f}"
    for gset, by_cfg in records.items():
        for cfg, r in by_cfg.items():
            cells = [(fmt(float(r["phase_margin_deg"][c])),
                      fmt(float(r["gain_margin_increase_db"][c])),
                      fmt(float(r["gain_margin_decrease_db"][c])),
                      fmt(float(r["peak_sensitivity"][c]), 3), fmt(float(r["bandwidth_hz"][c])))
                     for c in range(len(r["coordinates"]))]
            for names, cell in _grouped(r["coordinates"], cells):
                rows.append(f"| {gset} | `{cfg}` | {names} | " + " | ".join(cell) + " |")
    return "\n".join(rows)


def _eq7_text(eq7, coordinates) -> str:
    parts = []
    for g, poles in eq7.items():
        groups = _grouped(coordinates, [compare.format_poles(p) for p in poles])
        parts.append(f"{g}: " + "; ".join(f"{text} ({names})" for names, text in groups))
    return "; ".join(parts)


def run_analysis(out_dir=DEFAULT_OUT, gains_sets: Mapping[str, Gains] | None = None,
                 plant: Plant | None = None, controllers=None, progress: bool = True, *,
                 x64: bool = True, figures: bool = True, function_map: FunctionMap | None = None,
                 coordinates=None, axes=None, scenario=None) -> dict:
    """Linearise and analyse every (gain set, controller); write figures, ``analysis.json``
    and ``analysis.md`` to ``out_dir``; return what ``analysis.json`` holds (plus ``files``).

    ``plant`` (default the paper plant with the controller's own model,
    `fsmc.analysis.compare.exact_model`): a machine of n axes (``plant.n``);
    ``gains_sets``: ``{name: Gains}`` of n coordinates (default `default_gain_sets` of n);
    ``controllers``: ``{label: Controller}`` or Controllers (default every estimator and DOB
    discretisation with an ideal sensor, `fsmc.analysis.compare.configurations`, with
    ``function_map``: default the paper's eq. 26 for n = 3, the identity for other n).
    ``coordinates``, ``axes``: n names each for the models' signals and the figures
    (default `fsmc.analysis.coordinate_names`, `fsmc.analysis.axis_names`). ``scenario``:
    its sample time and RK4 substeps are the loop's (default 1e-4 s, 1; `fsmc.linearize`).
    The folder is an `fsmc._files.OutputDir`: locked, every file written atomically, a link
    or a file in its place refused.
    """
    from fsmc.viz import analysis_plots as aplots  # matplotlib only where figures are drawn

    start = time.perf_counter()
    with OutputDir(out_dir, ()) as out:
        return _analyse(out, gains_sets, plant, controllers, progress, x64, figures,
                        function_map, coordinates, axes, scenario, start, aplots)


def _analyse(out, gains_sets, plant, controllers, progress, x64, figures, function_map,
             coordinates, axes, scenario, start, aplots) -> dict:
    files: list[str] = []
    records: dict[str, dict[str, dict]] = {}
    eq7: dict[str, list] = {}
    with jax.enable_x64(x64):
        plant = compare.exact_model(paper_plant()) if plant is None else plant.replace()
        n = int(np.shape(plant.mass)[-1])
        sets = dict(default_gain_sets(n) if gains_sets is None else gains_sets)
        if not sets:
            raise ValueError("run_analysis needs at least one gain set")
        if controllers is None:
            fm = function_map
            if fm is None and Controller().function_map.n != n:
                fm = FunctionMap.identity(n)  # the default map (eq. 26) is for three legs
            ctrls = compare.configurations(**({} if fm is None else {"function_map": fm}))
        else:
            ctrls = _labelled(controllers)
        jobs = [(g, c) for g in sets for c in ctrls]
        bar = tqdm(jobs, desc="fsmc analyze", unit="config", disable=not progress)
        models = {g: {} for g in sets}
        for gname, cname in bar:  # the linearisations (one compilation per controller)
            bar.set_postfix_str(f"{gname}: {cname}")
            model = linearize(plant, sets[gname].replace(), controller=ctrls[cname],
                              scenario=scenario, coordinates=coordinates, axes=axes)
            models[gname][cname] = model
            # padded to one size: one compiled analysis for every estimator
            records.setdefault(gname, {})[cname] = compare.summarise(
                model, pad_to=max(pad_states(n), model.n_states))
        bar.close()
        first = next(iter(next(iter(models.values())).values()))
        coords, axis_names = first.coordinates, first.axes
        for gname, gains in sets.items():
            dt = float(next(iter(models[gname].values())).dt)
            eq7[gname] = list(compare.eq7_poles(gains, dt))  # per coordinate
        if figures:
            for gname, by_cfg in models.items():
                s = slug(gname)
                for kind, stem in FIGURE_KINDS.items():
                    fig = aplots.bode_of(by_cfg, kind,
                                         title=f"{aplots.KINDS[kind][1]}: {gname}")
                    name = f"{stem}_{s}.png"
                    out.save_figure(name, fig, dpi=100)
                    files.append(name)
                fig = aplots.pole_map_of(by_cfg, title=f"continuous-equivalent poles: {gname}")
                name = f"poles_{s}.png"
                out.save_figure(name, fig, dpi=100)
                files.append(name)
    result = {
        "settings": {
            "plant": {k: np.asarray(getattr(plant, k)) for k in Plant.specs()} | (
                {} if plant.dynamics is None else
                {k: np.asarray(getattr(plant, k)) for k in AxisDynamics.specs()
                 if getattr(plant.dynamics, k) is not None}),
            "gain_sets": {g: {k: np.asarray(getattr(v, k)) for k in Gains.specs()} for g, v in sets.items()},
            "controllers": {k: {"estimator": c.estimator, "dob_discretisation": c.dob_discretisation,
                                "reaching": c.reaching, "saturation": c.saturation,
                                "ideal_sensor": c.ideal_sensor, "delay": c.delay,
                                "sensor_location": c.sensor_location,
                                "roles": list(c.roles_for(n))} for k, c in ctrls.items()},
            "dt": float(first.dt), "n_sub": 1 if scenario is None else int(scenario.n_sub),
            "n": n, "coordinates": list(coords), "axes": list(axis_names),
            "operating_point": "at rest on a zero reference; quantiser as identity",
            "dtype": "float64" if x64 else "float32", "jax": jax.__version__,
            "python": platform.python_version(),
        },
        "eq7_sampled_poles": eq7,
        "results": records,
    }
    out.write_text("analysis.json", json.dumps(compare.jsonable(result), indent=1,
                                               allow_nan=False) + "\n")
    md = ["# Frequency-domain analysis", "",
          "Linearised at rest (the simulator's step, `fsmc.linearize`); poles are "
          "continuous equivalents log(z)/dt [1/s], each shown once with its multiplicity; "
          "'at z = 0' counts pure delays.", "",
          compare.pole_table_markdown({c: {g: records[g][c] for g in sets} for c in ctrls}), "",
          "Sampled-data poles of eq. 7 (no estimator, no computation delay, closed form, "
          "per coordinate): "
          + _eq7_text(eq7, coords), "",
          "## Margins of each coordinate's loop (loop-at-a-time, at the plant input)", "",
          _margins_table(records), "",
          "## Robustness of the multivariable loop (at the plant input, all channels)", "",
          "Disk margins after Seiler, Packard and Gahinet (2020), skew 0: loop at a time (one "
          "input channel perturbed, the others closed) and multiloop (every channel at once); "
          "the multiloop margin's disk-based gain and phase margins; the peaks of the largest "
          "singular value of S and T; the delay margin (extra delay at the plant input, every "
          "channel).", "",
          compare.robustness_table_markdown(records), ""]
    out.write_text("analysis.md", "\n".join(md))
    files += ["analysis.json", "analysis.md"]
    result = compare.jsonable(result)
    result["files"] = files
    result["wall_time_s"] = time.perf_counter() - start
    return result


def add_parser(subparsers) -> None:
    """Register ``fsmc analyze [STUDY] [--gains FILE] [--out DIR]``."""
    p = subparsers.add_parser(
        "analyze",
        help="frequency-domain analysis: poles, margins, Ms, bandwidth; Bode and pole figures",
        description="Linearise the closed loop (the simulator's own step, at rest, ideal "
        "sensor, exact model unless --plant paper) for every estimator and DOB "
        "discretisation and each gain set; write analysis.json, analysis.md and figures.",
    )
    p.add_argument("study", nargs="?", default=None, metavar="STUDY",
                   help="a study (TOML) whose plant and start gains to analyse (with --plant "
                   "study, the default when a study is given)")
    p.add_argument("--gains", type=file_path, default=None, metavar="FILE",
                   help="gains file: a study or gains TOML, a saved result or gains JSON, a "
                   "JSON file with a 'gains' mapping {field: [n values]}, or a tune job's "
                   "result.json (its paper and tuned sets and one per baseline it ran: random, cmaes, tpe); default: the paper "
                   "gains and C 400, D 600, g 2200 and 2000")
    p.add_argument("--out", type=out_dir, default=DEFAULT_OUT, metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--plant", choices=("exact", "paper", "study"), default=None,
                   help="'exact': the controller's own model (mass = nominal, no friction or "
                   "gravity); 'paper': the paper plant, Coulomb friction linearised at rest; "
                   "'study': the study's plant (default: 'study' with a study, else 'exact')")
    p.add_argument("--sensor", choices=("ideal", "filtered"), default="ideal",
                   help="'ideal': true positions and velocities; 'filtered': the sensor model "
                   "(velocity filter g_v; the quantiser as identity) (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run, parser=p)


def _names_of(source, attribute: str):
    """``source.<attribute>`` (a method or a sequence of names) as a tuple, or None."""
    value = getattr(source, attribute, None)
    if callable(value):
        value = value()
    if value is None or isinstance(value, str):
        return None
    return tuple(getattr(v, "name", v) for v in value)


def study_system(st) -> tuple[FunctionMap | None, tuple | None, tuple | None]:
    """``(function_map, coordinates, axes)`` of a study for the analysis: its controller's
    map, and the coordinate and axis names of the system it describes (its machine,
    ``Study.machine()``, or names that the map carries, where either has them) unless the map
    is the paper's eq. 26, whose loops keep the names ``z``, ``AM3``, ``BM2``. None: the
    defaults (`fsmc.analysis.coordinate_names`, `fsmc.analysis.axis_names`)."""
    if st is None:
        return None, None, None
    fm = st.controller().function_map
    if is_paper_map(fm):
        return fm, None, None
    machine = getattr(st, "machine", None)
    if callable(machine):
        machine = machine()
    coords = axes = None
    for source in (machine, fm):
        if source is None:
            continue
        coords = coords or _names_of(source, "coordinate_names")
        axes = axes or _names_of(source, "axis_names")
    return fm, coords, axes


def _run(args) -> int:
    st = None
    kind = args.plant or ("study" if args.study else "exact")
    try:
        if args.study is not None:
            from fsmc.studies import study as fstudy

            with jax.enable_x64(True):  # the study's numbers as written (the analysis is float64)
                st = fstudy.load(args.study)
        elif kind == "study":
            raise ValueError("--plant study needs a STUDY")
        n = int(np.shape((st.plant() if st is not None else paper_plant()).mass)[-1])
        sets = load_gains(args.gains, n) if args.gains else None
        if sets is None and st is not None:
            sets = {f"start gains of {Path(args.study).stem}": st.gains0()}
        from fsmc.rollout.validate import check_gains

        for label, g in (sets or {}).items():  # every value, before the output folder exists
            try:
                check_gains(g, n=n)
            except ValueError as err:
                raise ValueError(f"gain set {label!r}: {err}") from None
    except ValueError as err:
        args.parser.error(str(err))
    fm, coords, axes = study_system(st)
    with jax.enable_x64(True):
        base = st.plant().replace() if st is not None else paper_plant()
        plant = compare.exact_model(base) if kind == "exact" else base.replace(quantum=0.0)
        fields = {"ideal_sensor": args.sensor == "ideal"}
        if st is not None:  # the study's controller (delay, sensor side, reaching law, roles,
            # ...) for every estimator and DOB form the analysis compares
            own = st.controller()
            fields = {**{f.name: getattr(own, f.name) for f in dataclasses.fields(own)
                         if f.name not in ("estimator", "dob_discretisation")}, **fields}
        if fm is not None:
            fields["function_map"] = fm
        ctrls = compare.configurations(**fields)
        try:
            result = run_analysis(args.out, sets, plant, ctrls, progress=not args.no_progress,
                                  coordinates=coords, axes=axes,
                                  scenario=None if st is None else st.scenario())
        except ValueError as err:  # an unusable --out (fsmc._files.OutputError), a full disk
            args.parser.error(str(err))
    print(f"wrote {len(result['files'])} files to {args.out} in {result['wall_time_s']:.1f} s")
    return 0
