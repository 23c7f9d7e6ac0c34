"""A tuning problem: the batched training loss over an ensemble, its gradients, the held-out
score, and one counter of the simulations every method spends.

Conventions shared by every tuner in the project (`fsmc.tune`, the baselines, the Pareto
front), so that their numbers compare:

- a point ``u`` of the search box (`fsmc.tuning.space.Space`);
- ensemble member ``j`` of ensemble ``i`` of a run seeded by ``key``: the key
  ``member_keys(training_stream(key), i, E)[j]``, split into a disturbance key and a plant
  draw (``plant_spread`` scales mass, friction and gravity load per leg by U(1-s, 1+s));
- the training loss of a point: ``log(risk(objective over the members))``, ``inf`` when a
  member diverged (a diverged run scores ``inf`` and never wins);
- one *simulation* is one rollout of one gain set under one member; a rollout whose pathwise
  gradient is taken counts 3;
- the held-out score: the mean metrics over ``holdout`` keys disjoint from training
  (`holdout_keys`), each with its own plant draw, or under the user's own keys and plant.

Every counted evaluation goes through one place, which also records its result: a run that
is interrupted and resumed replays the recorded results (no simulation, the same numbers)
and continues, so it ends exactly where the uninterrupted run ends.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.analysis._compile import COMPILER_OPTIONS
from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.evaluation import METRICS, rollout_metrics
from fsmc.rollout.sharding import batch_mesh, fetch, padded_rows, put_rows, rows_over_devices
from fsmc.tuning.objectives import Objective, risk_reduce
from fsmc.tuning.space import Space

SPREAD_FIELDS = ("mass", "viscous", "coulomb", "gravity_load")
GRADIENT_COST = 3  # simulations per rollout whose pathwise gradient is taken


def spread_fields(plant: Plant) -> tuple[str, ...]:
    """The fields the ensemble perturbs: `SPREAD_FIELDS` (and a two-inertia axis's load)."""
    return SPREAD_FIELDS + (("load_mass",) if plant.compliant else ())


def perturb_plant(plant: Plant, key: jax.Array, spread: float) -> Plant:
    """The plant with mass, friction and gravity load (and a two-inertia axis's load mass)
    scaled by U(1-s, 1+s) per leg."""
    if spread == 0.0:
        return plant
    fields = spread_fields(plant)
    keys = jax.random.split(key, len(fields))
    return plant.replace(**{
        f: getattr(plant, f) * jax.random.uniform(k, jnp.shape(plant.mass)[-1:], plant.mass.dtype,
                                                  1 - spread, 1 + spread)
        for f, k in zip(fields, keys)
    })


def training_stream(key: jax.Array) -> jax.Array:
    return jax.random.split(key, 3)[0]


def holdout_keys(key: jax.Array, n: int) -> jax.Array:
    """The ``n`` held-out keys of a run seeded by ``key`` (disjoint from its training stream);
    every tuner with the same key reports on these."""
    return jax.random.split(jax.random.split(key, 3)[1], n)


def member_keys(stream: jax.Array, index: int, size: int) -> jax.Array:
    """Member keys of ensemble ``index`` of a stream."""
    return jax.random.split(jax.random.fold_in(stream, index + 2), size)


class Recorder:
    """The counter of simulations and the log of every counted result (for resume).

    ``replay``: results of an earlier, interrupted run, handed back in order instead of
    computing; ``on_record(log)`` is called after each new result (the checkpoint)."""

    def __init__(self, replay: list | None = None, on_record: Callable | None = None):
        self.simulations = 0
        self.log: list[tuple[np.ndarray, ...]] = []
        self._replay = list(replay or [])
        self._on_record = on_record
        self.replayed = 0

    def call(self, cost: int, shapes: tuple, fn: Callable, *args) -> tuple[np.ndarray, ...]:
        if self._replay:
            out = self._replay.pop(0)
            got = tuple(np.shape(a) for a in out)
            if got != tuple(shapes):
                raise ValueError(f"checkpoint entry {len(self.log)} holds arrays of shapes {got}, "
                                 f"this run asks for {tuple(shapes)}: it was written by another "
                                 "run; move it away to start afresh")
            self.replayed += 1
        else:
            out = tuple(np.asarray(a) for a in fn(*args))
        self.log.append(out)
        self.simulations += int(cost)
        if self._on_record is not None and self.replayed < len(self.log):
            self._on_record(self.log, self.simulations)
        return out


class Problem:
    """The pure, jitted pieces of a tuning problem and its counted evaluations.

    Every forward evaluation is one leg-first rollout of a batch of rows, each a gain point
    and a member key (its disturbance key and plant draw): B gain sets against E members
    are B x E rows, M gain sets paired with M members (the zeroth-order directions) M rows,
    the held-out report B x H rows with every metric; all through one compiled program, in
    chunks of `ROW_BUCKET` rows. The pathwise gradient is a separate program, compiled
    when the gradient stage first runs."""

    def __init__(self, plant: Plant, space: Space, scenario: Scenario, controller: Controller,
                 environment: Environment | None, objective: Objective, risk: tuple,
                 plant_spread: float, recorder: Recorder | None = None, constraints: tuple = ()):
        self.plant, self.space, self.scenario = plant, space, scenario
        self.controller, self.environment = controller, environment
        self.objective, self.risk, self.plant_spread = objective, risk, float(plant_spread)
        self.recorder = recorder or Recorder()
        self.constraints = tuple(constraints)  # fsmc.tuning.constraints.parse
        self.dtype = jnp.asarray(space.gains0.C).dtype
        self.mesh = batch_mesh()  # the rollouts' rows split over every device (and process)

    @property
    def d(self) -> int:
        return self.space.d

    @property
    def simulations(self) -> int:
        return self.recorder.simulations

    # ------------------------------------------------------------ pure pieces
    # The jitted functions are shared by every problem with the same static parts (the
    # tuned gains and modes, controller, objective, risk, spread): plant, start gains,
    # scenario and environment are traced arguments, so a second run (another seed, another
    # start, another plant of the same shape) does not compile again.
    def _static(self):
        return (self.space.params, self.controller, self.objective, self.risk, self.plant_spread,
                self.constraints)

    def _dyn(self):
        return (self.plant, self.space.gains0, self.scenario, self.environment)

    def _shared(self, kind):
        key = (kind, self.mesh) + self._static()
        try:
            fn = _JITTED.get(key)
        except TypeError:  # an unhashable part (a custom objective): no sharing
            fn, key = None, None
        if fn is None:
            fn = _build(kind, *self._static(), mesh=self.mesh)
            if key is not None:
                _JITTED[key] = fn
        dyn = self._dyn()
        return lambda *args: fn(*args, dyn)

    @property
    def _grad_jit(self):
        return self._shared("grad")

    # ------------------------------------------------------------ rows
    # Every forward evaluation (training matrix, paired directions, selection, held-out
    # report) is a batch of independent rows: a gain point, a disturbance key and a plant.
    # The rows go through in chunks of ROW_BUCKET (the last padded), so that one compiled
    # program serves a whole run whatever its population, ensemble stage and held-out size
    # (each compile costs seconds; padding to powers of two compiled a second size, 512, for
    # the default study's held-out report: 3.2 s).
    def _rows(self, U, keys, with_metrics, plant=None, cols=None):
        """The forward program over rows (U (M, d), member keys ``keys[cols]`` (M,)): the
        objective values (M, ...) and, ``with_metrics``, the metrics (M,) each. Each row's key
        gives its disturbance key and its plant draw, or, with ``plant``, the key is the
        disturbance key and ``plant`` every row's plant. The rows are gathered on the host."""
        U = np.asarray(U, dtype=self.dtype)
        data = np.asarray(jax.random.key_data(keys))
        data = data if cols is None else data[cols]
        metrics = with_metrics or self.objective.from_metrics is not None
        fn = self._shared("rows_metrics" if metrics else "rows")
        return in_chunks(lambda u, d: fn(*put_rows((u, d), self.mesh), plant), (U, data),
                         padded_rows(ROW_BUCKET, self.mesh))

    def objective_matrix(self, U, keys) -> np.ndarray:
        """(B, E, ...) objective of each row of U under each member of keys; not counted."""
        U = np.atleast_2d(np.asarray(U, dtype=self.dtype))
        B, E = len(U), len(keys)
        value, _ = self._rows(np.repeat(U, E, axis=0), keys, False, cols=np.tile(np.arange(E), B))
        value = value.reshape((B, E) + value.shape[1:])
        if self.objective.criteria:  # the gain set's own criteria, added to every member
            value = value + self.term(U)[:, None]
        return value

    def loss_of(self, values: np.ndarray) -> np.ndarray:
        """Training loss log(risk) of member values (..., E); inf where any member diverged."""
        v = np.asarray(risk_reduce(jnp.asarray(values), self.risk))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.log(v)
        return np.where(np.isfinite(out) & np.all(np.isfinite(values), axis=-1), out, np.inf)

    def loss_weights(self, values: np.ndarray) -> np.ndarray:
        """d loss / d member value (..., E): 1 / (E mean) for the mean; the members the risk
        measure picks for max and CVaR."""
        v = jnp.asarray(values)
        return np.asarray(_loss_weights_fn(self.risk)(v.reshape(-1, v.shape[-1]))).reshape(v.shape)

    # ------------------------------------------------------------ counted evaluations
    def values(self, U, keys) -> np.ndarray:
        """(B, E) member objectives; counted B x E."""
        B, E = len(np.atleast_2d(U)), len(keys)
        (m,) = self.recorder.call(B * E, ((B, E),), lambda: (self.objective_matrix(U, keys),))
        return m

    def loss(self, U, keys) -> np.ndarray:
        """(B,) training loss (with the constraints' penalty); counted B x E."""
        return self.loss_of(self.values(U, keys)) + self.penalty(U)

    def _chunks(self, kind, U):
        """``kind`` (a per-row analysis, not a rollout) over U in chunks of ``ANALYSIS_CHUNK``
        rows: one compiled shape whatever the batch (each compile takes seconds)."""
        return in_chunks(self._shared(kind), (np.asarray(U, dtype=self.dtype),), ANALYSIS_CHUNK)

    def penalty(self, U) -> np.ndarray:
        """(B,) the constraints' penalty (`fsmc.tuning.constraints`; 0 without); not counted."""
        U = np.atleast_2d(U)
        if not self.constraints:
            return np.zeros(len(U))
        return self._chunks("penalty", U)

    def penalty_and_grad(self, U) -> tuple[np.ndarray, np.ndarray]:
        """(B,) penalty and (B, d) its gradient wrt u."""
        U = np.atleast_2d(U)
        if not self.constraints:
            return np.zeros(len(U)), np.zeros(U.shape)
        v, g = self._chunks("penalty_grad", U)
        return v, np.where(np.isfinite(g), g, 0.0)

    def term(self, U) -> np.ndarray:
        """(B,) the objective's criteria term, the weighted sum of the criteria of
        `Objective.criteria` of each row of U (0 without); not counted (an analysis)."""
        U = np.atleast_2d(U)
        if not self.objective.criteria:
            return np.zeros(len(U))
        return self._chunks("term", U)

    def term_and_grad(self, U) -> tuple[np.ndarray, np.ndarray]:
        """(B,) the objective's criteria term and (B, d) its gradient wrt u."""
        U = np.atleast_2d(U)
        if not self.objective.criteria:
            return np.zeros(len(U)), np.zeros(U.shape)
        v, g = self._chunks("term_grad", U)
        return v, np.where(np.isfinite(g), g, 0.0)

    def criteria(self, U) -> list[dict]:
        """The constrained criteria and the objective's criteria of each row of U (empty
        dicts without either)."""
        U = np.atleast_2d(U)
        if not (self.constraints or self.objective.criteria):
            return [{} for _ in range(len(U))]
        out = self._chunks("criteria", U)
        return [{k: float(v[b]) for k, v in out.items()} for b in range(len(U))]

    def paired(self, U, keys) -> np.ndarray:
        """(M,) objective of row m under keys[m]; counted M."""
        U = np.asarray(U, dtype=self.dtype)
        M = len(U)
        (v,) = self.recorder.call(M, ((M,),), lambda: (self._rows(U, keys, False)[0]
                                                        + self.term(U),))
        return v

    def values_and_grads(self, U, keys) -> tuple[np.ndarray, np.ndarray]:
        """Member objectives (B, E) and their pathwise gradients wrt u (B, E, d); counted 3 x B x E."""
        U = np.asarray(U, dtype=self.dtype)
        B, E = len(U), len(keys)
        def run():
            # one chunk of whole shares per device (the last row repeated), cut back to B
            f, g = in_chunks(lambda u: self._grad_jit(put_rows(u, self.mesh), keys), (U,),
                             padded_rows(B, self.mesh))
            if not self.objective.criteria:
                return f, g
            t, tg = self.term_and_grad(U)
            return np.asarray(f) + t[:, None], np.asarray(g) + tg[:, None, :]

        f, g = self.recorder.call(GRADIENT_COST * B * E, ((B, E), (B, E, self.d)), run)
        return f, g

    # ------------------------------------------------------------ held-out (not counted)
    def report(self, U, keys, plant: Plant | None = None) -> list[dict]:
        """Held-out mean metrics, the risk-reduced objective and each key's objective for
        each row of U, under ``keys`` (each with its plant draw, or ``plant`` for all)."""
        U = np.atleast_2d(np.asarray(U, dtype=self.dtype))
        B, H = len(U), len(keys)
        # each key with its own plant draw, as in training, or the user's plant for every key
        value, out = self._rows(np.repeat(U, H, axis=0), keys, True, plant,
                                cols=np.tile(np.arange(H), B))
        obj = value.reshape(B, H) + self.term(U)[:, None]
        out = {k: v.reshape(B, H) for k, v in out.items()}
        res = []
        for b in range(B):
            r = {m: float(np.mean(np.asarray(out[m][b]))) for m in METRICS}
            ob = np.asarray(obj[b])
            r["objective"] = float(risk_reduce(jnp.asarray(ob), self.risk))
            r["objective_members"] = [float(v) for v in ob]
            r["diverged"] = bool(np.any(np.asarray(out["diverged"][b])))
            res.append(r)
        for r, c in zip(res, self.criteria(np.atleast_2d(U))):
            r.update(c)
        return res


def in_chunks(fn: Callable, arrays: tuple, size: int):
    """``fn(*chunk)`` over the rows of ``arrays`` (equal leading lengths M) in chunks of
    ``size`` rows, the last padded by repeating the last row, so that one compiled shape
    serves any M; the outputs (any pytree of arrays) concatenated on the host and cut to M."""
    M = len(arrays[0])
    total = size * max(1, -(-M // size))
    take = np.minimum(np.arange(total), M - 1)
    parts = [fn(*(a[t] for a in arrays)) for t in np.split(take, total // size)]
    return jax.tree_util.tree_map(lambda *x: np.concatenate([fetch(v) for v in x])[:M], *parts)


_JITTED: dict = {}
ANALYSIS_CHUNK = 8
ROW_BUCKET = 128  # the forward rows' one compiled batch (about the cost of 32 on a CPU)


def _loss_weights_fn(risk):
    """d log(risk) / d member value, per row: compiled once per risk measure."""
    key = ("loss_weights", risk)
    if key not in _JITTED:
        _JITTED[key] = jax.jit(jax.vmap(jax.grad(lambda r: jnp.log(risk_reduce(r, risk)))))
    return _JITTED[key]


def _build(kind, params, controller, objective, risk, spread, constraints=(), mesh=None):
    """The jitted function ``kind`` for these static parts; its last argument is
    (plant, gains0, scenario, environment). The rollouts (``rows``, ``grad``) split their rows
    over ``mesh`` (`fsmc.rollout.sharding`); the analyses run on one device."""
    space_of = lambda g0: Space(g0, params)

    def members(keys, plant):
        split = jax.vmap(jax.random.split)(keys)
        kd, kp = split[:, 0], split[:, 1]
        return jax.vmap(lambda k: perturb_plant(plant, k, spread))(kp), kd

    def gains(U, g0):
        sp = space_of(g0)
        return jax.vmap(lambda u: sp.gains(u, g0))(U)

    def matrix(U, keys, dyn):
        plant, g0, sc, env = dyn
        plants, kd = members(keys, plant)
        plants = jax.tree_util.tree_map(lambda a: a[None], plants)
        gs = jax.tree_util.tree_map(lambda a: a[:, None], gains(U, g0))
        return objective(plants, gs, sc, kd[None], env, controller)

    if kind in ("rows", "rows_metrics"):
        def rows(U, key_data, plant_given, dyn):
            plant, g0, sc, env = dyn
            gs, keys = gains(U, g0), jax.random.wrap_key_data(key_data)
            if plant_given is None:
                plants, kd = members(keys, plant)
            else:  # the given plant for every row; the keys are the disturbance keys
                plants, kd = plant_given, keys
            if kind == "rows":
                return objective(plants, gs, sc, kd, env, controller), {}
            out = rollout_metrics(plants, gs, sc, kd, env, controller, segment=sc.n_steps)
            if objective.from_metrics is not None:
                return objective.from_metrics(out), out
            return objective(plants, gs, sc, kd, env, controller), out

        return jax.jit(rows_over_devices(rows, mesh, batched=2))
    if kind == "grad":
        def one(u, keys, dyn):
            def f(v):
                y = matrix(v[None], keys, dyn)[0]
                return y, y

            # forward mode, d tangents: (E, d); the values (E,) are the primal of that same
            # pass (has_aux), not a second rollout in the program
            jac, y = jax.jacfwd(f, has_aux=True)(u)
            return y, jac

        return jax.jit(rows_over_devices(jax.vmap(one, in_axes=(0, None, None)), mesh, batched=1))
    if kind in ("term", "term_grad"):
        from fsmc.tuning import constraints as cons

        named = tuple((n, 0.0) for n, _ in objective.criteria)

        def term(u, dyn):
            plant, g0, sc, env = dyn
            v = cons.values(plant, space_of(g0).gains(u, g0), controller, sc, named, spread, env)
            return sum(w * v[n] for n, w in objective.criteria)

        fn = jax.value_and_grad(term) if kind == "term_grad" else term
        return jax.jit(jax.vmap(fn, in_axes=(0, None)), compiler_options=COMPILER_OPTIONS)
    if kind in ("penalty", "penalty_grad", "criteria"):
        from fsmc.tuning import constraints as cons

        def pen(u, dyn):
            plant, g0, sc, env = dyn
            return cons.penalty(plant, space_of(g0).gains(u, g0), controller, sc, constraints,
                                spread, env)

        # analysis programs: many small linear-algebra ops, compiled without XLA's backend
        # optimisations (`fsmc.analysis._compile`)
        if kind == "penalty":
            return jax.jit(jax.vmap(pen, in_axes=(0, None)), compiler_options=COMPILER_OPTIONS)
        if kind == "penalty_grad":
            return jax.jit(jax.vmap(jax.value_and_grad(pen), in_axes=(0, None)),
                           compiler_options=COMPILER_OPTIONS)

        reported = constraints + tuple((n, 0.0) for n, _ in objective.criteria)

        def crit(u, dyn):
            plant, g0, sc, env = dyn
            return cons.values(plant, space_of(g0).gains(u, g0), controller, sc, reported,
                               spread, env)

        return jax.jit(jax.vmap(crit, in_axes=(0, None)), compiler_options=COMPILER_OPTIONS)
    raise ValueError(kind)
