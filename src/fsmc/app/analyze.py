"""``fsmc analyze``: the closed loop in the frequency domain, for every estimator, DOB
discretisation and gain set.

`run_analysis` linearises the loop (`fsmc.linearize`: the simulator's own step, at rest) for
each configuration and gain set and writes to ``out_dir``:

- ``analysis.json``: settings, and per gain set and configuration the continuous-equivalent
  poles, the number of pure delays, and per function coordinate the gain and phase margins,
  the peak sensitivity and the bandwidth (`fsmc.analysis.compare.summarise`); for each gain
  set the sampled-data poles of eq. 7 (closed form). Valid JSON: infinite margins (no
  crossover) and missing frequencies are ``null``;
- ``analysis.md``: the pole table and a margins table;
- per gain set: ``bode_S_<set>.png``, ``bode_T_<set>.png``, ``bode_disturbance_error_<set>.png``
  (magnitude and phase per coordinate, every configuration) and ``poles_<set>.png``.

Example:
    >>> fsmc.analyze.run_analysis("results/analyze", {"paper": fsmc.paper_gains()},
    ...                           fsmc.analysis.compare.exact_model(fsmc.paper_plant()))
"""

from __future__ import annotations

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

from fsmc.analysis import compare
from fsmc.analysis.linear import linearize
from fsmc.model.controller import Controller
from fsmc.model.gains import Gains, paper_gains
from fsmc.model.plant import Plant, paper_plant

DEFAULT_OUT = "results/analyze"
PAD_STATES = 18  # the largest loop of the four estimators (eq. 8 with the sensor model)
FIGURE_KINDS = {"S": "bode_S", "T": "bode_T", "disturbance_to_error": "bode_disturbance_error"}


def default_gain_sets() -> dict[str, Gains]:
    """The paper's gains and two fast sets (where the DOB's discretisation matters)."""
    return {"paper (C 30, D 50, g 500)": paper_gains(),
            "C 400, D 600, g 2200": paper_gains(C=400.0, D=600.0, g=2200.0),
            "C 400, D 600, g 2000": paper_gains(C=400.0, D=600.0, g=2000.0)}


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


def load_gains(path) -> dict[str, Gains]:
    """Gain sets from a JSON file: ``{"gains": {field: [3 values], ...}}`` (one set, named after
    the file), or the ``result.json`` of ``fsmc tune``, whose ``"gains"`` maps set names
    (``paper``, ``random_search``, ``tuned``) to such mappings. Missing fields take the
    paper's values; an unknown field or a bad value is a `ValueError` naming it."""
    path = Path(path)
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
            out[str(name)] = paper_gains(**{k: np.asarray(v, dtype=float) for k, v in fields.items()})
        except (TypeError, ValueError) as err:
            raise ValueError(f"--gains {path}: set {name!r}: {err}") from None
        for k in fields:
            v = np.asarray(getattr(out[str(name)], k))
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"--gains {path}: set {name!r} field {k!r} must be 3 finite "
                                 f"numbers, got {fields[k]!r}")
    return out


def _margins_table(records) -> str:
    head = ("| gain set | configuration | phase margin [deg] | gain margin, increase [dB] "
            "| gain margin, decrease [dB] | Ms | bandwidth [Hz] |")
    rows = [head, "|" + "---|" * 7]
    fmt = lambda v, p=1: "none" if v is None or not math.isfinite(v) else f"{v:.{p}f}"
    for gset, by_cfg in records.items():
        for cfg, r in by_cfg.items():
            c = 0  # the translation; the table in analysis.json has every coordinate
            rows.append(f"| {gset} | `{cfg}` | {fmt(float(r['phase_margin_deg'][c]))} | "
                        f"{fmt(float(r['gain_margin_increase_db'][c]))} | "
                        f"{fmt(float(r['gain_margin_decrease_db'][c]))} | "
                        f"{fmt(float(r['peak_sensitivity'][c]), 3)} | "
                        f"{fmt(float(r['bandwidth_hz'][c]))} |")
    return "\n".join(rows)


