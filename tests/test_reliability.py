"""Output folders, atomic writes, locks, seeds, size estimates and study files: every way a run
could lose data, write outside its folder or end in a traceback instead of a clear error.

References: the file system itself (what a planted link points to stays untouched, no
temporaries are left), a process that really holds the lock, the loop the vectorised Halton
generator replaces, and the error messages (each must name the file, key or holder).
"""

import errno
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from fsmc import _files as files
from fsmc.app import cli, jobs
from fsmc._files import OutputDir, OutputError
from fsmc.studies import study
from fsmc.tuning import checkpoint
from fsmc.tuning import sequences
from helpers import checkpoint_state

# Every XLA compilation in this process (JAX's monitoring events): a refusal "before anything
# compiles" is checked by count, not by the wall clock.
COMPILES: list[float] = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **_: COMPILES.append(duration)
    if event == "/jax/core/compile/backend_compile_duration" else None)


def _no_temporaries(folder) -> None:
    for root, dirs, names in os.walk(folder):
        left = [n for n in names + dirs if n.startswith(files.TMP_PREFIX) or n.endswith(".tmp")]
        assert not left, (root, left)


def _cli(argv, capsys, monkeypatch):
    """Run the command line in-process: (exit code, stderr)."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # use_all_cpu_cores
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation in the jobs is a test failure: the checks must come first."""
    def refuse(*a, **k):
        raise AssertionError("work started before the checks")

    for name in ("tune", "random_search", "simulate"):
        monkeypatch.setattr(jobs, name, refuse)
    from fsmc.app import reproduce, sweep_job

    monkeypatch.setattr(sweep_job, "sweep", refuse)

    monkeypatch.setattr(reproduce, "simulate_runs", refuse)


# ---------------------------------------------------------------- output folders


def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys, monkeypatch, no_work):
    target = tmp_path / "taken"
    target.write_text("mine")
    for argv in (["sweep", "--grid", "C=3:30:2", "--horizon", "0.01"],
                 ["tune", "--simulations", "100", "--horizon", "0.01"],
                 ["reproduce", "--horizon", "0.01"],
                 ["sweep", "--grid", "C=3:30:2", "--horizon", "0.01", "--out-sub"]):
        if argv[-1] == "--out-sub":  # a file in the middle of the path
            argv = argv[:-1] + ["--out", str(target / "sub")]
        else:
            argv = argv + ["--out", str(target)]
        code, err = _cli(argv, capsys, monkeypatch)
        assert code == 2, argv
        assert str(target) in err and "Traceback" not in err
    assert target.read_text() == "mine"


def test_out_that_is_a_symlink_is_refused(tmp_path):
    (tmp_path / "real").mkdir()
    os.symlink(tmp_path / "real", tmp_path / "link")
    with pytest.raises(OutputError, match="symbolic link"):
        OutputDir(tmp_path / "link").open()
    assert list((tmp_path / "real").iterdir()) == []


@pytest.mark.parametrize("planted", ["result.json", "loss.png", "checkpoint/checkpoint.npz.tmp",
                                     "checkpoint/checkpoint.npz", "checkpoint", ".fsmc.lock"])
def test_planted_symlinks_are_refused_and_never_written_through(tmp_path, planted, capsys,
                                                                monkeypatch, no_work):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    out = tmp_path / "out"
    (out / "checkpoint").mkdir(parents=True)
    if planted == "checkpoint":
        os.rmdir(out / "checkpoint")
        os.symlink(tmp_path, out / "checkpoint")
    else:
        os.symlink(victim, out / planted)
    code, err = _cli(["tune", "--simulations", "100", "--horizon", "0.01", "--out", str(out)], capsys,
                     monkeypatch)
    assert code == 2 and "symbolic link" in err and planted.split("/")[-1] in err
    assert victim.read_text() == "precious"


