"""Recorded signals: CSV and NPZ files with named columns, read and checked.

A record of a machine with n axes (n >= 1) holds samples at a constant sample time.
Columns (units in brackets):

    t                       s, sample times (optional; if given, equally spaced)
    q1 .. qn                m, measured axis positions         (or NPZ array q_meas (N, n))
    F1 .. Fn                N, applied axis forces             (or force (N, n))
    q_ref1 .. q_refn        m, axis position references        (or q_ref (N, n))
    qd_ref1 .. qd_refn      m/s                                 (or qd_ref (N, n))
    qdd_ref1 .. qdd_refn    m/s^2                               (or qdd_ref (N, n))
    f_dis1 .. f_disn        N, known disturbance per axis       (or f_dis (N, n))
    qd_meas1 .. qd_measn    m/s, the controller's velocity estimate (or qd_meas (N, n))
    f_meas1 .. f_measn      N, measured interaction forces      (or f_meas (N, n))
    f_ref1 .. f_refn        N, function-space force references  (or f_ref (N, n))

The last three are what a controller also logs (``fsmc export --verify`` writes them in its
``trajectory.csv``, a record of the simulated run); they are read and kept, and the
identification does not use them.

Per-axis signals come as n numbered columns ``1..n`` (CSV or NPZ) or one (N, n) NPZ array;
n is read from the columns present, and every signal of a record must have the same n (the
paper's machine: n = 3, ``q1, q2, q3``). A CSV file has one header row of names, then
numbers (comma separated; lines starting with ``#`` are comments). Every error names the
file, the column and, for a bad number, the row.

Example:
    >>> rec = fsmc.identification.records.read_record("run.csv")
    >>> rec["q_meas"].shape, rec["axes"], rec["dt"]      # (N, n), n, s
"""

from __future__ import annotations

import csv
import io
import math
import re
import zipfile
from pathlib import Path

import numpy as np

SIGNALS = {  # name -> (numbered column prefix, unit)
    "q_meas": ("q", "m"), "force": ("F", "N"), "q_ref": ("q_ref", "m"),
    "qd_ref": ("qd_ref", "m/s"), "qdd_ref": ("qdd_ref", "m/s^2"), "f_dis": ("f_dis", "N"),
    # what a controller also logs (the columns of `fsmc export --verify`'s trajectory.csv):
    # read and kept, not used by the identification
    "qd_meas": ("qd_meas", "m/s"), "f_meas": ("f_meas", "N"), "f_ref": ("f_ref", "N"),
}
MAX_BYTES = 1 << 30


