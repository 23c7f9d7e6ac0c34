"""Fault injection on real `fsmc tune` processes: kill -9 at chosen instants (in the middle of
a write, with a temporary written but not renamed, right after a rename) and at random
moments, then resume; two runs on one folder; a full disk (a small tmpfs where mounting
works, else the low-level writer made to fail). The reference is an uninterrupted run of the
same study in the same environment.

The subprocesses run in float64 with this process's backend and device count, so that their
output folders can be resumed here too; they share a persistent compilation cache, so that a
restart costs its start-up, not a recompilation.
"""

import contextlib
import errno
import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from fsmc import _files as files
from fsmc.app import cli, jobs
from helpers import host_devices_flags

pytestmark = pytest.mark.slow  # real processes: one cold run (about 20-35 s here), then restarts

TINY_STUDY = """
[scenario]
horizon = 0.02
[tune]
ensemble = 2
holdout = 2
simulations = 200
steps = 6
checkpoint_every = 3
"""
# atomic writes of a fresh run, in order: run.json, a checkpoint every 3 evaluations,
# tune.json, baseline_random.json, result.json, the figures

DRIVER = r"""
import os, signal, sys
from fsmc.app import cli
from fsmc import _files as files
kill_at, phase = int(os.environ.get("FSMC_TEST_KILL_AT", "0")), os.environ.get("FSMC_TEST_KILL_PHASE", "")
count, real_atomic, real_rename = [0], files._atomic, files._rename
def die(*_):
    os.kill(os.getpid(), signal.SIGKILL)
def after(dfd, tmp, name):
    real_rename(dfd, tmp, name)
    die()
def atomic(dfd, label, name, write):
    count[0] += 1
    if count[0] == kill_at:
        if phase == "during":  # part of the data written, then killed
            def write(f, _w=write):
                f.write(b"partial data"); f.flush(); die()
        files._rename = die if phase == "before" else after
    return real_atomic(dfd, label, name, write)
files._atomic = atomic
sys.exit(cli.main(sys.argv[1:]))
"""