def test_atomic_writes_replace_links_instead_of_following_them(tmp_path):
    """Even without the folder check (a link planted mid-run), a write replaces the link."""
    victim = tmp_path / "victim"
    victim.write_text("precious")
    os.symlink(victim, tmp_path / "result.json")
    files.atomic_write(tmp_path, "result.json", lambda f: f.write(b"new"))
    assert victim.read_text() == "precious"
    assert not os.path.islink(tmp_path / "result.json")
    assert (tmp_path / "result.json").read_bytes() == b"new"
    # the checkpoint writer: the old fixed temporary name is not used at all
    os.symlink(victim, tmp_path / "checkpoint.npz.tmp")
    os.symlink(victim, tmp_path / "checkpoint.npz")
    ck = checkpoint.Checkpointer(tmp_path, "0" * 64)
    ck.save(*checkpoint_state())
    assert victim.read_text() == "precious"
    assert ck.load()[1] == 10
    with pytest.raises(ValueError, match="symbolic link"):  # a linked checkpoint is not read
        os.replace(tmp_path / "checkpoint.npz", tmp_path / "moved.npz")
        os.symlink(tmp_path / "moved.npz", tmp_path / "checkpoint.npz")
        ck.load()


def test_unwritable_folder_is_refused_before_any_work(tmp_path, capsys, monkeypatch, no_work):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o555)
    elif subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                        capture_output=True).returncode != 0:
        pytest.skip("running as root without mount: cannot make a read-only folder")
    try:
        code, err = _cli(["tune", "--simulations", "100", "--horizon", "0.01", "--out", str(ro)], capsys,
                         monkeypatch)
        assert code == 2 and str(ro) in err
        assert "read-only" in err or "permission denied" in err
        with pytest.raises(OutputError, match="read-only|permission denied"):
            OutputDir(ro / "sub").open()
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", str(ro)], capture_output=True)
        else:
            ro.chmod(0o755)


def _enospc_after(monkeypatch, n_bytes):
    """The low-level writer fails with ENOSPC once ``n_bytes`` have been written."""
    written = [0]
    real = files._write

    def write(fd, data):
        if written[0] + len(data) > n_bytes:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written[0] += len(data)
        return real(fd, data)

    monkeypatch.setattr(files, "_write", write)


def test_full_disk_is_a_clear_error_and_leaves_the_old_file(tmp_path, monkeypatch):
    with OutputDir(tmp_path, ["result.json"]) as out:
        out.write_json("result.json", {"v": 1})
        _enospc_after(monkeypatch, 10)
        with pytest.raises(OutputError, match=r"result.json: the disk is full"):
            out.write_json("result.json", {"v": list(range(100))})
        ck = checkpoint.Checkpointer(tmp_path / "checkpoint", "0" * 64)
        with pytest.raises(OutputError, match=r"checkpoint.npz: the disk is full"):
            ck.save(*checkpoint_state())
    assert json.loads((tmp_path / "result.json").read_text()) == {"v": 1}
    _no_temporaries(tmp_path)


def test_full_disk_is_found_before_any_work(tmp_path, monkeypatch):
    _enospc_after(monkeypatch, 0)
    with pytest.raises(OutputError, match="disk is full"):
        OutputDir(tmp_path / "out").open()
    _no_temporaries(tmp_path)


def test_one_run_at_a_time_and_the_error_names_the_holder(tmp_path, capsys, monkeypatch, no_work):
    out = tmp_path / "out"
    with OutputDir(out, jobs.TUNE_FILES):
        with pytest.raises(OutputError, match=rf"in use by another fsmc run \(pid {os.getpid()} "):
            OutputDir(out).open()
        code, err = _cli(["tune", "--simulations", "100", "--horizon", "0.01", "--out", str(out)], capsys,
                         monkeypatch)
        assert code == 2 and f"pid {os.getpid()}" in err and "started" in err and "command" in err
    with OutputDir(out):  # released on exit
        pass


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
    script = ("import sys, os; from fsmc._files import OutputDir\n"
              "d = OutputDir(sys.argv[1]).open(); print(os.getpid(), flush=True); os._exit(0)\n")
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stale = json.loads((tmp_path / files.LOCK).read_text())
    assert stale["pid"] == int(proc.stdout)  # it recorded itself, then died holding the lock
    with OutputDir(tmp_path):
        assert json.loads((tmp_path / files.LOCK).read_text())["pid"] == os.getpid()


