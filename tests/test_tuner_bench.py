"""`fsmc bench --tuners` on a tiny study: every method runs every seed within its budget, the
table and the files agree with the runs, bad options are refused before any work."""

import json

import numpy as np
import pytest

from fsmc.app import cli, tuner_bench

TINY = "[scenario]\nhorizon = 0.02\n[tune]\nensemble = 2\nholdout = 2\n"


def test_tiny_benchmark_writes_table_json_and_figure(tmp_path):
    study = tmp_path / "tiny.toml"
    study.write_text(TINY)
    r = tuner_bench.run([str(study)], [120], 2, ["tuned", "random"], out=tmp_path / "out",
                        progress=False, holdout=3)
    assert len(r["runs"]) == 4 and all(x["simulations"] <= 120 for x in r["runs"])
    assert all(len(x["objective_members"]) == 3 for x in r["runs"])
    # the paired comparison: the mean over seeds of the per-key log differences
    (pr,) = r["paired"]
    assert pr["against"] == "random"
    per_seed = [100 * np.mean(np.log(t["objective_members"]) - np.log(b["objective_members"]))
                for t, b in zip(*[[x for x in r["runs"] if x["method"] == m] for m in ("tuned", "random")])]
    np.testing.assert_allclose(pr["per_seed_percent"], per_seed)
    assert pr["mean_percent"] == pytest.approx(np.mean(per_seed))
    rows = {x["method"]: x for x in r["rows"]}
    for m in ("tuned", "random"):
        errs = [x["rms_error"] for x in r["runs"] if x["method"] == m]
        assert rows[m]["mean_rms_error"] == pytest.approx(np.mean(errs))
        assert rows[m]["spread_rms_error"] == pytest.approx(np.ptp(errs))
    saved = json.loads((tmp_path / "out" / "tuners.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(r["rows"]))
    assert (tmp_path / "out" / "tuners_convergence.png").read_bytes()[:4] == b"\x89PNG"
    # fresh seeds beside an earlier run's: seed 1 alone is the earlier run's seed 1
    later = tuner_bench.run([str(study)], [120], 1, ["random"], progress=False, holdout=3,
                            first_seed=1)
    (again,) = later["runs"]
    earlier = next(x for x in r["runs"] if x["method"] == "random" and x["seed"] == 1)
    assert again["seed"] == 1 and again["objective_members"] == earlier["objective_members"]


@pytest.mark.parametrize("argv, match", [
    (["--budgets", "0"], "--budgets"), (["--seeds", "0"], "--seeds"),
    (["--studies", "nope"], "unknown benchmark study 'nope'"), (["--methods", "sgd"], "--methods"),
    (["--holdout", "0"], "--holdout"), (["--wall", "--devices", "0"], "--devices"),
    (["--first-seed", "-1"], "--first-seed"),
    (["--wall", "--devices", "two"], "got 'two'"), (["--wall", "--methods", "sgd"], "--methods"),
    (["--equal-time", "--budgets", "100,200"], "one budget"),
    (["--equal-time", "--methods", "cmaes"], "must include 'tuned'"),
])
def test_bad_options_are_refused(argv, match, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "--tuners"] + argv)
    assert exc.value.code == 2 and match in capsys.readouterr().err


def test_wall_time_rows_ratios_and_scaling(tmp_path, monkeypatch):
    """`wall_times` runs each (method, device count) in its own process; here those processes
    are replaced by in-process `time_calls` (the same function the worker runs) labelled with
    the device count, so that the table's ratios can be checked against its rows."""
    from fsmc.app import bench_common

    study = tmp_path / "tiny.toml"
    study.write_text(TINY)
    calls = []

    def fake_worker(spec, devices=None):
        calls.append((spec["task"], spec["method"], devices))
        return dict(tuner_bench.time_calls(spec["study"], spec["method"], spec["budget"]),
                    devices=devices)

    monkeypatch.setattr(bench_common, "worker_call", fake_worker)
    r = tuner_bench.wall_times([str(study)], [60], ["tuned", "random"], devices=(1, 2),
                               progress=False)
    assert sorted(calls) == sorted(("tuner_wall", m, d) for m in ("tuned", "random")
                                   for d in (1, 2))
    by = {(x["method"], x["devices"]): x for x in r["rows"]}
    assert all(x["simulations"] <= 60 and x["first_s"] > 0 and x["warm_s"] > 0
               for x in r["rows"])
    for q in r["ratios"]:
        assert q["against"] == "random"
        d = q["devices"]
        assert q["first"] == pytest.approx(by["tuned", d]["first_s"] / by["random", d]["first_s"])
        assert q["warm"] == pytest.approx(by["tuned", d]["warm_s"] / by["random", d]["warm_s"])
    for q in r["scaling"]:
        m = q["method"]
        assert q["warm"] == pytest.approx(by[m, 1]["warm_s"] / by[m, 2]["warm_s"])
    assert len(r["ratios"]) == 2 and len(r["scaling"]) == 2
    assert "fsmc.tune / baseline" in r["table"] and "1 -> 2 devices" in r["table"]


def test_equal_time_gives_each_baseline_the_tuners_wall_time(tmp_path):
    study = tmp_path / "tiny.toml"
    study.write_text(TINY)
    r = tuner_bench.equal_time([str(study)], 60, 1, ["tuned", "random"], holdout=3,
                               progress=False)
    by = {x["method"]: x for x in r["runs"]}
    assert by["tuned"]["simulations"] <= 60
    # random search, with no simulation budget, keeps drawing batches until fsmc.tune's wall
    # time is spent (then it stops: this call returned): more than the tuner's budget
    assert by["random"]["simulations"] > 60
    (pr,) = r["paired"]
    assert pr["against"] == "random" and len(pr["per_seed_percent"]) == 1
    assert "equal wall time" in r["table"]


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "10", True])
def test_a_bad_wall_time_budget_is_refused(bad):
    import fsmc
    from fsmc.tuning.search import deadline

    with pytest.raises(ValueError, match="wall_time_s"):
        deadline(bad)
    with pytest.raises(ValueError, match="wall_time_s"):
        fsmc.baseline("random", fsmc.paper_plant(), fsmc.paper_gains(),
                      fsmc.paper_scenario(horizon=0.01), simulations=10, wall_time_s=bad)


def test_a_spent_wall_time_starts_no_generation(tmp_path):
    import fsmc

    res = fsmc.baseline("cmaes", fsmc.paper_plant(), fsmc.paper_gains(),
                        fsmc.paper_scenario(horizon=0.01), simulations=1000, ensemble=2,
                        holdout=2, wall_time_s=1e-9)
    assert res.simulations == 0
