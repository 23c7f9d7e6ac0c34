"""Gradient cost and memory for ``fsmc bench``: reverse mode through the checkpointed scan
and forward mode, for one run (`fsmc.evaluate`) and a leg-first batch; and the time XLA
takes to compile the loop and its gradient."""

from __future__ import annotations

import time

import numpy as np

from fsmc.app.bench_common import best_time, note, problem, worker_call

# --- Gradient cost ---------------------------------------------------------------------


def gradient_fns(plant, scenario, ctrl, key, batch: int | None, segment=None) -> dict:
    """Jitted functions of log(C, D, g, g_v): (4, 3) for one run (``batch`` None) or
    (B, 4, 3) for a leg-first batch. ``forward``: the summed RMS errors; ``reverse``: its
    gradient (checkpointed scan); ``jacfwd``: the same gradient by forward mode (12 one-hot
    tangents, each applied to every configuration at once)."""
    import jax
    import jax.numpy as jnp

    import fsmc
    from fsmc.rollout.evaluation import rollout_metrics

    base = fsmc.paper_gains()
    if batch is not None:
        base = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch, 3)), base)

    def per_run(lp):
        p = jnp.exp(lp)
        g = base.replace(C=p[..., 0, :], D=p[..., 1, :], g=p[..., 2, :], g_v=p[..., 3, :])
        return rollout_metrics(plant, g, scenario, key, None, ctrl, segment,
                               metrics=("rms_error",))["rms_error"]

    total = lambda lp: jnp.sum(per_run(lp))

    def forward_mode(lp):
        # configurations are independent: one jvp per one-hot direction (i, j), applied to
        # every configuration at once, gives entry (i, j) of every configuration's gradient
        eye = jnp.eye(12, dtype=lp.dtype).reshape((12,) + (1,) * (lp.ndim - 2) + (4, 3))
        tangents = jnp.broadcast_to(eye, (12,) + lp.shape)
        cols = jax.vmap(lambda t: jax.jvp(per_run, (lp,), (t,))[1])(tangents)  # (12, *B)
        return jnp.moveaxis(cols, 0, -1).reshape(lp.shape)

    return {"forward": jax.jit(total), "reverse": jax.jit(jax.grad(total)),
            "jacfwd": jax.jit(forward_mode)}


def log_params(gains, batch: int | None):
    """log(C, D, g, g_v): (B, 4, 3), or (4, 3) of the first gain set for one run."""
    import jax.numpy as jnp

    lp = jnp.log(jnp.stack([gains.C, gains.D, gains.g, gains.g_v], axis=1))  # (B, 4, 3)
    return lp[0] if batch is None else lp


def bench_gradient(batch: int, steps: int, repeats: int = 2) -> dict:
    """Forward objective and its gradient in both modes, for one run and a batch."""
    out = {}
    for label, b in (("one_run", None), ("batch", batch)):
        plant, gains, scenario, ctrl, key = problem(b or 1, steps)
        lp = log_params(gains, b)
        fns = gradient_fns(plant, scenario, ctrl, key, b)
        times, grads = {}, {}
        for name, fn in fns.items():
            note(f"gradient: {name}, {label} ({b or 1} x {steps})")
            fn(lp).block_until_ready()
            times[name], grads[name] = best_time(lambda: fn(lp).block_until_ready(), repeats)
        g_rev, g_fwd = np.asarray(grads["reverse"]), np.asarray(grads["jacfwd"])
        out[label] = dict(
            batch=b or 1, steps=steps, forward_seconds=times["forward"],
            reverse_seconds=times["reverse"], jacfwd_seconds=times["jacfwd"],
            reverse_over_forward=times["reverse"] / times["forward"],
            jacfwd_over_forward=times["jacfwd"] / times["forward"],
            # relative to the largest gradient entry (single entries may be near zero)
            reverse_vs_jacfwd_max_rel_diff=float(np.max(np.abs(g_rev - g_fwd)) / np.max(np.abs(g_fwd))))
    return out


# --- Gradient memory -------------------------------------------------------------------


def _compiled_peak(fn, arg) -> dict:
    m = fn.lower(arg).compile().memory_analysis()
    return dict(peak_bytes=int(m.peak_memory_in_bytes), temp_bytes=int(m.temp_size_in_bytes))


def bench_memory(batch: int, horizons, rss: bool = True) -> dict:
    """Compiled buffer sizes of the reverse-mode gradient per horizon, and the peak RSS of a
    fresh process computing it at the longest horizon."""
    rows = []
    for horizon in horizons:
        steps = int(round(horizon / 1e-4))
        plant, gains, scenario, ctrl, key = problem(batch, steps)
        note(f"memory: compiling the gradient {batch} x {steps}")
        fn = gradient_fns(plant, scenario, ctrl, key, batch)["reverse"]
        rows.append(dict(horizon_s=horizon, steps=steps, reverse=_compiled_peak(fn, log_params(gains, batch))))
    out = dict(batch=batch, horizons=rows,
               measures="XLA buffer assignment of one call: peak_bytes = the live buffers' "
                        "high-water mark (arguments, outputs, temporaries)")
    if rss:
        steps = int(round(max(horizons) / 1e-4))
        note(f"memory: peak RSS of a fresh process, reverse gradient {batch} x {steps}")
        out["rss_reverse"] = worker_call({"task": "rss", "batch": batch, "steps": steps})
    return out


# --- Compile time ----------------------------------------------------------------------


def bench_compile(steps=(150, 151, 3000), repeats: int = 3) -> dict:
    """Seconds XLA takes to compile one run of the paper loop (`gradient_fns`' ``forward``:
    running sums through the checkpointed scan) and its reverse-mode gradient, per horizon of
    ``steps`` samples, with the fusions (XLA's kernels) of the compiled forward program. Each
    compile starts from empty caches, the persistent compilation cache off; median of
    ``repeats``. Run it last: it empties this process's caches."""
    import jax

    from fsmc.rollout.driver import default_segment, padded_steps

    rows = []
    cache = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        for n in steps:
            plant, gains, scenario, ctrl, key = problem(1, int(n))
            lp = log_params(gains, None)
            fns = gradient_fns(plant, scenario, ctrl, key, None)
            seg = default_segment(int(n))
            row = dict(steps=int(n), segment=seg, padded_steps=padded_steps(n, seg))
            for name in ("forward", "reverse"):
                note(f"compile: {name}, {n} samples")
                times = []
                for _ in range(max(1, repeats)):
                    jax.clear_caches()
                    lowered = fns[name].lower(lp)
                    t0 = time.perf_counter()
                    compiled = lowered.compile()
                    times.append(time.perf_counter() - t0)
                row[f"{name}_seconds"] = float(np.median(times))
                if name == "forward":
                    row["forward_fusions"] = compiled.as_text().count(" fusion(")
            rows.append(row)
    finally:
        jax.config.update("jax_enable_compilation_cache", cache)
        jax.clear_caches()
    return dict(repeats=repeats, rows=rows,
                measures="lower(...).compile() of one paper-loop run (float per the process), "
                         "median over repeats, each after jax.clear_caches()")
