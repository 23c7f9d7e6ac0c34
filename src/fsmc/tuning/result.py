"""The outcome of a tuning run, and gains files: save and load them.

`TuneResult.save(path)` writes JSON (``"format": "fsmc.TuneResult/2"``, arrays as lists,
gains as ``{field: [n values]}``); `load_result` reads it back to an equal object.
`load_gains` reads gains from any file the project writes or reads: a saved result, the
``result.json`` of ``fsmc tune``, a study (its machine's start gains under its ``[gains]``
table, what ``fsmc tune`` starts from), a gains TOML (a ``[gains]`` table only), or a JSON or
TOML mapping ``{field: number or [n numbers]}``.

Example:
    >>> res.save("tuned.json")
    >>> fsmc.load_result("tuned.json").gains.C
    >>> gains = fsmc.load_gains("results/tune/paper/result.json")
"""

from __future__ import annotations

import contextvars
import dataclasses
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from fsmc.model.gains import DEFAULTS, Gains

PAPER_COORDINATES = 3  # n of a gains mapping whose values are all numbers (the paper's machine)

FORMAT = "fsmc.TuneResult/2"
GAINS_FORMAT = "fsmc.Gains/1"


@dataclasses.dataclass(frozen=True, eq=False)
class TuneResult:
    """What `fsmc.tune` (or another tuner of the project) found.

    gains: the tuned gains. history: the best training loss (log risk) so far after each
    batch of rollouts, at ``history_simulations`` simulations spent. gains_history: field ->
    (len(history), n) the incumbent gains at those points (CMA mean, gradient iterate).
    holdout_before / holdout_after: held-out mean metrics of ``gains0`` and of ``gains`` (and
    ``objective``, the risk-reduced objective; ``diverged``). simulations: rollouts spent
    (gradient rollouts count 3). selected: the candidate that won. stages: what each stage
    did (simulations spent by its end, and its own facts). warnings: what went wrong.
    """

    gains: Gains
    history: np.ndarray
    history_simulations: np.ndarray
    gains_history: dict[str, np.ndarray]
    holdout_before: dict[str, Any]
    holdout_after: dict[str, Any]
    simulations: int
    params: tuple[str, ...]
    selected: tuple
    stages: list = dataclasses.field(default_factory=list)
    warnings: tuple = ()

    def gains_dict(self) -> dict[str, list[float]]:
        return gains_dict(self.gains)

    def to_dict(self) -> dict:
        """A JSON-ready dict (`load_result` reads it back)."""
        out = {"format": FORMAT}
        for f in dataclasses.fields(self):
            out[f.name] = encode_value(getattr(self, f.name))
        return out

    def save(self, path) -> Path:
        """Write the result as JSON to ``path`` atomically (never through a link)."""
        from fsmc._files import atomic_write

        path = Path(path)
        data = (json.dumps(self.to_dict(), indent=1, allow_nan=True) + "\n").encode()
        atomic_write(path.parent, path.name, lambda f: f.write(data))
        return path

    def __eq__(self, other) -> bool:
        if not isinstance(other, TuneResult):
            return NotImplemented
        return _same(self.to_dict(), other.to_dict())


def encode_value(v):
    if isinstance(v, Gains):
        return {"__gains__": gains_dict(v)}
    if isinstance(v, np.ndarray) or hasattr(v, "shape"):
        a = np.asarray(v)
        return {"__array__": a.tolist(), "dtype": a.dtype.name, "shape": list(a.shape)}
    if isinstance(v, dict):
        return {str(k): encode_value(x) for k, x in v.items()}
    if isinstance(v, (tuple, list)):
        return [encode_value(x) for x in v]
    if isinstance(v, (np.integer, np.floating, np.bool_)):
        return v.item()
    return v


def decode_value(v, where: str):
    if isinstance(v, dict) and "__gains__" in v:
        return gains_from_mapping(v["__gains__"], where)
    if isinstance(v, dict) and "__array__" in v:
        try:
            a = np.asarray(v["__array__"], dtype=np.dtype(v.get("dtype", "float64")))
            return a.reshape(v.get("shape", a.shape))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: not an array ({err})") from None
    if isinstance(v, dict):
        return {k: decode_value(x, f"{where}.{k}") for k, x in v.items()}
    if isinstance(v, list):
        return [decode_value(x, where) for x in v]
    return v