def run_analysis(out_dir=DEFAULT_OUT, gains_sets: Mapping[str, Gains] | None = None,
                 plant: Plant | None = None, controllers=None, progress: bool = True, *,
                 x64: bool = True, figures: bool = True) -> dict:
    """Linearise and analyse every (gain set, controller); write figures, ``analysis.json``
    and ``analysis.md`` to ``out_dir``; return what ``analysis.json`` holds (plus ``files``).

    ``gains_sets``: ``{name: Gains}`` (default `default_gain_sets`); ``plant`` (default the
    paper plant with the controller's own model, `fsmc.analysis.compare.exact_model`);
    ``controllers``: ``{label: Controller}`` or Controllers (default every estimator and DOB
    discretisation with an ideal sensor, `fsmc.analysis.compare.configurations`).
    """
    from fsmc.viz import analysis_plots as aplots  # matplotlib only where figures are drawn

    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sets = dict(default_gain_sets() if gains_sets is None else gains_sets)
    if not sets:
        raise ValueError("run_analysis needs at least one gain set")
    ctrls = _labelled(controllers)
    files: list[str] = []
    records: dict[str, dict[str, dict]] = {}
    eq7: dict[str, list] = {}
    with jax.enable_x64(x64):
        plant = compare.exact_model(paper_plant()) if plant is None else plant.replace()
        jobs = [(g, c) for g in sets for c in ctrls]
        bar = tqdm(jobs, desc="fsmc analyze", unit="config", disable=not progress)
        models = {g: {} for g in sets}
        for gname, cname in bar:  # the linearisations (one compilation per controller)
            bar.set_postfix_str(f"{gname}: {cname}")
            model = linearize(plant, sets[gname].replace(), controller=ctrls[cname])
            models[gname][cname] = model
            # padded to one size: one compiled analysis for every estimator
            records.setdefault(gname, {})[cname] = compare.summarise(
                model, pad_to=max(PAD_STATES, model.n_states))
        bar.close()
        for gname, gains in sets.items():
            dt = float(next(iter(models[gname].values())).dt)
            C, Q, D = (np.asarray(getattr(gains, k), dtype=float) for k in ("C", "Q", "D"))
            eq7[gname] = [compare.eq7_sampled_poles(C[c], Q[c], D[c], dt) for c in range(3)]
        if figures:
            for gname, by_cfg in models.items():
                s = slug(gname)
                for kind, stem in FIGURE_KINDS.items():
                    fig = aplots.bode_of(by_cfg, kind,
                                         title=f"{aplots.KINDS[kind][1]}: {gname}")
                    name = f"{stem}_{s}.png"
                    fig.savefig(out / name, dpi=100)
                    files.append(name)
                fig = aplots.pole_map_of(by_cfg, title=f"continuous-equivalent poles: {gname}")
                name = f"poles_{s}.png"
                fig.savefig(out / name, dpi=100)
                files.append(name)
    result = {
        "settings": {
            "plant": {k: np.asarray(getattr(plant, k)) for k in Plant.specs()},
            "gain_sets": {g: {k: np.asarray(getattr(v, k)) for k in Gains.specs()} for g, v in sets.items()},
            "controllers": {k: {"estimator": c.estimator, "dob_discretisation": c.dob_discretisation,
                                "reaching": c.reaching, "saturation": c.saturation,
                                "ideal_sensor": c.ideal_sensor} for k, c in ctrls.items()},
            "operating_point": "at rest on a zero reference; quantiser as identity",
            "dtype": "float64" if x64 else "float32", "jax": jax.__version__,
            "python": platform.python_version(),
        },
        "eq7_sampled_poles": eq7,
        "results": records,
    }
    (out / "analysis.json").write_text(json.dumps(compare.jsonable(result), indent=1,
                                                  allow_nan=False) + "\n")
    md = ["# Frequency-domain analysis", "",
          "Linearised at rest (the simulator's step, `fsmc.linearize`); poles are "
          "continuous equivalents log(z)/dt [1/s], each shown once with its multiplicity; "
          "'at z = 0' counts pure delays.", "",
          compare.pole_table_markdown({c: {g: records[g][c] for g in sets} for c in ctrls}), "",
          "Sampled-data poles of eq. 7 (no estimator, closed form, translation): " + "; ".join(
              f"{g}: {compare.format_poles(p[0])}" for g, p in eq7.items()), "",
          "## Margins of the translation's loop (loop-at-a-time, at the plant input)", "",
          _margins_table(records), ""]
    (out / "analysis.md").write_text("\n".join(md))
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
    p.add_argument("--gains", default=None, metavar="FILE",
                   help="JSON file with a 'gains' mapping {field: [3 values]}, or a tune job's "
                   "result.json (its paper, random_search and tuned sets); default: the paper "
                   "gains and C 400, D 600, g 2200 and 2000")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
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


def _run(args) -> int:
    st = None
    kind = args.plant or ("study" if args.study else "exact")
    try:
        sets = load_gains(args.gains) if args.gains else None
        if args.study is not None:
            from fsmc.studies import study as fstudy

            st = fstudy.load(args.study)
            if sets is None:
                sets = {f"start gains of {Path(args.study).stem}": st.gains0()}
        elif kind == "study":
            raise ValueError("--plant study needs a STUDY")
    except ValueError as err:
        args.parser.error(str(err))
    with jax.enable_x64(True):
        base = st.plant().replace() if st is not None else paper_plant()
        plant = compare.exact_model(base) if kind == "exact" else base.replace(quantum=0.0)
        ctrls = compare.configurations(ideal_sensor=(args.sensor == "ideal"))
        result = run_analysis(args.out, sets, plant, ctrls, progress=not args.no_progress)
    print(f"wrote {len(result['files'])} files to {args.out} in {result['wall_time_s']:.1f} s")
    return 0
