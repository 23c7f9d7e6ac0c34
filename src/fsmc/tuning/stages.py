"""The stages of `fsmc.tune` (the module docstring of `fsmc.tuning.search` describes them):
the global CMA-ES, the probe of the pathwise gradient, the gradient refinement and the
selection, spending one budget through a `fsmc.tuning.problem.Problem`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.tuning import cmaes as cj
from fsmc.tuning import gradients as gr
from fsmc.tuning.problem import Problem, member_keys, training_stream

SELECT_SHARE = 0.05
SELECT_MEMBERS = 16
SIGMA0 = 0.3
LR_MAX, LR_MIN = 0.05, 0.005
PROBE_MEMBERS = 4
PROBE_GAP = 0.15
MAX_FAILED_PROBES = 2
TRUST_STREAK = 3
MONITOR_MEMBERS = 2
BACKTRACK_TOL = 0.05
MARGIN = 2.0
EXPLORE_GENERATIONS = 25
EXPLORE_SHARE = 1 / 3



class KeyStream:
    """Consecutive fresh ensembles of the run's training stream."""

    def __init__(self, key):
        self.stream, self.i = training_stream(key), 0

    def next(self, size):
        self.i += 1
        return member_keys(self.stream, self.i, size)


def global_members(E: int, generations: int, spent: int, budget: int) -> int:
    """Members per CMA-ES generation: a quarter of the ensemble for the first
    ``EXPLORE_GENERATIONS`` generations (within the first third of the budget: the search
    still moves far, and more generations beat less noise there), half of it until half the
    budget is spent, the whole ensemble after (near the optimum the ranking is decided by
    noise; README "Tuning" has the measurements)."""
    if E <= 1:
        return 1
    if generations < EXPLORE_GENERATIONS and spent < EXPLORE_SHARE * budget:
        f = 0.25
    elif spent < 0.5 * budget:
        f = 0.5
    else:
        f = 1.0
    return max(2, int(round(f * E)))


