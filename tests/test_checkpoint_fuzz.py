"""Property-based fuzzing of checkpoint loading (hypothesis, derandomised: the same cases on
every run).

A valid checkpoint (an evaluation log shaped as the tuner writes it: member values, a
gradient entry of two arrays, paired values) is mutated: a field dropped or added, a dtype or
shape changed, a value replaced (NaN, infinity, huge, negative), the meta entry rewritten or
replaced by any JSON value, the file truncated or a byte flipped; half of the field mutations
recompute the content hash, as a careful hand edit would. Every case must end in a
`ValueError` naming the file (and the field, where the hash was made to match), or load
exactly what the file holds; mutations that break the structure, a kind or the meta must never
load. (Shapes are checked against what the run asks for while replaying: test_tuner.)
"""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from fsmc.tuning import checkpoint

FP = "f" * 64
SIMS = 7
EXAMPLES = 300
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    d = tmp_path_factory.mktemp("ck")
    ck = checkpoint.Checkpointer(d, FP)
    rng = np.random.default_rng(0)
    log = [(rng.normal(size=(8, 4)),), (rng.normal(size=(1, 4)), rng.normal(size=(1, 4, 3))),
           (np.array([1.0, np.inf, 3.0]),)]
    ck.save(log, SIMS)
    with np.load(d / checkpoint.FILE) as z:
        arrays = {k: z[k] for k in z.files}
    return {"arrays": arrays, "bytes": (d / checkpoint.FILE).read_bytes(), "expect": None}


def _rehash(arrays):
    meta = json.loads(str(arrays["meta"]))
    body = {k: v for k, v in arrays.items() if k != "meta"}
    meta["hash"] = checkpoint.content_hash(body, meta)
    return dict(arrays, meta=np.asarray(json.dumps(meta, sort_keys=True)))


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def _check_loaded(state, arrays):
    """A load that succeeds must hand back exactly what the file holds."""
    log, sims = state
    assert sims == json.loads(str(arrays["meta"]))["simulations"] and isinstance(sims, int)
    names = sorted(k for k in arrays if k != "meta")
    assert sum(len(e) for e in log) == len(names)
    for i, entry in enumerate(log):
        for j, a in enumerate(entry):
            assert _same(a, arrays[f"e{i}_{j}"]), (i, j)


def _load(tmp_path, arrays=None, raw=None, expect=None):
    path = tmp_path / checkpoint.FILE
    if raw is not None:
        path.write_bytes(raw)
    else:
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    return checkpoint.Checkpointer(tmp_path, FP).load(), str(path)


FIELDS = ["e0_0", "e1_0", "e1_1", "e2_0", "meta"]
DTYPES = ["int8", "int32", "int64", "uint8", "float16", "float32", "float64", "bool", "complex128",
          "<U3"]
VALUES = st.one_of(st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1.0, 0.0, 2**40]),
                   st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.integers(-2**62, 2**62))
JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() |
                    st.text(max_size=8),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c,
                                                                        max_size=3),
                    max_leaves=8)

mutation = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from(FIELDS)),
    st.tuples(st.just("extra"), st.sampled_from(["foo", "e3_0", "e1_2", "e0_-1", "meta2"])),
    st.tuples(st.just("dtype"), st.sampled_from(FIELDS[:-1]), st.sampled_from(DTYPES)),
    st.tuples(st.just("shape"), st.sampled_from(FIELDS[:-1]),
              st.sampled_from(["grow", "shrink", "newaxis", "flatten", "empty"])),
    st.tuples(st.just("value"), st.sampled_from(FIELDS[:-1]), st.integers(0, 10**6), VALUES),
    st.tuples(st.just("meta_json"), JSON),
    st.tuples(st.just("meta_key"), st.sampled_from(["format", "fingerprint", "entries",
                                                    "simulations", "hash", "extra"]),
              st.one_of(JSON, st.sampled_from([0, 1, 2, 3, 10**9, -1, "2", True, [1, 2, 1],
                                               [1, 1, 1, 1]]))),
    st.tuples(st.just("meta_drop"), st.sampled_from(["format", "fingerprint", "entries",
                                                     "simulations", "hash"])),
    st.tuples(st.just("truncate"), st.integers(0, 10**6)),
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(1, 255)),
)