def test_lock_is_held_across_processes(tmp_path):
    script = ("import sys, time; from fsmc._files import OutputDir\n"
              "d = OutputDir(sys.argv[1]).open(); print('held', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(OutputError, match=rf"pid {proc.pid} on host"):
            OutputDir(tmp_path).open()
    finally:
        proc.kill()
        proc.wait()
    with OutputDir(tmp_path):
        pass


def test_temporaries_of_a_killed_run_are_removed_under_the_lock(tmp_path):
    (tmp_path / "checkpoint").mkdir()
    for p in (tmp_path / f"{files.TMP_PREFIX}abc-result.json",
              tmp_path / "checkpoint" / f"{files.TMP_PREFIX}abc-checkpoint.npz"):
        p.write_bytes(b"partial")
    (tmp_path / "keep.txt").write_text("user file")
    with OutputDir(tmp_path, jobs.TUNE_FILES):
        pass
    _no_temporaries(tmp_path)
    assert (tmp_path / "keep.txt").read_text() == "user file"


def test_figures_are_written_atomically(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    with OutputDir(tmp_path, ["a.png"]) as out:
        out.save_figure("a.png", fig)
        good = (tmp_path / "a.png").read_bytes()
        assert good[:8] == b"\x89PNG\r\n\x1a\n"
        _enospc_after(monkeypatch, 100)
        with pytest.raises(OutputError, match="a.png: the disk is full"):
            out.save_figure("a.png", fig)
    assert (tmp_path / "a.png").read_bytes() == good
    _no_temporaries(tmp_path)


@pytest.mark.parametrize("stem, name", [("..", "study"), (".", "study"), ("...", "study"),
                                        ("a/../b", "a_.._b"), ("my study", "my_study"),
                                        (".hidden", "hidden"), ("-rf", "rf"), ("ok_1.2", "ok_1.2")])
def test_safe_name(stem, name):
    assert files.safe_name(stem) == name


def test_study_named_dotdot_writes_inside_results(tmp_path, capsys, monkeypatch):
    (tmp_path / "...toml").write_text("[tune]\nsimulations = 100\n")
    monkeypatch.chdir(tmp_path)
    seen = []

    def fake_run(st, out, progress=True):
        seen.append(os.path.realpath(out.path))
        return {"holdout": {k: {"rms_error": 1.0} for k in ("paper", "random_search", "tuned")},
                "simulations": {"tuned": 1}, "files": []}

    monkeypatch.setattr(jobs, "run_tune_study", fake_run)
    code, err = _cli(["tune", "...toml"], capsys, monkeypatch)
    assert code == 0, err
    assert seen == [os.path.realpath(tmp_path / "results" / "tune" / "study")]


# ---------------------------------------------------------------- seeds, sizes, study files

@pytest.mark.parametrize("seed", [2**32, 2**64, 2**32 + 5])
def test_seeds_beyond_the_key_range_are_refused(seed, capsys, monkeypatch, no_work, tmp_path):
    with pytest.raises(ValueError, match="tune.seed is out of range"):
        study.from_dict({"tune": {"seed": seed}})
    code, err = _cli(["tune", "--seed", str(seed), "--out", str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and "--seed" in err and "2**32" in err
    code, err = _cli(["reproduce", "--key", str(seed), "--out", str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and "--key" in err
    assert study.from_dict({"tune": {"seed": 2**32 - 1}}).values["tune"]["seed"] == 2**32 - 1


def test_seed_2_32_would_be_the_same_key_as_0():
    """Why the range: without x64 (the command line's default), jax.random.key wraps seeds
    modulo 2**32."""
    import jax

    with jax.enable_x64(False):
        assert np.array_equal(jax.random.key_data(jax.random.key(2**32)),
                              jax.random.key_data(jax.random.key(0)))


@pytest.mark.parametrize("table, key, value, what", [
    ("tune", "ensemble", 10**12, "memory"), ("tune", "simulations", 10**12, "memory"),
    ("tune", "simulations", 10**8, "samples per second"),
    ("tune", "holdout", 10**9, "memory"), ("scenario", "horizon", 1e6, "memory"),
    ("scenario", "dt", 1e-12, "memory"),
])
def test_oversized_studies_are_refused_with_the_key_and_the_estimate(table, key, value, what):
    data = {table: {key: value}}
    compiled = len(COMPILES)
    with pytest.raises(ValueError, match=rf"{table}\.{key}.* too large: .*about [0-9.e+]+ "
                                         rf"\w+ .*{what}.*limit is"):
        study.from_dict(data)
    assert len(COMPILES) == compiled  # refused from the estimate, before anything compiles


def test_the_compile_count_sees_a_compilation():
    before = len(COMPILES)
    jax.jit(lambda x: x * 3.0 + 1.0)(np.arange(7.0))
    assert len(COMPILES) > before


def test_default_study_estimate_is_modest():
    est = study.estimate(study.load().values)
    assert est["memory_bytes"] < 2**30 and 10 < est["seconds"] < 600
    # the tuner's and the random search's 4000 rollouts of 1e4 samples, and the held-out runs
    assert est["samples"] == pytest.approx(2 * 4000 * 1e4 + 2 * 3 * 16 * 1e4, rel=1e-6)


def test_oversized_sweep_and_reproduction_are_refused(capsys, monkeypatch, no_work, tmp_path):
    code, err = _cli(["sweep", "--grid", "C=1:10:100000", "--grid", "D=1:10:100000", "--out",
                      str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and "would take about" in err and "gain sets" in err
    code, err = _cli(["reproduce", "--horizon", "1e6", "--out", str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and "--horizon" in err and "GiB" in err


def test_study_file_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=rf"{tmp_path}.* is a folder, not a study file"):
        study.load(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[tune]\n# caf\xe9\nsimulations = 3\n".encode("latin-1"))
    with pytest.raises(ValueError, match=rf"{bad}: not UTF-8 text \(byte 0xe9 at offset 12\)"):
        study.load(bad)
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (study.MAX_STUDY_BYTES + 10))
    with pytest.raises(ValueError, match=rf"{big}: larger than"):
        study.load(big)
    os.mkfifo(tmp_path / "pipe.toml")
    with pytest.raises(ValueError, match="not a regular file"):
        study.load(tmp_path / "pipe.toml")
    with pytest.raises(ValueError, match="does not exist"):
        study.load(tmp_path / "missing.toml")


def test_unreadable_study_names_the_file(tmp_path, monkeypatch):
    f = tmp_path / "s.toml"
    f.write_text("[tune]\n")
    real_open = type(f).open

    def denied(self, *a, **k):
        if self == f:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_open(self, *a, **k)

    monkeypatch.setattr(type(f), "open", denied)
    with pytest.raises(ValueError, match=rf"{f}.*cannot be read: Permission denied"):
        study.load(f)


def test_cli_study_errors_exit_2(tmp_path, capsys, monkeypatch, no_work):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe")
    for argv, match in ((["tune", str(tmp_path)], "is a folder"),
                        (["tune", str(bad)], "not UTF-8"),
                        (["tune", str(bad) + "x"], "does not exist")):
        code, err = _cli(argv, capsys, monkeypatch)
        assert code == 2 and match in err and "Traceback" not in err


# ---------------------------------------------------------------- Halton

def _halton_loop(n, dim, seed):
    """The digit-by-digit loop of fsmc.tuning.search.halton, kept here as the reference."""
    primes = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53][:dim]
    out = np.empty((n, dim))
    for j, b in enumerate(primes):
        for i in range(n):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= b
                r += f * (k % b)
                k //= b
            out[i, j] = r
    return (out + np.random.default_rng(seed).uniform(size=dim)) % 1.0


@pytest.mark.parametrize("n, dim, seed", [(0, 4, 1), (1, 1, 0), (64, 4, 123), (1000, 16, 7),
                                          (3000, 9, 2**31 - 2)])
def test_vectorised_halton_equals_the_loop(n, dim, seed):
    """Bit for bit, so that switching the tuner to it changes no result."""
    want = _halton_loop(n, dim, seed)
    np.testing.assert_array_equal(sequences.halton(n, dim, seed), want)


def test_vectorised_halton_checks_its_input():
    u = sequences.halton(200_000, 4, 0)  # its speed is the benchmark's business, not a test's
    assert u.shape == (200_000, 4)
    assert np.all((u >= 0) & (u < 1))
    with pytest.raises(ValueError, match="16 dimensions"):
        sequences.halton(3, 17, 0)
    with pytest.raises(ValueError, match="n must be"):
        sequences.halton(-1, 2, 0)


# ---------------------------------------------------------------- checkpoints (see also the fuzz)

def test_checkpoint_round_trip_and_old_format(tmp_path):
    ck = checkpoint.Checkpointer(tmp_path, "a" * 64)
    log, sims = checkpoint_state(entries=3)
    ck.save(log, sims)
    got, got_sims = ck.load()
    assert got_sims == sims and len(got) == 3
    for e, f in zip(got, log):
        assert len(e) == len(f) and all(np.array_equal(x, y) for x, y in zip(e, f))
    with np.load(tmp_path / checkpoint.FILE) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta = {"format": 2, "fingerprint": meta["fingerprint"], "n_opt": 0}
    arrays["meta"] = np.asarray(json.dumps(meta))
    np.savez(tmp_path / checkpoint.FILE, **arrays)
    with pytest.raises(ValueError, match="format 2, expected 3"):
        ck.load()
    ck.save(*checkpoint_state(entries=1))
    with pytest.raises(ValueError, match="different run"):
        checkpoint.Checkpointer(tmp_path, "b" * 64).load()


# ---------------------------------------------------------------- compile cache


def test_compile_cache_is_reused_by_a_later_process(tmp_path):
    """`--compile-cache DIR`: the first run fills DIR; a second process running the same
    programs reads them back and writes no entry (JAX writes one only when it compiled the
    program: a recompiled program would rewrite its file), and gets the same numbers."""
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "FSMC_COMPILE_CACHE"}
    env["JAX_LOG_COMPILES"] = "1"  # JAX then logs each persistent-cache hit
    args = ["--grid", "C=10:100:2", "--grid", "D=20:50:2", "--horizon", "0.003",
            "--no-progress", "--compile-cache", str(cache)]

    def run(out):
        proc = subprocess.run([sys.executable, "-m", "fsmc.app.cli", "sweep", *args, "--out",
                               str(tmp_path / out)], env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        hit = "Persistent compilation cache hit for 'jit_sweep_chunk'" in proc.stderr
        return sorted((p.name, p.stat().st_mtime_ns) for p in cache.iterdir()), hit, json.loads(
            (tmp_path / out / "sweep.json").read_text())

    first, hit, a = run("a")
    assert any(n.startswith("jit_sweep_chunk-") for n, _ in first) and not hit, first
    second, hit, b = run("b")
    assert second == first and hit
    assert (a["mean_over_keys"], a["best"]) == (b["mean_over_keys"], b["best"])


def test_compile_cache_that_is_a_file_is_refused(tmp_path, capsys, monkeypatch, no_work):
    bad = tmp_path / "afile"
    bad.write_text("x")
    code, err = _cli(["sweep", "--out", str(tmp_path / "o"), "--compile-cache", str(bad)],
                     capsys, monkeypatch)
    assert code == 2 and "compile cache" in err and "afile" in err and "not a folder" in err
    assert not (tmp_path / "o").exists()


def test_the_benchmark_takes_no_compile_cache_and_a_home_folder_is_expanded(tmp_path, monkeypatch):
    """`fsmc bench` times compilation, so it has no --compile-cache (and ignores
    FSMC_COMPILE_CACHE); ``~`` in a cache folder is the home folder, not a folder named ~."""
    from fsmc.app import cli
    from fsmc.devices import use_compile_cache

    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["bench", "--compile-cache", str(tmp_path)])
    monkeypatch.setenv("FSMC_COMPILE_CACHE", str(tmp_path / "c"))
    assert not hasattr(cli.build_parser().parse_args(["bench", "--quick"]), "compile_cache")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    prior = jax.config.jax_compilation_cache_dir
    try:
        assert use_compile_cache("~/cache") == str(tmp_path / "cache")
        assert (tmp_path / "cache").is_dir() and not (tmp_path / "~").exists()
    finally:
        jax.config.update("jax_compilation_cache_dir", prior)


def test_the_tuner_benchmark_refuses_a_budget_below_a_baselines_first_evaluation():
    from fsmc.app import tuner_bench
    from fsmc.studies import study as fstudy

    loaded = {"paper": fstudy.load(tuner_bench.study_path("paper"))}
    ens = loaded["paper"].values["tune"]["ensemble"]
    with pytest.raises(ValueError, match=rf"--budgets 10 is too small for the cmaes baseline's "
                                         rf"first evaluation on study 'paper' \(ensemble {ens}\)"):
        tuner_bench.check_budgets(loaded, [10, 2000], ("tuned", "cmaes"))
    tuner_bench.check_budgets(loaded, [2000], ("tuned", "cmaes", "tpe", "random"))