def _columns_of_csv(path: Path, text: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The columns of a CSV record and, per sample, its line in the file (from 1, comment and
    blank lines counted: the row an error names is the line a user opens)."""
    kept = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
            if ln.strip() and not ln.lstrip().startswith("#")]
    if not kept:
        raise ValueError(f"{path}: no header row")
    lineno = np.array([i for i, _ in kept])
    rows = list(csv.reader(io.StringIO("\n".join(ln for _, ln in kept))))
    if len(rows) != len(kept):  # a quoted value across lines: number the rows as read
        lineno = np.arange(1, len(rows) + 1)
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise ValueError(f"{path}: column {dup[0]!r} appears twice in the header")
    cols = {h: np.empty(len(rows) - 1) for h in header}
    for k, row in enumerate(rows[1:]):
        r = int(lineno[k + 1])
        if len(row) != len(header):
            raise ValueError(f"{path}: row {r} has {len(row)} values, the header {len(header)}")
        for h, v in zip(header, row):
            try:
                x = float(v)
            except ValueError:
                raise ValueError(f"{path}: column {h!r}, row {r}: {v.strip()!r} is not a number") from None
            cols[h][k] = x
    return cols, lineno[1:]


def _columns_of_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable NPZ file ({err})") from None


def _where(rows, i: int) -> str:
    """Sample ``i`` as an error names it: the CSV file's row (its line), or the NPZ array's
    index."""
    return f"row {int(rows[i])}" if rows is not None else f"sample {i} (from 0)"


def _finite(path, name, x, rows=None) -> np.ndarray:
    if x.dtype.kind not in "fiu":
        raise ValueError(f"{path}: column {name!r} holds {x.dtype} values, not numbers")
    x = x.astype(float)
    bad = ~np.isfinite(x)
    if bad.any():
        r = int(np.argwhere(bad)[0][0])
        raise ValueError(f"{path}: column {name!r}, {_where(rows, r)}: "
                         f"{x.reshape(len(x), -1)[r].tolist()} is not finite")
    return x


def _numbered(cols, prefix: str) -> dict[int, str]:
    """The columns ``prefix1, prefix2, ...`` present: index -> column name (canonical
    numbers from 1 only: ``q0`` or ``q01`` is not one of them)."""
    pat = re.compile(re.escape(prefix) + r"([1-9][0-9]*)")
    out = {}
    for c in cols:
        m = pat.fullmatch(c)
        if m:
            out[int(m.group(1))] = c
    return out


def read_record(path, *, dt: float | None = None) -> dict:
    """The signals of a recorded run of a machine with n axes: ``{"dt", "n", "axes", name:
    (N, n) array for each signal present}``, with ``"n"`` the number of samples N and
    ``"axes"`` the number of axes n (read from the columns; every signal must agree).
    ``dt`` [s] is taken from the ``t`` column, or must be given without one."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"record {str(path)!r} does not exist or is not a file")
    if path.stat().st_size > MAX_BYTES:
        raise ValueError(f"record {path}: larger than {MAX_BYTES} bytes")
    if dt is not None and (isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating))
                           or not (math.isfinite(dt) and dt > 0)):
        raise ValueError(f"record {path}: dt must be a positive, finite number of seconds, got {dt!r}")
    rows = None
    if path.suffix.lower() == ".npz":
        cols = _columns_of_npz(path)
    elif path.suffix.lower() in (".csv", ".txt"):
        try:  # utf-8-sig: a byte-order mark (spreadsheets' "CSV UTF-8") is not part of the header
            text = path.read_text(encoding="utf-8-sig")
        except UnicodeDecodeError as err:
            raise ValueError(f"record {path}: not UTF-8 text (offset {err.start})") from None
        cols, rows = _columns_of_csv(path, text)
    else:
        raise ValueError(f"record {path}: unknown format {path.suffix!r}; use .csv or .npz")
    out: dict = {}
    used = set()
    groups: dict[str, int] = {}  # how each signal was given -> its number of axes
    for name, (prefix, _unit) in SIGNALS.items():
        have = _numbered(cols, prefix)
        if name in cols:
            a = _finite(path, name, np.asarray(cols[name]), rows)
            if a.ndim != 2 or a.shape[1] < 1:
                raise ValueError(f"{path}: array {name!r} must have shape (N, n), one column per "
                                 f"axis, got {a.shape}")
            out[name] = a
            used.add(name)
            groups[name] = a.shape[1]
        elif have:
            k = max(have)
            if len(have) != k:  # a gap: name the first missing column (within len(have) + 1)
                gap = next(i for i in range(1, k + 1) if i not in have)
                raise ValueError(f"{path}: column {prefix + str(gap)!r} is missing "
                                 f"({prefix}1..{prefix}{k} go together)")
            numbered = [have[i] for i in range(1, k + 1)]
            out[name] = np.stack([_finite(path, c, np.asarray(cols[c]).reshape(-1), rows) for c in numbered], 1)
            used.update(numbered)
            groups[f"{prefix}1..{prefix}{k}" if k > 1 else f"{prefix}1"] = k
    if len(set(groups.values())) > 1:
        listed = ", ".join(f"{g} ({k})" for g, k in groups.items())
        raise ValueError(f"{path}: the signals have different numbers of axes: {listed}; every "
                         "signal needs one column per axis")
    n = {name: a.shape[0] for name, a in out.items()}
    if "t" in cols:
        t = _finite(path, "t", np.asarray(cols["t"]).reshape(-1), rows)
        n["t"] = t.shape[0]
        used.add("t")
    if not out:
        raise ValueError(f"{path}: no known signal; columns are {sorted(cols)}, expected some of "
                         f"{', '.join(p + '1..' + p + 'n' for p, _ in SIGNALS.values())}")
    if len(set(n.values())) > 1:
        raise ValueError(f"{path}: columns have different lengths {n}")
    unknown = sorted(set(cols) - used)
    if unknown:
        raise ValueError(f"{path}: unknown column {unknown[0]!r}; known: t, "
                         + ", ".join(f"{p}1..{p}n or {k}" for k, (p, _) in SIGNALS.items()))
    count = next(iter(n.values()))
    if count < 3:
        raise ValueError(f"{path}: {count} rows; a record needs at least 3 samples")
    if "t" in cols:
        steps = np.diff(t)
        step = float(np.median(steps))
        if not step > 0:
            raise ValueError(f"{path}: column 't' must increase, got a step of {step!r} s")
        off = np.abs(steps - step) > 1e-6 * step
        if off.any():
            r = int(np.argmax(off))
            raise ValueError(f"{path}: column 't', {_where(rows, r + 1)}: sample times must be equally "
                             f"spaced ({steps[r]!r} s against {step!r} s)")
        if dt is not None and not math.isclose(dt, step, rel_tol=1e-6):
            raise ValueError(f"{path}: column 't' gives dt = {step!r} s, but dt = {dt!r} was asked")
        dt = step
    if dt is None:
        raise ValueError(f"{path}: no column 't'; give the sample time dt")
    out["dt"], out["n"], out["axes"] = float(dt), int(count), int(next(iter(groups.values())))
    return out