def _same(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _read_json(path: Path):
    if not path.is_file():
        raise ValueError(f"{str(path)!r} does not exist or is not a file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a JSON file ({err})") from None


def load_result(path) -> TuneResult:
    """Read a `TuneResult` written by `TuneResult.save`."""
    path = Path(path)
    return result_from_dict(_read_json(path), str(path))


def result_from_dict(data, path: str = "result") -> TuneResult:
    """A `TuneResult` from its `TuneResult.to_dict` form, every field checked."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{path}: not a saved TuneResult (format {got!r}, expected {FORMAT!r})")
    names = [f.name for f in dataclasses.fields(TuneResult)]
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(f"{path}: field {missing[0]!r} is missing")
    kw = {n: decode_value(data[n], f"{path}: {n}") for n in names}
    kw["params"], kw["selected"] = tuple(kw["params"]), tuple(kw["selected"])
    kw["warnings"] = tuple(kw["warnings"])
    if not isinstance(kw["simulations"], int) or kw["simulations"] < 0:
        raise ValueError(f"{path}: simulations must be an integer >= 0, got {kw['simulations']!r}")
    for name in ("history", "history_simulations"):
        if not isinstance(kw[name], np.ndarray) or kw[name].ndim != 1:
            raise ValueError(f"{path}: {name} must be a 1-d array")
    if len(kw["history"]) != len(kw["history_simulations"]):
        raise ValueError(f"{path}: history and history_simulations differ in length")
    for name in ("holdout_before", "holdout_after"):
        if not isinstance(kw[name], dict) or not isinstance(kw[name].get("rms_error"), (int, float)):
            raise ValueError(f"{path}: {name} must be a mapping of held-out metrics")
    if not isinstance(kw["gains_history"], dict) or not all(
            isinstance(v, np.ndarray) for v in kw["gains_history"].values()):
        raise ValueError(f"{path}: gains_history must map gain fields to arrays")
    return TuneResult(**kw)


def gains_dict(gains: Gains) -> dict[str, list[float]]:
    """Every field of ``gains`` as a list of floats (JSON-ready)."""
    return {f: [float(v) for v in np.asarray(getattr(gains, f))] for f in gains.specs()}


def gains_from_mapping(mapping, where: str = "gains", n: int | None = None) -> Gains:
    """Gains from ``{field: number or [n numbers]}`` (missing fields keep the defaults of
    `fsmc.Gains.create`); n is ``n``, else the length of the lists (1 where every list has one
    entry), else 3 (the paper's coordinates, for numbers only); unknown fields and bad values
    are errors naming them."""
    if not isinstance(mapping, dict):
        raise ValueError(f"{where} must be a mapping of gain fields, got {type(mapping).__name__}")
    unknown = sorted(set(mapping) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"{where}: unknown gain field {unknown[0]!r}; fields are {sorted(DEFAULTS)}")
    from fsmc.rollout.validate import check_gains

    lengths = {k: len(v) for k, v in mapping.items() if isinstance(v, list) and len(v) != 1}
    if n is None:
        # lists of one entry beside longer ones broadcast; lists all of one entry are a
        # machine of one axis (as the package writes them: a list per field)
        ones = any(isinstance(v, list) and len(v) == 1 for v in mapping.values())
        n = next(iter(lengths.values()), 1 if ones else PAPER_COORDINATES)
    fields = {}
    for k, v in mapping.items():
        vals = v if isinstance(v, list) else [v]
        if len(vals) not in (1, n) or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in vals):
            raise ValueError(f"{where}.{k} must be a finite number or a list of {n} (the gains "
                             f"have n = {n} coordinates: {lengths}), got {v!r}")
        fields[k] = vals * n if len(vals) == 1 else vals
    gains = Gains.create(n).replace(**fields)
    try:
        check_gains(gains)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    return gains


_STUDY_READER = None  # (a study's own tables, path -> its start gains): `register_study_reader`


def register_study_reader(tables, read) -> None:
    """Let `load_gains` read a study: a TOML holding any of ``tables`` (other than [gains]) is
    a study, and ``read(path)`` gives its start gains. `fsmc.studies` registers itself when
    it is imported (``import fsmc`` imports it), so this layer needs no import of that one."""
    global _STUDY_READER
    _STUDY_READER = (frozenset(tables) - {"gains"}, read)


_LOADING: contextvars.ContextVar[tuple[Path, ...]] = contextvars.ContextVar("fsmc_gains_files",
                                                                         default=())


def load_gains(path, n: int | None = None) -> Gains:
    """Gains from a saved result, a ``fsmc tune`` result.json, a study or gains TOML, or a
    mapping file (module docstring). A study's gains are its machine's start gains with its
    ``[gains]`` table applied (what ``fsmc tune`` starts from); a TOML of only gain fields or
    only a ``[gains]`` table is a gains file of the machine it is loaded for: numbers only
    broadcast to its ``n`` coordinates (the paper's three without ``n``), lists give their own
    n. A file whose gains refer back to itself (``file = ...``) and a file with no gains are
    errors naming it. ``n``: the machine's axes, which the gains' coordinates must match."""
    path = Path(path)
    chain = _LOADING.get()
    try:
        here = path.resolve()
    except (OSError, RuntimeError) as err:
        raise ValueError(f"{path}: cannot be resolved ({err})") from None
    if here in chain:
        raise ValueError(f"{path}: the gains files refer to each other in a cycle "
                         f"({' -> '.join(str(p) for p in chain + (here,))})")
    token = _LOADING.set(chain + (here,))
    try:
        gains = _load_gains(path, n)
    finally:
        _LOADING.reset(token)
    if n is not None and gains.n != n:
        raise ValueError(f"{path}: the gains have n = {gains.n} coordinates but the machine has "
                         f"n = {n} axes")
    return gains


def _from_mapping(mapping, where: str, n: int | None) -> Gains:
    """`gains_from_mapping` for a file: a mapping of numbers only takes the machine's ``n``
    (numbers broadcast to every coordinate); one with lists keeps the lists' n (checked
    against ``n`` by `load_gains`)."""
    lists = isinstance(mapping, dict) and any(isinstance(v, list) for v in mapping.values())
    return gains_from_mapping(mapping, where, n=None if lists else n)


def _load_gains(path: Path, n: int | None = None) -> Gains:
    if path.suffix.lower() == ".toml":
        if not path.is_file():
            raise ValueError(f"{str(path)!r} does not exist or is not a file")
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not a valid TOML file ({err})") from None
        if _STUDY_READER is not None and set(data) & _STUDY_READER[0]:
            # a study: its machine's gains under its [gains] table, read by `fsmc.studies`
            return _STUDY_READER[1](path)
        table = data.get("gains", data)
        if not isinstance(table, dict):
            raise ValueError(f"{path}: [gains] must be a table")
        if not table:
            raise ValueError(f"{path}: no gains in the file (give gain fields such as C = 30.0, "
                             "or a [gains] table)")
        if "file" in table:  # a gains table on top of another file's gains
            table = dict(table)
            base = load_gains(path.parent / str(table.pop("file")), n)
            table = {**gains_dict(base), **table}
        return _from_mapping(table, f"{path}: [gains]", n)
    data = _read_json(path)
    if isinstance(data, dict) and data.get("format") == FORMAT:
        return load_result(path).gains
    if isinstance(data, dict) and data.get("format") == GAINS_FORMAT:
        return _from_mapping(data.get("gains"), f"{path}: gains", n)
    if isinstance(data, dict) and isinstance(data.get("format"), str) and (
            data["format"].startswith(("fsmc.TuneResult/", "fsmc.Gains/"))):
        raise ValueError(f"{path}: format {data['format']!r} is not one this version reads "
                         f"({FORMAT!r}, {GAINS_FORMAT!r})")
    if isinstance(data, dict) and isinstance(data.get("gains"), dict) and "tuned" in data["gains"]:
        return gains_from_mapping(data["gains"]["tuned"], f"{path}: gains.tuned")
    if isinstance(data, dict) and data and set(data) <= set(DEFAULTS):
        return _from_mapping(data, str(path), n)
    raise ValueError(f"{path}: no gains found (expected a saved TuneResult, a fsmc tune "
                     "result.json, a [gains] table or a mapping of gain fields)")


def save_gains(gains: Gains, path) -> Path:
    """Write ``gains`` as JSON (``"format": "fsmc.Gains/1"``), atomically."""
    from fsmc._files import atomic_write

    path = Path(path)
    data = (json.dumps({"format": GAINS_FORMAT, "gains": gains_dict(gains)}, indent=1) + "\n").encode()
    atomic_write(path.parent, path.name, lambda f: f.write(data))
    return path
