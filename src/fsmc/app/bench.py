"""Performance benchmarks of the paper scenario (``fsmc bench``); the gradient and memory
measurements are in `fsmc.app.bench_gradient`.

Everything runs the paper scenario with the quantised sensor and
``Controller(estimator="dob_function")`` in the process's float precision (float32 unless
``jax_enable_x64`` is on). Measured:

1. forward throughput [config-steps/s] of `fsmc.sweep` against the NumPy peer
   (`fsmc.app.numpy_peer`, timed on fewer steps and scaled: its cost per step is constant):
   in this process, on one device pinned to one CPU core (a fresh process whose affinity is
   one core; the NumPy peer runs there too, so both use one core), and on two host devices;
2. the same sweep for other configurations (contact, force observer, nonlinear map, eq. 8,
   the tuner's small batches), relative to the paper configuration;
3. the cost of a gradient over log(C, D, g, g_v) relative to its forward pass, for one run
   (`fsmc.evaluate`) and a leg-first batch: reverse mode through the checkpointed scan and
   forward mode (12 tangents);
4. the memory of the reverse-mode gradient at several horizons: XLA's buffer assignment
   (``memory_analysis``) and the peak resident set of a fresh process;
5. throughput against batch size (a PNG plot with ``--out``).

Nothing here asserts a speed; the numbers are reported. Progress goes to stderr.

Example:
    $ fsmc bench --out results/bench          # full sizes, a table, bench.json, throughput.png
    $ fsmc bench --quick --json                # about a minute, JSON on stdout
"""

from __future__ import annotations

from fsmc.app.args import out_dir

import json
import os
import time
from typing import Any

import numpy as np

from fsmc.app.bench_common import best_time, note, problem, worker_call  # noqa: F401
from fsmc.app.numpy_peer import numpy_metrics

# Problem sizes of the full and the quick benchmark (the quick one takes the same code paths).
FULL = dict(
    forward_batch=4096, forward_steps=10_000, numpy_steps=200, repeats=2,
    config_batch=4096, config_steps=2000, tuner_batch=32,
    grad_batch=256, grad_steps=10_000,
    memory_batch=256, memory_horizons=(1.0, 3.0, 10.0), rss=True,
    batch_sizes=(16, 64, 256, 1024, 4096), batch_steps=2000, batch_numpy_steps=100,
    workers=True,  # fresh processes: one core, two host devices, peak RSS
    axes_batch=1024, axes_steps=2000, real_axis_rows="each",
    compile_steps=(150, 151, 3000, 10_000), compile_repeats=3,
)
QUICK = dict(
    forward_batch=512, forward_steps=1000, numpy_steps=50, repeats=1,
    config_batch=256, config_steps=300, tuner_batch=32,
    grad_batch=16, grad_steps=1000,
    memory_batch=16, memory_horizons=(0.05, 0.1, 0.2), rss=True,
    batch_sizes=(16, 64, 256), batch_steps=300, batch_numpy_steps=30, workers=True,
    axes_batch=64, axes_steps=300, real_axis_rows="combined",
    compile_steps=(150, 151), compile_repeats=1,
)