def write_record(path, signals: dict, dt: float, *, fmt: str | None = None,
                 digits: int = 17) -> Path:
    """Write ``signals`` (name -> (N, n) arrays, names of `SIGNALS`, one n for all) with a
    ``t`` column as CSV or NPZ (by suffix); returns the path. For files inside a run's output
    folder use `fsmc._files.OutputDir` instead, which writes atomically."""
    path = Path(path)
    data = record_bytes(signals, dt, fmt or path.suffix.lower().lstrip("."), digits=digits)
    path.write_bytes(data)
    return path


def record_bytes(signals: dict, dt: float, fmt: str, *, digits: int = 17) -> bytes:
    """The bytes of a record file (CSV numbers with ``digits`` significant digits) of
    ``signals``: name -> (N, n) arrays, one N and one n for all."""
    unknown = sorted(set(signals) - set(SIGNALS))
    if unknown:
        raise ValueError(f"unknown signal {unknown[0]!r}; signals are {', '.join(SIGNALS)}")
    if not signals:
        raise ValueError("no signal to write")
    arrays = {k: np.asarray(v, float) for k, v in signals.items()}
    for k, a in arrays.items():
        if a.ndim != 2 or a.shape[1] < 1:
            raise ValueError(f"signal {k!r} must have shape (N, n), one column per axis, got {a.shape}")
    n = {k: a.shape[0] for k, a in arrays.items()}
    if len(set(n.values())) != 1:
        raise ValueError(f"signals have different lengths {n}")
    axes = {k: a.shape[1] for k, a in arrays.items()}
    if len(set(axes.values())) != 1:
        raise ValueError(f"signals have different numbers of axes {axes}")
    count = next(iter(n.values()))
    t = np.arange(count) * float(dt)
    if fmt == "npz":
        buf = io.BytesIO()
        np.savez(buf, t=t, **arrays)
        return buf.getvalue()
    if fmt not in ("csv", "txt"):
        raise ValueError(f"unknown record format {fmt!r}; use csv or npz")
    names = ["t"] + [f"{SIGNALS[k][0]}{i + 1}" for k, a in arrays.items() for i in range(a.shape[1])]
    cols = [t] + [a[:, i] for a in arrays.values() for i in range(a.shape[1])]
    k = next(iter(axes.values()))
    units = ", ".join(f"{SIGNALS[s][0]}1..{k} [{SIGNALS[s][1]}]" for s in arrays)
    lines = [f"# t [s], {units}", ",".join(names)]
    fmt_num = (lambda x: repr(float(x))) if digits >= 17 else (lambda x: f"{float(x):.{digits}g}")
    lines += [",".join(fmt_num(c[r]) for c in cols) for r in range(count)]
    return ("\n".join(lines) + "\n").encode()