def _mutate(arrays, m):
    """The mutated arrays and whether the change is structural (must never load)."""
    a = dict(arrays)
    op, name = m[0], m[1] if len(m) > 1 else None
    if op == "drop":
        a.pop(name, None)
        return a, name in arrays
    if op == "extra":
        a[name] = np.zeros(2)
        return a, True
    if op == "dtype":
        old = a[name]
        try:
            with np.errstate(invalid="ignore", over="ignore"):  # the fuzzer casts inf/nan on purpose
                new = old.astype(m[2])
        except (ValueError, OverflowError):
            return None, False
        if new.dtype == old.dtype:
            return None, False
        a[name] = new
        return a, new.dtype.kind not in "fiu"
    if op == "shape":
        old = a[name]
        how = m[2]
        if how == "grow":
            new = np.concatenate([old, old[:1]]) if old.ndim else np.asarray([old])
        elif how == "shrink":
            new = old[:-1] if old.ndim and len(old) else old.reshape(1)
        elif how == "newaxis":
            new = old[None]
        elif how == "flatten":
            new = old.reshape(-1)
        else:
            new = old.reshape((0,) + old.shape[1:]) if old.ndim and len(old) == 0 else old[:0] \
                if old.ndim else old.reshape(1)[:0]
        if new.shape == old.shape:
            return None, False
        a[name] = new
        return a, new.ndim > 3
    if op == "value":
        old = a[name]
        if old.size == 0:
            return None, False
        new = old.copy().reshape(-1)
        i = m[2] % new.size
        try:
            with np.errstate(all="ignore"):
                new[i] = m[3]
        except (ValueError, OverflowError, TypeError):
            return None, False
        new = new.reshape(old.shape)
        if _same(new, old):
            return None, False
        a[name] = new
        return a, False  # any number may be a result (inf: a diverged member)
    meta = json.loads(str(a["meta"]))
    if op == "meta_json":
        meta = m[1]
    elif op == "meta_key":
        if meta.get(name) == m[2] and type(meta.get(name)) is type(m[2]):
            return None, False
        meta[name] = m[2]
    elif op == "meta_drop":
        meta.pop(name)
    a["meta"] = np.asarray(json.dumps(meta))
    return a, True


@FUZZ
@given(m=mutation, rehash=st.booleans())
def test_mutated_checkpoints_are_refused_by_name_or_load_exactly(valid, tmp_path, m, rehash):
    if m[0] in ("truncate", "flip"):
        raw = bytearray(valid["bytes"])
        pos = m[1] % len(raw)
        if m[0] == "truncate":
            raw = raw[:pos]
        else:
            raw[pos] ^= m[2]
        try:
            state, path = _load(tmp_path, raw=bytes(raw), expect=valid["expect"])
        except ValueError as err:
            assert str(tmp_path / checkpoint.FILE) in str(err)
            event(f"{m[0]}: refused")
            return
        assert m[0] == "flip", "a truncated file loaded"
        event(f"{m[0]}: loaded")
        _check_loaded(state, valid["arrays"])  # a byte that holds no content (zip metadata)
        return
    arrays, structural = _mutate(valid["arrays"], m)
    if arrays is None:  # the mutation changed nothing
        return
    meta_ok = m[0] not in ("meta_json", "meta_key", "meta_drop") and "meta" in arrays
    if rehash and meta_ok:
        arrays = _rehash(arrays)
    for expect in (valid["expect"], None):
        try:
            state, path = _load(tmp_path, arrays, expect=expect)
        except ValueError as err:
            msg = str(err)
            assert str(tmp_path / checkpoint.FILE) in msg
            if rehash and meta_ok and m[0] != "extra":
                assert f"'{m[1]}'" in msg or m[1] == "meta", msg
            event(f"{m[0]}{'+rehash' if rehash else ''}: refused")
            continue
        assert expect is None or not structural and rehash, f"{m} loaded"
        event(f"{m[0]}{'+rehash' if rehash else ''}: loaded")
        _check_loaded(state, arrays)


def test_hand_edits_named_in_the_found_list(valid, tmp_path):
    a = valid["arrays"]
    meta = json.loads(str(a["meta"]))
    cases = [
        (dict(a, meta=np.asarray("[1, 2]")), "meta is not an object"),
        (_rehash({k: v for k, v in a.items() if k != "e1_1"}), "missing field 'e1_1'"),
        (dict(a, meta=np.asarray(json.dumps(dict(meta, entries=[1, 0, 1])))), "meta.entries"),
        (dict(a, meta=np.asarray(json.dumps(dict(meta, simulations=-10)))), "meta.simulations"),
        (_rehash(dict(a, e2_0=np.array(["a", "b"]))), "'e2_0' has dtype"),
    ]
    for arrays, match in cases:
        with pytest.raises(ValueError, match=match):
            _load(tmp_path, arrays)
    # nothing was discarded: the file is still there, as written
    assert (tmp_path / checkpoint.FILE).exists()