class _CMA:
    """One CMA-ES run and its history (points in the tuned space via ``expand``)."""

    def __init__(self, d, lam, mean, sigma, key, expand, cov=None):
        self.expand = expand
        self.p = cj.params(d, lam)
        self.state = cj.init(mean, sigma, key, cov)
        self.U, self.L, self.means, self.medians = [], [], [], []

    def generation(self, P, keys, E):
        self.state, x = cj.ask_jit(self.state, self.p)
        xc, pen = cj.repair(x)
        L = P.loss(self.expand(xc), keys.next(E))
        self.state = cj.tell_jit(self.state, self.p, x, jnp.asarray(L + pen, jnp.float32))
        self.U.append(xc), self.L.append(L)
        self.means.append(np.asarray(self.state.mean))
        fin = L[np.isfinite(L)]
        self.medians.append(float(np.median(fin)) if len(fin) else np.inf)
        return L

    def stalled(self):
        if float(self.state.sigma) < 2e-3:
            return "sigma"
        m = self.medians
        if len(m) > 30 and min(m[-15:]) > min(m[:-15]) + 0.02:
            return "stall"
        return None

    def mean(self):
        return self.expand(cj.answer(self.state)[None])[0]

    def average(self):
        k = max(1, len(self.means) // 4)
        return self.expand(np.clip(np.mean(self.means[-k:], axis=0), 0.0, 1.0)[None])[0]


class Trace:
    """Best training loss and the incumbent point against simulations spent."""

    def __init__(self, P, bar):
        self.P, self.bar = P, bar
        self.sims, self.best, self.points = [], [], []
        self.best_loss, self.all_diverged = np.inf, True

    def add(self, losses, incumbent):
        losses = np.asarray(losses)
        if np.any(np.isfinite(losses)):
            self.all_diverged = False
            self.best_loss = min(self.best_loss, float(np.min(losses)))
        self.sims.append(self.P.simulations)
        self.best.append(self.best_loss)
        self.points.append(np.asarray(incumbent, dtype=float))
        if self.bar is not None:
            self.bar.n = min(self.P.simulations, self.bar.total)
            self.bar.set_postfix(loss=f"{self.best_loss:.3f}", refresh=False)
            self.bar.refresh()


def staged_search(P: Problem, keys: KeyStream, simulations: int, estimator: str, steps: int | None,
            seed: int, trace: Trace) -> tuple[np.ndarray, str, list]:
    """The staged search (module docstring); returns (point, chosen candidate, stages)."""
    rng = np.random.default_rng(seed)
    space = P.space
    tied = space.d != len(space.params)
    dg = len(space.params) if tied else space.d
    expand = (lambda x: space.tie(x)) if tied else (lambda x: np.asarray(x))
    global_share = 0.3 if dg <= 8 else 0.15
    probe_points = 4 if space.d > 8 else 2
    E = P.ensemble
    lam = cj.population_size(dg)
    stop = simulations - int(SELECT_SHARE * simulations)

    def members():  # this generation's ensemble (`global_members`)
        return global_members(E, sum(len(r.medians) for r in runs), P.simulations, simulations)

    E_g = global_members(E, 0, 0, simulations)  # the first generation's
    stages: list[dict] = []
    ckey = lambda i: jax.random.fold_in(jax.random.key(seed), i)
    runs = [_CMA(dg, lam, np.full(dg, 0.5), SIGMA0, ckey(0), expand)]
    candidates: dict[str, np.ndarray] = {}
    next_probe, gap = int(global_share * simulations), max(int(PROBE_GAP * simulations), 1)
    failed = 0
    grad_iters: list[list[np.ndarray]] = []
    use_grad = estimator != "none" and steps != 0
    if lam * E_g > stop:
        raise ValueError(f"simulations={simulations} is too small for one generation of the "
                         f"global stage ({lam} gain sets x {E_g} members = {lam * E_g} "
                         f"simulations, plus {SELECT_SHARE:.0%} for selection); give at least "
                         f"{math.ceil(lam * E_g / (1 - SELECT_SHARE)) + 1}")
    while True:
        run = runs[-1]
        target = min(next_probe, stop) if use_grad else stop
        while P.simulations + run.p.lam * members() <= target:
            L = run.generation(P, keys, members())
            trace.add(L, run.mean())
            why = run.stalled()
            if why and P.simulations < stop - 0.25 * simulations:
                candidates[f"cma{len(runs) - 1}_mean"] = run.mean()
                stages.append(dict(stage="restart", simulations=P.simulations, why=why))
                runs.append(_CMA(dg, min(2 * run.p.lam, 64), rng.uniform(size=dg), SIGMA0,
                                 ckey(len(runs)), expand))
                run = runs[-1]
        stages.append(dict(stage="cma", simulations=P.simulations, generations=len(run.medians)))
        probe_cost = gr.cost("blended", PROBE_MEMBERS) * probe_points
        if not use_grad or P.simulations + probe_cost > stop or not run.U:
            break
        # ---- probe: is the pathwise gradient trustworthy at the CMA mean / best recent points?
        U_recent = run.expand(np.concatenate(run.U[-3:]))
        L_recent = np.concatenate(run.L[-3:])
        pts = [run.mean()]
        for i in np.argsort(np.where(np.isfinite(L_recent), L_recent, np.inf))[:probe_points - 1]:
            if np.isfinite(L_recent[i]):
                pts.append(U_recent[i])
        pr = gr.blended(P, np.stack(pts), keys.next(PROBE_MEMBERS), rng)
        ok = pr["trust"] if estimator == "blended" else np.ones(len(pts), bool)
        ok = ok & np.isfinite(pr["loss"])
        stages.append(dict(stage="probe", simulations=P.simulations,
                           trusted=[bool(v) for v in pr["trust"]],
                           kappa=[float(v) for v in pr["kappa"]]))
        if not np.any(ok):
            next_probe, gap = P.simulations + gap, 2 * gap
            failed += 1
            if failed >= MAX_FAILED_PROBES:
                use_grad = False
            continue
        u = pts[int(np.argmin(np.where(ok, pr["loss"], np.inf)))].copy()
        # ---- gradient refinement
        sd = run.expand(cj.coordinate_sd(run.state)[None])[0]
        lr0 = float(np.clip(np.median(sd), 2 * LR_MIN, LR_MAX))
        zo, streak, fails, t = None, 0, 0, 0
        step_cost = lambda: gr.cost(estimator, E, zo)
        n_steps = max(1, (stop - P.simulations) // step_cost())
        if steps is not None:
            n_steps = min(n_steps, steps)
        d = space.d
        m, v, b1, b2 = np.zeros(d), np.zeros(d), 0.9, 0.999
        iters, best_u, best_L, scale, ta = [], u.copy(), np.inf, 1.0, 0
        handed_back = False
        while P.simulations + step_cost() <= stop and t < n_steps:
            ks = keys.next(E)
            if estimator == "blended":
                est = gr.blended(P, u[None], ks, rng, zo_members=zo)
                trusted, bad = bool(est["trust"][0]), bool(est["distrust"][0])
                streak = streak + 1 if trusted else (0 if bad else streak)
                fails = fails + 1 if bad else 0
                zo = MONITOR_MEMBERS if streak >= TRUST_STREAK else None
                if fails >= 2:
                    handed_back = True
                    break
            else:
                est = gr.ESTIMATORS[estimator](P, u[None], ks, rng)
            t += 1
            L_now = float(est["loss"][0])
            trace.add([L_now], u)
            if not np.isfinite(L_now) or L_now > best_L + BACKTRACK_TOL:
                u, scale = best_u.copy(), 0.5 * scale  # undo, halve the step
                m, v, ta = np.zeros(d), np.zeros(d), 0
                continue
            if L_now < best_L:
                best_u, best_L = u.copy(), L_now
            g = est["grad"][0]
            ta += 1
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g * g
            frac = min(1.0, t / n_steps)
            lr = scale * (LR_MIN + (lr0 - LR_MIN) * 0.5 * (1 + math.cos(math.pi * frac)))
            u = np.clip(u - lr * (m / (1 - b1 ** ta)) / (np.sqrt(v / (1 - b2 ** ta)) + 1e-8), 0.0, 1.0)
            iters.append(u.copy())
        if iters:
            iters.append(best_u)
            grad_iters.append(iters)
        stages.append(dict(stage="gradient", simulations=P.simulations, steps=t,
                           handed_back=handed_back))
        if not handed_back:
            break
        # hand back to a local CMA-ES at the best iterate (every coordinate now)
        full_lam = cj.population_size(space.d)
        runs.append(_CMA(space.d, full_lam, np.clip(best_u, 0, 1),
                         float(np.clip(2 * scale * lr0, 0.01, SIGMA0)), ckey(100 + len(runs)),
                         lambda x: np.asarray(x)))
        next_probe, gap = P.simulations + gap, 2 * gap

    if len(runs) == 1 and not grad_iters:  # nothing to select between: CMA-ES spends it all
        run = runs[-1]
        while P.simulations + run.p.lam * members() <= simulations:
            trace.add(run.generation(P, keys, members()), run.mean())
        stages.append(dict(stage="cma", simulations=P.simulations, generations=len(run.medians)))
    last = runs[-1]
    if last.medians:
        candidates[f"cma{len(runs) - 1}_mean"] = last.mean()
        candidates[f"cma{len(runs) - 1}_average"] = last.average()
    for i, r in enumerate(runs[:-1]):
        if r.medians:
            candidates.setdefault(f"cma{i}_mean", r.mean())
    for j, it in enumerate(grad_iters):
        tag = "" if j == len(grad_iters) - 1 else str(j)
        candidates[f"refined{tag}"] = it[-1]
        candidates[f"polyak{tag}"] = np.mean(it[len(it) // 2:-1], axis=0) if len(it) > 2 else it[-1]
    names = list(candidates)
    U = np.stack([np.clip(candidates[n], 0, 1) for n in names])
    pref = next((n for n in ("polyak", f"cma{len(runs) - 1}_average", f"cma{len(runs) - 1}_mean")
                 if n in candidates), names[0])
    best = pref
    E_s = min(SELECT_MEMBERS, (simulations - P.simulations) // max(len(U), 1))
    if len(U) > 1 and E_s >= 2:
        M = P.values(U, keys.next(E_s))
        i0 = names.index(pref)
        with np.errstate(divide="ignore", invalid="ignore"):
            logm = np.log(M) + P.penalty(U)[:, None]
            diff = logm - logm[i0]
            mu = np.mean(diff, axis=1)
            se = np.std(diff, axis=1, ddof=1) / np.sqrt(E_s) + 1e-12
        score = np.where(np.isfinite(mu), mu + MARGIN * se, np.inf)
        score[i0] = 0.0 if np.all(np.isfinite(logm[i0])) else np.inf
        best = names[int(np.argmin(score))]
        trace.add(P.loss_of(M) + P.penalty(U), np.clip(candidates[best], 0, 1))
        stages.append(dict(stage="select", simulations=P.simulations,
                           candidates={n: float(x) for n, x in zip(names, mu)}))
    return np.clip(candidates[best], 0, 1), best, stages