def _env(cache) -> dict:
    env = dict(os.environ)
    env.update(JAX_PLATFORMS=jax.default_backend(), JAX_ENABLE_X64="1", MPLBACKEND="Agg",
               XLA_FLAGS=host_devices_flags(jax.device_count()),
               JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def _start(ctx, out, kill_at=0, phase=""):
    env = dict(ctx["env"], FSMC_TEST_KILL_AT=str(kill_at), FSMC_TEST_KILL_PHASE=phase)
    return subprocess.Popen([sys.executable, "-c", DRIVER, "tune", str(ctx["study"]), "--out",
                             str(out), "--no-progress"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _run(ctx, out, kill_at=0, phase=""):
    proc = _start(ctx, out, kill_at, phase)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


def _comparable(result_json) -> dict:
    r = json.loads(result_json.read_text())
    r.pop("wall_time_s")
    return r


def _checkpoint_arrays(folder) -> dict:
    with np.load(folder / "checkpoint" / "checkpoint.npz") as z:
        return {k: z[k] for k in z.files}


def _no_temporaries(folder) -> None:
    for root, dirs, names in os.walk(folder):
        assert not [n for n in names if n.startswith(files.TMP_PREFIX)], root


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run; while it runs, a second `fsmc tune` on its folder is refused."""
    root = tmp_path_factory.mktemp("faults")
    (root / "tiny.toml").write_text(TINY_STUDY)
    ctx = {"root": root, "study": root / "tiny.toml", "env": _env(root / "jax-cache")}
    out = root / "reference"
    proc = _start(ctx, out)
    lock, holder = out / files.LOCK, None
    t_end = time.monotonic() + 120
    while holder is None and proc.poll() is None and time.monotonic() < t_end:
        try:
            holder = json.loads(lock.read_text())["pid"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.05)
    second, err = None, io.StringIO()
    if holder == proc.pid:
        xla = os.environ.get("XLA_FLAGS")
        try:
            with contextlib.redirect_stderr(err):
                cli.main(["tune", str(ctx["study"]), "--out", str(out), "--no-progress"])
        except SystemExit as exc:
            second = exc.code
        finally:  # use_all_cpu_cores may have set it
            os.environ.pop("XLA_FLAGS", None) if xla is None else os.environ.update(XLA_FLAGS=xla)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    ctx.update(out=out, holder=holder, pid=proc.pid, second=second, second_err=err.getvalue())
    return ctx


def test_a_second_run_on_a_busy_folder_is_refused_naming_the_holder(reference):
    assert reference["holder"] == reference["pid"]
    assert reference["second"] == 2
    msg = reference["second_err"].strip().splitlines()[-1]
    assert f"in use by another fsmc run (pid {reference['pid']} on host" in msg
    assert "tune" in msg and "started" in msg and "Traceback" not in reference["second_err"]
    _no_temporaries(reference["out"])


def test_kill_at_write_instants_and_at_random_then_resume_gives_the_identical_result(reference):
    """A chain of runs on one folder, each killed at another instant or at a random moment,
    resumes to the reference result, bit for bit (the checkpoint too)."""
    out = reference["root"] / "killed"
    rng = random.Random(20240601)
    for kill_at, phase in ((3, "during"),   # the step-2 checkpoint half written
                           (2, "after"),    # right after the step-4 checkpoint's rename
                           (0, "random")):  # anywhere: start-up, refinement, selection, ...
        if phase == "random":
            proc = _start(reference, out)
            time.sleep(rng.uniform(1.0, 5.0))
            proc.send_signal(signal.SIGKILL)
            _, err = proc.communicate(timeout=300)
            assert proc.returncode in (0, -signal.SIGKILL), err[-2000:]
            continue
        code, err = _run(reference, out, kill_at, phase)
        assert code == -signal.SIGKILL, (kill_at, phase, err[-2000:])
    code, err = _run(reference, out)
    assert code == 0, err[-3000:]
    assert _comparable(out / "result.json") == _comparable(reference["out"] / "result.json")
    got, want = _checkpoint_arrays(out), _checkpoint_arrays(reference["out"])
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    for name in ("loss.png", "gains.png", "holdout.png", "convergence.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    _no_temporaries(out)


# ---------------------------------------------------------------- resumed here, in-process

def _copy(reference, name):
    dst = reference["root"] / name
    shutil.copytree(reference["out"], dst, symlinks=True)
    return dst


def _cli(argv, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


@pytest.fixture
def no_tuning(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("a finished stage was redone")

    monkeypatch.setattr(jobs, "tune", refuse)
    monkeypatch.setattr(jobs, "baseline", refuse)


def test_rerun_of_a_finished_study_redoes_no_stage(reference, capsys, monkeypatch, no_tuning):
    out = _copy(reference, "rerun")
    code, err = _cli(["tune", str(reference["study"]), "--out", str(out), "--no-progress"],
                     capsys, monkeypatch)
    assert code == 0, err
    assert (out / "result.json").read_bytes() == (reference["out"] / "result.json").read_bytes()


def test_full_disk_in_the_figures_then_rerun_redoes_no_stage(reference, capsys, monkeypatch,
                                                             no_tuning):
    out = _copy(reference, "enospc")
    for name in ("result.json", "loss.png", "gains.png", "holdout.png"):
        (out / name).unlink()
    real = files._write

    def full(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("-gains.png"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd, data)

    monkeypatch.setattr(files, "_write", full)
    argv = ["tune", str(reference["study"]), "--out", str(out), "--no-progress"]
    code, err = _cli(argv, capsys, monkeypatch)
    assert code == 2 and "Traceback" not in err
    assert f"{out}/gains.png: the disk is full" in err.strip().splitlines()[-1]
    _no_temporaries(out)
    assert not (out / "gains.png").exists() and (out / "loss.png").exists()
    monkeypatch.setattr(files, "_write", real)
    code, err = _cli(argv, capsys, monkeypatch)
    assert code == 0, err
    assert (out / "result.json").read_bytes() == (reference["out"] / "result.json").read_bytes()


def test_really_full_disk_on_a_small_tmpfs(reference, capsys, monkeypatch, no_tuning):
    mnt = reference["root"] / "tmpfs"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        out = mnt / "out"
        out.mkdir()
        shutil.copytree(reference["out"] / "checkpoint", out / "checkpoint")
        argv = ["tune", str(reference["study"]), "--out", str(out), "--no-progress"]
        code, err = _cli(argv, capsys, monkeypatch)
        assert code == 2 and "the disk is full" in err and "Traceback" not in err
        _no_temporaries(out)
        subprocess.run(["mount", "-o", "remount,size=2m", str(mnt)], check=True)
        code, err = _cli(argv, capsys, monkeypatch)
        assert code == 0, err
        assert _comparable(out / "result.json") == _comparable(reference["out"] / "result.json")
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_other_settings_on_a_finished_folder_are_refused(reference, capsys, monkeypatch,
                                                         no_tuning):
    out = _copy(reference, "other")
    code, err = _cli(["tune", str(reference["study"]), "--out", str(out), "--steps", "8"], capsys,
                     monkeypatch)
    assert code == 2 and "tune.steps: 6 saved, 8 now" in err
    code, err = _cli(["tune", str(reference["study"]), "--out", str(out), "--seed", "3"], capsys,
                     monkeypatch)
    assert code == 2 and "tune.seed: 0 saved, 3 now" in err
    assert (out / "result.json").read_bytes() == (reference["out"] / "result.json").read_bytes()


@pytest.mark.parametrize("stage", ["tune.json", "baseline_random.json", "run.json"])
def test_damaged_stage_is_refused_and_kept(reference, stage, capsys, monkeypatch, no_tuning):
    out = _copy(reference, f"damaged-{stage}")
    path = out / "checkpoint" / stage
    data = json.loads(path.read_text())
    if stage == "run.json":
        data["settings"]["tune"]["steps"] = 7
    else:
        data["payload"]["wall_time_s"] += 1.0
    path.write_text(json.dumps(data))
    damaged = path.read_bytes()
    code, err = _cli(["tune", str(reference["study"]), "--out", str(out)], capsys, monkeypatch)
    assert code == 2 and "Traceback" not in err
    assert ("content hash does not match" in err) if stage != "run.json" else \
        ("tune.steps: 7 saved, 6 now" in err)
    assert path.read_bytes() == damaged
