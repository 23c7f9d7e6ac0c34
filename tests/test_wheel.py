"""The wheel carries what the commands need (the default study, the benchmark studies, the
example record), and from a wheel installed in a fresh virtual environment, outside the
checkout, `fsmc tune`, `fsmc sweep STUDY`, `fsmc identify` and `fsmc analyze` run on the
shipped defaults (small sizes). The environment sees the dependencies already installed for
the interpreter running the tests (no network), whether that is a system interpreter or a
virtual environment, and the test checks that `fsmc` itself is imported from the wheel, not
from the checkout."""

import os
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]  # the checkout
SRC = ROOT / "src"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(out), str(ROOT)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, ("pip wheel failed (the offline build needs the dev extras' "
                               f"setuptools):\n{r.stderr[-3000:]}")
    (path,) = out.glob("fsmc-*.whl")
    return path


def dependency_dirs():
    """The running interpreter's site-packages directories: its own, its base interpreter's
    when it is a virtual environment that sees the system site packages, and the user site
    when that is enabled; never the checkout's `src/`. Only the directories themselves, so
    the `.pth` files in them (an editable install of fsmc: `__editable__*.pth` and its
    finder) are not processed in the fresh environment."""
    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    out = []
    for d in map(Path, dirs):
        if d.is_dir() and not d.resolve().is_relative_to(SRC.resolve()) and str(d) not in out:
            out.append(str(d))
    return out


def test_the_wheel_holds_the_default_study_and_the_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for need in ("fsmc/studies/paper.toml", "fsmc/studies/bench/contact24.toml",
                 "fsmc/examples/stage_record.csv", "fsmc/py.typed", "fsmc/tuning/search.py"):
        assert need in names, need
    assert not any(n.startswith(("tests/", "notebooks/")) for n in names)


@pytest.mark.slow
def test_commands_run_from_a_wheel_in_a_fresh_environment(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    # Not system_site_packages=True: from a venv, that would give the *base* interpreter's
    # site-packages, not the venv's with jax and numpy (issue 21). A .pth file lists the
    # running interpreter's site-packages instead, after the fresh environment's own.
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["MPLBACKEND"] = "Agg"
    purelib = subprocess.run([str(py), "-I", "-c",
                              "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(purelib).resolve().is_relative_to(env_dir.resolve()), purelib
    deps = dependency_dirs()
    (Path(purelib) / "fsmc_test_dependencies.pth").write_text("\n".join(deps) + "\n")
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--ignore-installed", "-q",
                        str(wheel)], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "work"
    work.mkdir()

    probe = subprocess.run([str(py), "-c", "import sys, jax, numpy, fsmc; print(fsmc.__file__); "
                            "print(jax.__file__); print(*sys.path, sep='\\n')"], cwd=work,
                           env=env, capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, ("fsmc does not start in the fresh environment:\n"
                                   + probe.stderr[-3000:])
    where, jax_file, *path = probe.stdout.splitlines()
    # jax from the running interpreter's site-packages (from a venv: not its base interpreter's)
    assert any(Path(jax_file).resolve().is_relative_to(Path(d).resolve()) for d in deps), deps
    assert Path(where).resolve().is_relative_to(env_dir.resolve()), where  # the wheel's copy
    assert str(env_dir) in where and str(ROOT) not in where
    assert not any(p and Path(p).resolve().is_relative_to(SRC.resolve()) for p in path), path
    (work / "small.toml").write_text("[scenario]\nhorizon = 0.02\n[tune]\nensemble = 2\n"
                                     "holdout = 2\nsimulations = 120\n")
    # the four commands in one interpreter (each still through the wheel's `fsmc.app.cli`):
    # a fresh interpreter per command would only add its start-up and compilation time
    commands = [["tune", "small.toml", "--out", "tune"],
                ["sweep", "small.toml", "--grid", "C=10:100:2", "--grid", "D=10:100:2", "--keys",
                 "1", "--out", "sweep"],
                ["identify", "--out", "identify"],
                ["analyze", "small.toml", "--out", "analyze"]]
    driver = ("import sys\nfrom fsmc.app import cli\n"
              f"for argv in {commands!r}:\n"
              "    rc = cli.main(argv + ['--no-progress'])\n"
              "    assert rc in (0, None), (argv, rc)\n")
    r = subprocess.run([str(py), "-c", driver], cwd=work, env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "held-out RMS error" in r.stdout
    for f in ("tune/result.json", "sweep/sweep.json", "identify/plant.toml", "analyze/analysis.md"):
        assert (work / f).stat().st_size > 0, f