def scenario_disturbance(scenario, key) -> np.ndarray:
    """The total disturbance (N, n) [N] that `fsmc.simulate` applies for ``key``: the
    scenario's deterministic ``f_dis`` plus its held white noise, drawn as the simulator
    draws it (split the key; standard normals of shape (blocks, n) from the first half, each
    held ``dis_hold`` samples), so that the NumPy peer is fed exactly the same forces."""
    import jax

    n, hold = scenario.n_steps, scenario.dis_hold
    dis_key = jax.random.split(key)[0]
    dtype = np.asarray(scenario.q_ref).dtype
    normals = np.asarray(jax.random.normal(dis_key, (-(-n // hold), scenario.n), dtype))
    mixed = normals @ np.asarray(scenario.dis_mix, dtype).T
    held = float(scenario.dis_std) * np.repeat(mixed, hold, axis=0)[:n]
    return np.asarray(scenario.f_dis) + held


# --- Shared set-up ------------------------------------------------------------------------


def _sweep_fn(plant, gains, scenario, ctrl, key, environment=None):
    import jax

    import fsmc

    keys = jax.random.split(key, 1)
    b = gains.C.shape[0]
    return lambda: fsmc.sweep(plant, gains, scenario, controller=ctrl, keys=keys,
                              metrics=("rms_error", "rms_force"), chunk_size=b, progress=False,
                              environment=environment)


def _rate(fn, configs: int, steps: int, repeats: int) -> tuple[float, Any]:
    fn()  # compile
    t, out = best_time(fn, repeats)
    return configs * steps / t, out


def _numpy_rate(batch: int, steps: int, dtype) -> float:
    plant, gains, short, _, key = problem(batch, steps)
    import jax

    f_dis = scenario_disturbance(short, jax.random.split(key, 1)[0])
    t, _ = best_time(lambda: numpy_metrics(plant, gains, short, f_dis, dtype=dtype), 1)
    return batch * steps / t


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def _dtype():
    import jax

    return np.float64 if jax.config.jax_enable_x64 else np.float32


# --- 1. Forward throughput ----------------------------------------------------------------


def bench_forward(batch: int, steps: int, numpy_steps: int, repeats: int = 2,
                  workers: bool = True) -> dict:
    """`fsmc.sweep` against `numpy_metrics`: here, on one core, on two host devices."""
    import jax

    plant, gains, scenario, ctrl, key = problem(batch, steps)
    note(f"forward: fsmc.sweep {batch} x {steps} in this process")
    rate, swept = _rate(_sweep_fn(plant, gains, scenario, ctrl, key), batch, steps, repeats)
    note(f"forward: NumPy peer {batch} x {numpy_steps}")
    np_rate = _numpy_rate(batch, numpy_steps, _dtype())
    # agreement on the NumPy horizon (the same gains, key and disturbance)
    short = problem(batch, numpy_steps)[2]
    f_dis = scenario_disturbance(short, jax.random.split(key, 1)[0])
    ref = numpy_metrics(plant, gains, short, f_dis, dtype=_dtype())
    jax_short = _sweep_fn(plant, gains, short, ctrl, key)()
    out = dict(
        batch=batch, steps=steps, dtype=np.dtype(_dtype()).name, devices=jax.device_count(),
        jax_config_steps_per_s=rate, numpy_config_steps_per_s=np_rate,
        speedup_vs_numpy=rate / np_rate,
        rms_error_median=float(np.median(swept["rms_error"])),
        numpy_agreement_rms_error=_rel(jax_short["rms_error"][:, 0], ref["rms_error"]),
        numpy_agreement_rms_force=_rel(jax_short["rms_force"][:, 0], ref["rms_force"]),
        note=f"NumPy timed on {numpy_steps} steps and scaled (cost per step is constant); the "
             "one-core figures are a fresh process whose CPU affinity is one core, NumPy "
             "included; agreement is the max relative difference on the NumPy horizon")
    if not workers:
        return out
    spec = dict(task="forward", batch=batch, steps=steps, numpy_steps=numpy_steps, repeats=repeats)
    note("forward: one device on one core (fresh process)")
    one = worker_call(spec, devices=1, cores=1)
    note("forward: two host devices (fresh process)")
    two = worker_call(spec, devices=2)
    return dict(out,
        one_core=one, one_core_speedup_vs_numpy=one["rate"] / one["numpy_rate"],
        two_devices=two, two_devices_speedup_vs_numpy=two["rate"] / one["numpy_rate"],
        two_over_one_device=two["rate"] / one["rate"],
        two_vs_one_max_rel_diff=_rel(two["rms_error"], one["rms_error"]))


# --- 2. Other configurations --------------------------------------------------------------


def bench_configurations(batch: int, steps: int, tuner_batch: int, repeats: int = 2,
                         real_axis_rows: str = "each") -> dict:
    """Sweep throughput of other configurations relative to the paper configuration
    (``real_axis_rows``: "each" term of a real axis alone and combined, or "combined" only)."""
    import jax.numpy as jnp

    import fsmc

    plant, gains, scenario, ctrl, key = problem(batch, steps)
    touching = fsmc.Environment.create(position=[1e-6, 1.5e-6, 0.5e-6], stiffness=1e6, damping=1e3)
    bent = fsmc.FunctionMap.nonlinear(lambda q: jnp.stack(
        [q[0] + q[1] + q[2], q[0] - q[1] + 1e-3 * q[2] ** 2, q[0] - q[2]]))
    cases = {
        "paper (dob_function)": (ctrl, None, batch),
        "contact (exact, legs on the surface)": (ctrl, touching, batch),
        "force observer": (fsmc.Controller(force_sensor="observer"), None, batch),
        "contact + observer": (fsmc.Controller(force_sensor="observer"), touching, batch),
        "nonlinear function map": (fsmc.Controller(function_map=bent), None, batch),
        "eq. 8 (previous)": (fsmc.Controller(estimator="previous"), None, batch),
        f"paper, tuner batch of {tuner_batch}": (ctrl, None, tuner_batch),
    }
    # real axes (a lead-screw resonance of ~550 Hz, a 500 Hz current loop, delays)
    compliant = plant.replace(load_mass=300.0, coupling_stiffness=3e9, coupling_damping=2e4)
    lagging = plant.replace(actuator_bandwidth=2 * 3.141592653589793 * 500.0)
    real = compliant.replace(actuator_bandwidth=2 * 3.141592653589793 * 500.0)
    plants = {"two-inertia axes": compliant, "actuator lag": lagging,
              "computation delay of 1 sample": plant,
              "two-inertia + lag + delay of 2": real}
    if real_axis_rows == "each":
        cases.update({
            "two-inertia axes": (ctrl, None, batch),
            "actuator lag": (ctrl, None, batch),
            "computation delay of 1 sample": (ctrl.replace(delay=1), None, batch),
        })
    cases["two-inertia + lag + delay of 2"] = (ctrl.replace(delay=2), None, batch)
    rows = {}
    for name, (c, env, b) in cases.items():
        note(f"configurations: {name}")
        g = problem(b, steps)[1]
        rows[name] = _rate(_sweep_fn(plants.get(name, plant), g, scenario, c, key, env), b,
                           steps, repeats)[0]
    # the paper loop once more at the end: this machine's speed drifts by tens of percent over
    # a minute, so each configuration is compared with the geometric mean of the paper rate
    # before and after, and the drift between the two is reported with them
    note("configurations: paper (dob_function), again")
    again = _rate(_sweep_fn(plant, problem(batch, steps)[1], scenario, ctrl, key, None), batch,
                  steps, repeats)[0]
    first = rows["paper (dob_function)"]
    base = (first * again) ** 0.5
    return dict(batch=batch, steps=steps, config_steps_per_s=rows,
                relative_to_paper={k: v / base for k, v in rows.items()},
                paper_rate_after_over_before=again / first)


# --- 5. Throughput against batch size -----------------------------------------------------


def bench_batch_sizes(sizes, steps: int, numpy_steps: int) -> dict:
    rows = []
    for b in sizes:
        plant, gains, scenario, ctrl, key = problem(b, steps)
        note(f"batch sizes: B = {b}")
        rate = _rate(_sweep_fn(plant, gains, scenario, ctrl, key), b, steps, 2)[0]
        rows.append(dict(batch=b, jax_config_steps_per_s=rate,
                         numpy_config_steps_per_s=_numpy_rate(b, numpy_steps, _dtype())))
    return dict(steps=steps, numpy_steps=numpy_steps, rows=rows)


def plot_batch_sizes(result: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogLocator, NullFormatter

    rows = result["rows"]
    b = [r["batch"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.loglog(b, [r["jax_config_steps_per_s"] for r in rows], "o-", label="fsmc.sweep (JAX)")
    ax.loglog(b, [r["numpy_config_steps_per_s"] for r in rows], "s--", label="NumPy peer")
    ax.set_xticks(b, [str(v) for v in b])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_locator(LogLocator(base=10))
    ax.set_xlabel("batch size [gain sets]")
    ax.set_ylabel("throughput [configuration-steps/s]")
    ax.set_title(f"Forward throughput, paper scenario, {result['steps']} steps")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --- Fresh processes ----------------------------------------------------------------------


def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _worker(spec: dict) -> None:
    """Entry point of the benchmark subprocesses; prints one JSON line."""
    if spec.get("cores"):  # before JAX starts its thread pool, which inherits the affinity
        allowed = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(allowed[: spec["cores"]]))
    import jax

    if spec.get("x64"):
        jax.config.update("jax_enable_x64", True)
    if spec["task"] == "forward":
        plant, gains, scenario, ctrl, key = problem(spec["batch"], spec["steps"])
        rate, out = _rate(_sweep_fn(plant, gains, scenario, ctrl, key), spec["batch"],
                          spec["steps"], spec.get("repeats", 2))
        result = dict(devices=jax.device_count(), cores=len(os.sched_getaffinity(0)), rate=rate,
                      numpy_rate=_numpy_rate(spec["batch"], spec["numpy_steps"], _dtype()),
                      rms_error=out["rms_error"][:, 0].tolist())
    elif spec["task"] == "rss":
        from fsmc.app.bench_gradient import gradient_fns, log_params

        plant, gains, scenario, ctrl, key = problem(spec["batch"], spec["steps"])
        lp = log_params(gains, spec["batch"])
        compiled = gradient_fns(plant, scenario, ctrl, key, spec["batch"])["reverse"].lower(lp).compile()
        before = _rss_mb()
        compiled(lp).block_until_ready()
        # peak RSS of the whole process: runtime, compilation and the run (whichever is
        # largest); rss_before_run_mb is the peak up to the end of compilation
        result = dict(batch=spec["batch"], steps=spec["steps"], rss_before_run_mb=before,
                      peak_rss_mb=_rss_mb())
    elif spec["task"] == "tuner_wall":
        from fsmc.app.tuner_bench import time_calls

        result = time_calls(spec["study"], spec["method"], spec["budget"])
    else:
        raise ValueError(f"unknown bench task {spec['task']!r}")
    print(json.dumps(result))


# --- Driver -------------------------------------------------------------------------------


def run_benchmarks(sizes: dict = FULL, out: str | None = None) -> dict:
    """All measurements at ``sizes`` (`FULL` or `QUICK`, or a dict of the same keys); with
    ``out`` also writes ``bench.json`` and ``throughput.png`` there."""
    import jax

    from fsmc.app.bench_gradient import bench_gradient, bench_memory

    t0 = time.perf_counter()
    result = dict(
        platform=jax.devices()[0].platform, device=str(jax.devices()[0].device_kind),
        device_count=jax.device_count(), dtype="float64" if jax.config.jax_enable_x64 else "float32",
        jax_version=jax.__version__, cpu_count=len(os.sched_getaffinity(0)),
        scenario="paper_scenario, quantised sensor, Controller(estimator='dob_function')",
    )
    workers = sizes.get("workers", True)
    result["forward"] = bench_forward(sizes["forward_batch"], sizes["forward_steps"],
                                      sizes["numpy_steps"], sizes["repeats"], workers)
    result["configurations"] = bench_configurations(sizes["config_batch"], sizes["config_steps"],
                                                    sizes["tuner_batch"], sizes["repeats"],
                                                    sizes.get("real_axis_rows", "each"))
    result["gradient"] = bench_gradient(sizes["grad_batch"], sizes["grad_steps"], sizes["repeats"])
    result["memory"] = bench_memory(sizes["memory_batch"], sizes["memory_horizons"],
                                    sizes["rss"] and workers)
    result["batch_sizes"] = bench_batch_sizes(sizes["batch_sizes"], sizes["batch_steps"],
                                              sizes["batch_numpy_steps"])
    from fsmc.app.bench_axes import bench_axes

    if "axes_batch" in sizes:
        result["axes"] = bench_axes(sizes["axes_batch"], sizes["axes_steps"], sizes["repeats"],
                                    **({"axes": sizes["axes"]} if "axes" in sizes else {}))
    if "compile_steps" in sizes:  # last: it empties this process's compiled programs
        from fsmc.app.bench_gradient import bench_compile

        result["compile"] = bench_compile(sizes["compile_steps"], sizes.get("compile_repeats", 1))
    result["wall_seconds"] = time.perf_counter() - t0
    if out is not None:
        os.makedirs(out, exist_ok=True)
        result["plot"] = plot_batch_sizes(result["batch_sizes"], os.path.join(out, "throughput.png"))
        with open(os.path.join(out, "bench.json"), "w") as fh:
            json.dump(result, fh, indent=2)
    return result


def _si(x: float) -> str:
    return f"{x:.3g}"


def format_table(r: dict) -> str:
    """The headline numbers as a plain-text table."""
    f, c, g, m = r["forward"], r["configurations"], r["gradient"], r["memory"]
    mib = lambda x: f"{x / 2**20:.1f} MiB"
    row = lambda label, value: f"{label:62s} {value}"
    lines = [f"fsmc bench: {r['platform']} x{r['device_count']} ({r['device']}), {r['dtype']}, "
             f"jax {r['jax_version']}, {r['cpu_count']} CPU cores, {r['wall_seconds']:.0f} s", "",
             row("measurement", "value"), "-" * 62 + " " + "-" * 16]
    sweep = f"fsmc.sweep {f['batch']} x {f['steps']}"
    lines += [
        row(f"forward: {sweep}, this process [config-steps/s]", _si(f["jax_config_steps_per_s"])),
        row("forward: NumPy peer, this process [config-steps/s]", _si(f["numpy_config_steps_per_s"])),
        row("forward: this process / NumPy", f"{f['speedup_vs_numpy']:.1f}x"),
    ]
    if "one_core" in f:
        lines += [
            row("forward: NumPy peer on one core [config-steps/s]", _si(f["one_core"]["numpy_rate"])),
            row(f"forward: {sweep}, one device on one core [config-steps/s]", _si(f["one_core"]["rate"])),
            row("forward: one device on one core / NumPy on that core",
                f"{f['one_core_speedup_vs_numpy']:.1f}x"),
            row(f"forward: {sweep}, two host devices [config-steps/s]", _si(f["two_devices"]["rate"])),
            row("forward: two host devices / NumPy on one core",
                f"{f['two_devices_speedup_vs_numpy']:.1f}x"),
            row("forward: max rel. diff. of rms_error, two vs one device",
                f"{f['two_vs_one_max_rel_diff']:.1e}")]
    lines.append(row("forward: max rel. diff. of rms_error, JAX vs NumPy",
                     f"{f['numpy_agreement_rms_error']:.1e}"))
    for name, rel in c["relative_to_paper"].items():
        lines.append(row(f"configuration ({c['steps']} steps): {name} / paper",
                         f"{rel:.2f} ({_si(c['config_steps_per_s'][name])}/s)"))
    lines.append(row(f"configuration ({c['steps']} steps): paper rate, measured again last / first",
                     f"{c['paper_rate_after_over_before']:.2f}"))
    for label, gg in g.items():
        what = f"gradient, {'one run (evaluate)' if label == 'one_run' else 'batch of ' + str(gg['batch'])} x {gg['steps']}"
        lines.append(row(f"{what}: reverse / forward", f"{gg['reverse_over_forward']:.2f}x"))
        lines.append(row(f"{what}: forward mode (12 tangents) / forward", f"{gg['jacfwd_over_forward']:.2f}x"))
    for h in m["horizons"]:
        rev = h["reverse"]
        lines.append(row(f"memory {m['batch']} x {h['steps']}: reverse gradient, compiled peak (temp)",
                         f"{mib(rev['peak_bytes'])} ({mib(rev['temp_bytes'])})"))
    if "rss_reverse" in m:
        rs = m["rss_reverse"]
        lines.append(row(f"memory: whole-process peak RSS, reverse, {rs['batch']} x {rs['steps']}",
                         f"{rs['peak_rss_mb']:.0f} MiB"))
    for c in r.get("compile", {}).get("rows", []):
        pad = f", {c['padded_steps']} padded" if c["padded_steps"] else ""
        lines.append(row(f"compile, one run of {c['steps']} samples (segment {c['segment']}{pad}): "
                         "forward / gradient",
                         f"{c['forward_seconds']:.2f} s / {c['reverse_seconds']:.2f} s, "
                         f"{c['forward_fusions']} fusions"))
    if "axes" in r:
        from fsmc.app.bench_axes import format_rows

        lines += format_rows(r["axes"], row, _si)
    lines += ["", "throughput vs batch size [config-steps/s]:  B   fsmc.sweep   NumPy"]
    for b in r["batch_sizes"]["rows"]:
        lines.append(f"{'':43s}{b['batch']:5d}   {_si(b['jax_config_steps_per_s']):10s} "
                     f"{_si(b['numpy_config_steps_per_s'])}")
    if r.get("plot"):
        lines.append(f"plot: {r['plot']}")
    return "\n".join(lines)


def _run_bench(args) -> int:
    if args.tuners:
        from fsmc.app import tuner_bench

        return tuner_bench.run_from_args(args)
    result = run_benchmarks(QUICK if args.quick else FULL, out=args.out)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


def add_parser(subparsers) -> None:
    """Register ``fsmc bench`` (``--json``, ``--quick``, ``--out DIR``)."""
    p = subparsers.add_parser(
        "bench", help="measure throughput, gradient cost and memory of the simulator",
        description="Benchmark the paper scenario: forward sweep throughput against a NumPy "
        "implementation (in this process, on one core, on two host devices), other "
        "configurations, gradient cost and memory, throughput against batch size. "
        "Progress on stderr.")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quick", action="store_true",
                   help="small sizes (about a minute), same code paths")
    p.add_argument("--out", type=out_dir, default=None, metavar="DIR",
                   help="also write bench.json and throughput.png to DIR (with --tuners: "
                   "tuners.json, tuners.md, tuners_convergence.png)")
    t = p.add_argument_group("the tuner benchmark (fsmc.app.tuner_bench)")
    t.add_argument("--tuners", action="store_true",
                   help="benchmark fsmc.tune against CMA-ES, TPE and random search instead")
    t.add_argument("--budgets", default=None, metavar="LIST",
                   help="simulations per run (default: 2000,8000; with --equal-time 2000)")
    t.add_argument("--seeds", type=int, default=4, metavar="N", help="seeds per study and budget")
    t.add_argument("--first-seed", type=int, default=0, metavar="K",
                   help="the first seed (seeds K .. K + N - 1; default 0), for fresh seeds "
                   "beside an earlier run's")
    t.add_argument("--studies", default=None, metavar="LIST",
                   help=f"studies (default: {','.join(__import__('fsmc.app.tuner_bench', fromlist=['x']).STUDIES)})")
    t.add_argument("--methods", default=None, metavar="LIST",
                   help="methods (default: tuned,cmaes,tpe,random; with --wall tuned,cmaes)")
    t.add_argument("--highdim", action="store_true", help="add the 24-parameter contact study")
    t.add_argument("--wall", action="store_true",
                   help="instead: wall time of each method in a fresh process, first call and "
                   "warm, per budget and device count (default study; --methods tuned,cmaes)")
    t.add_argument("--equal-time", action="store_true",
                   help="instead: each baseline gets the wall time fsmc.tune took on the same "
                   "seed (one --budgets value, fsmc.tune's; --methods tuned,cmaes,tpe)")
    t.add_argument("--devices", default="1,2", metavar="LIST",
                   help="with --wall: host device counts to run on (default: %(default)s)")
    t.add_argument("--holdout", type=int, default=__import__('fsmc.app.tuner_bench', fromlist=['x']).HOLDOUT,
                   metavar="N", help="held-out keys every method is scored on (default: %(default)s)")
    p.set_defaults(func=_run_bench, parser=p)
