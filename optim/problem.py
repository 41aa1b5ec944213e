"""The shooting problem of the toss: spline knots -> one rollout -> objective and constraints, memoised.

For a parameter vector x (``SplineParameterization``: n = n_muscles (K - 1) free knots in
[knot_lower, knot_upper]) ONE rollout of the task from its static start gives

- ``v(x)``: the objective point's vertical velocity at T (m/s), to be maximised;
- ``c(x) >= 0``: the task's constraints in one of three forms (``constraints`` option), each row
  scaled to O(1): joint angles in rad, the hand's x at T in units of ``position_scale`` (m):

  ``minmax``  (1 + 2 nq rows) the task's own: hand_anterior, min_t q_j - lo_j, hi_j - max_t q_j;
  ``sampled`` (1 + 2 nq N rows, 801 for Arm28) the path constraints per control interval k:
              min and max of q_j over the physics steps of interval k, so the rows hold if and only
              if the task's path constraints hold;
  ``smooth``  (1 + 2 nq rows) log-sum-exp over every physics step i of the path:
              smax(q_j) = w log sum_i exp(q_j(t_i) / w) >= max_t q_j (smin likewise), so a point
              feasible for these rows is feasible for the task; w = ``smooth_width`` (rad).

  The elbow's hyperextension limit merges into its lower range bound (lo = max of the two), so no
  row duplicates another. Measured (IPOPT, 1000 rollouts from a 5.34 m/s CMA-ES toss): best
  feasible 6.72 m/s sampled, 6.52 smooth, 6.64 minmax; but on the 801 sampled rows IPOPT's own
  last iterate had drifted infeasible (2.66 m/s) while on the 5 smooth or minmax rows it stayed
  feasible next to its best. From the static pose every form stays below 1 m/s (the joint-stop
  trap, see ``optim.gradient``). Feasibility is always judged by the task's own metrics
  (``CompiledTask.metrics``, every physics step, tolerance ``envs.task.FEASIBILITY_TOL``).

Gradient-based form (cyipopt's method names ``objective``, ``gradient``, ``constraints``,
``jacobian``): minimise ``f(x) = -objective_scale v(x)`` subject to ``constraint_lower <= c(x)``,
with ``constraint_lower = margin`` (scaled like the rows) so that a solver's final constraint
tolerance still leaves the toss strictly feasible.

Scaling (report section 4.2.1, Appendix B; IPOPT wants values and derivatives in 0.01 to 100):
the knots are activations, already O(1) in [0, 1]; v is 0 to ~8 m/s, and its gradient measured
0.4 m/s per unit knot at the static start, ~5 at good tosses and up to ~750 at tosses that swing
back and forth, so ``objective_scale = 0.1`` keeps f in 0 to 1 and its gradient mostly within
0.04 to 75; angles are O(1) rad; the hand's x (metres, about 0.05 to 0.45) is divided by 0.1 m.
IPOPT's own gradient-based scaling (max gradient 100) stays on for the rest.

Memoisation: values are cached by the bytes of the float64 parameter vector (LRU,
``cache_size`` entries), so objective(x) then constraints(x) costs one rollout; gradient and
Jacobian come together from one batched finite-difference call (``optim.derivatives``: 33 or 65
rollouts for Arm28, the base point usually from the cache). :meth:`evaluate` takes a whole
population in ONE engine call (uncached rows only).

Transition derivatives (``difference='transition'``): MuJoCo's one-step derivatives chained over
the whole toss (``optim.derivatives.TransitionDerivatives``), counted as 25 rollouts each for Arm28 (their
physics steps). A min or max over time takes the slope of the angle at its arg-min or arg-max step
(the sampled and minmax rows are kinked where that step switches); the smooth rows the softmax
average. Against central differences with h = 1e-6 they agree to ~1e-8 on a smooth 0.5-s toss. On
the 2-s toss they are no cure: at the reference (b) a knot change of 1e-4 sends the elbow from 2.4
deg onto its -5 deg stop (v 7.35 -> 6.32 m/s, infeasible), so no local slope describes the
neighbourhood, and at the static start the triceps rest on the 0.01 activation clamp, where
per-step central differences average the two one-sided slopes (the chained gradient there is not
the forward one; forward differences of whole rollouts step upwards, away from the clamp).

A robust task (``model_error > 0``, ``envs.task``) runs every parameter vector on each of its K
variants in the same engine call (counted as K rollouts): v(x) is the lowest of the variants'
objectives and c(x) stacks every variant's rows (K m rows, named ``row@variant``), so a point
feasible for the rows is feasible on every variant. The worst-case objective has kinks where two
variants tie; the transition derivatives take one model and refuse a robust task.

A diverged rollout (``envs.rollout`` marks it failed) is cached as failed, never as numbers:
:meth:`evaluate` reports it in ``failed`` (the black-box methods turn that into a finite
penalty); the cyipopt-style methods raise :class:`RolloutFailed`, a ``CyIpoptEvaluationError``, so
IPOPT cuts its step back (in objective/constraints) or ends with an error status (derivatives).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass

import cyipopt
import numpy as np

from envs.rollout import RolloutEngine, Rollouts
from envs.task import CompiledTask, worst_case
from optim.derivatives import DIFFERENCES, PathLinearization, TransitionDerivatives, stencil
from optim.spline import SplineParameterization

CONSTRAINT_FORMS = ("minmax", "sampled", "smooth")
DERIVATIVES = DIFFERENCES + ("transition",)
"""Finite differences of whole rollouts, or chained one-step transition derivatives (``optim.derivatives``)."""


class RolloutFailed(cyipopt.CyIpoptEvaluationError):
    """The rollout of a parameter vector diverged; its objective or derivatives do not exist."""


def require_positive(options, *names: str):
    """Raise ValueError unless each named field of ``options`` is finite and > 0."""
    for name in names:
        value = getattr(options, name)
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value}")


def require_integer(name: str, value, minimum: int):
    """Raise ValueError unless ``value`` is a whole number >= ``minimum``."""
    numeric = isinstance(value, (int, float, np.integer)) and not isinstance(value, bool)
    if not numeric or int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def key_of(x: np.ndarray) -> bytes:
    """Cache key: the exact bytes of the float64 vector."""
    return np.ascontiguousarray(x, dtype=np.float64).tobytes()


@dataclass(frozen=True)
class ProblemOptions:
    """How the toss becomes a shooting problem."""

    n_knots: int = 5
    """Spline knots per muscle K over [0, T]; the first is fixed at the static activation."""
    knot_lower: float = 0.0
    """Lower bound of the free knots (the report's runs used 0.05)."""
    knot_upper: float = 1.0
    """Upper bound of the free knots."""
    constraints: str = "sampled"
    """Constraint form: 'minmax', 'sampled' or 'smooth' (see the module docstring)."""
    smooth_width: float = 0.005
    """Log-sum-exp width w (rad) of the 'smooth' form; it over-estimates max_t q by at most
    w log(number of physics steps), in practice about 3 w."""
    margin: float = 1e-4
    """Scaled lower bound of every constraint row for the gradient-based solvers (rad; for the
    hand row, units of position_scale)."""
    objective_scale: float = 0.1
    """f = -objective_scale * v (v in m/s)."""
    position_scale: float = 0.1
    """Metres per unit of the hand_anterior row."""
    difference: str = "forward"
    """Derivatives: finite differences 'forward' (1 + n rollouts) or 'central' (1 + 2n), or
    'transition' (MuJoCo's one-step derivatives chained over the toss: 25 rollouts' worth of
    physics steps for Arm28, ~1e-9 accurate; ``step`` is then unused)."""
    step: float = 1e-6
    """Finite-difference step h in knot units (activation). ``predkin fd-study`` at a polished
    6.8 m/s toss: no rounding noise down to h = 1e-10, but curvature up to ~1e5 m/s per unit^2, so
    the forward-difference error is ~1 m/s per unit at h = 1e-4 and ~1e-2 at 1e-6. IPOPT from a
    5.34 m/s CMA-ES toss, 1000 rollouts: 6.72 m/s with 1e-4, 6.78 with 1e-6, 6.84 with 1e-7."""
    cache_size: int = 20000
    """Parameter vectors whose values are kept (LRU)."""

    def __post_init__(self):
        if self.constraints not in CONSTRAINT_FORMS:
            raise ValueError(f"unknown constraint form {self.constraints!r}; choose one of {CONSTRAINT_FORMS}")
        if self.difference not in DERIVATIVES:
            raise ValueError(f"unknown difference scheme {self.difference!r}; choose one of {DERIVATIVES}")
        require_positive(self, "smooth_width", "objective_scale", "position_scale", "step")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be >= 0 and finite, got {self.margin}")
        require_integer("cache_size", self.cache_size, 1)
        require_integer("n_knots", self.n_knots, 2)


@dataclass
class Evaluation:
    """A batch of evaluated parameter vectors (arrays of length B)."""

    objective: np.ndarray
    """v: vertical velocity of the objective point at T (m/s); NaN where failed."""
    constraints: np.ndarray
    """(B, m) scaled constraint rows c >= 0; NaN where failed."""
    violation: np.ndarray
    """The task's total violation (rad + m); inf where failed."""
    feasible: np.ndarray
    failed: np.ndarray
    failure: list
    """Per row None or why the rollout failed."""


class ShootingProblem:
    """The toss over spline knots; see the module docstring. ``engine``: shared, or built here."""

    def __init__(self, task: CompiledTask, options: ProblemOptions | None = None,
                 engine: RolloutEngine | None = None):
        self.task = task
        self.options = options or ProblemOptions()
        o = self.options
        self.spline = SplineParameterization(task, o.n_knots, o.knot_lower, o.knot_upper)
        self.n = self.spline.n_params
        self.lb, self.ub = self.spline.bounds
        self._own_engine = engine is None
        self.engine = RolloutEngine(task) if engine is None else engine
        if self.engine.task is not task:
            raise ValueError("the engine was built for another task")
        point = task.task.objective_point
        self._point_pos = self._sensor(f"{point}_pos")
        lower = np.array([task.ranges[c][0] for c in task.coordinates])
        lower[task.coordinates.index("r_elbow_flex")] = max(lower[task.coordinates.index("r_elbow_flex")],
                                                            task.hyperextension_limit)
        self._lower = lower
        self._upper = np.array([task.ranges[c][1] for c in task.coordinates])
        self.variants = list(task.variants)
        rows = self._row_names()
        self.constraint_names = (rows if len(self.variants) == 1
                                 else [f"{r}@{v}" for v in self.variants for r in rows])
        self.m = len(self.constraint_names)
        self.constraint_lower = np.full(self.m, o.margin)
        self.constraint_upper = np.full(self.m, np.inf)
        if o.difference == "transition" and len(self.variants) > 1:
            raise ValueError("difference='transition' takes one model; this task is robust "
                             f"(model_error {task.task.model_error}): use 'forward' or 'central'")
        self._transition = TransitionDerivatives(self.spline) if o.difference == "transition" else None
        self.reset()

    # -- bookkeeping ----------------------------------------------------------------------------
    def reset(self):
        """Forget the cache, counters, best point and history."""
        self._cache: OrderedDict[bytes, tuple] = OrderedDict()
        self._derivative_cache: OrderedDict[bytes, tuple] = OrderedDict()
        self._ids: dict[bytes, int] = {}
        self.calls = {name: 0 for name in ("objective", "constraints", "gradient", "jacobian", "evaluate")}
        self.call_log: list[tuple[str, int]] = []
        """(callback, id of its parameter vector) in call order: the report's Figure 8."""
        self.n_rollouts = 0
        self.n_engine_calls = 0
        self.n_cache_hits = 0
        self.best_feasible: tuple[float, np.ndarray] | None = None
        self.best_any: tuple[float, np.ndarray] | None = None
        self.history: list[tuple[float, float, float]] = []
        """(rollouts so far, best feasible v so far, best v of any kind), one row per engine call."""

    @property
    def n_unique(self) -> int:
        """Distinct parameter vectors asked for by the optimizer (finite-difference points excluded)."""
        return len(self._ids)

    def counters(self) -> dict:
        return {"calls": dict(self.calls), "n_unique": self.n_unique, "n_rollouts": self.n_rollouts,
                "n_engine_calls": self.n_engine_calls, "n_cache_hits": self.n_cache_hits}

    def state_dict(self, cache_entries: int | None = None) -> dict:
        """Everything that determines later results (for checkpoints): counters, best, history and the
        cache (only its ``cache_entries`` most recent entries and the best points' entries, if given)."""
        cache = self._cache
        if cache_entries is not None:
            # the best points too: an IPOPT phase after a resume starts from one, as a cache hit
            keep = set(list(cache)[len(cache) - min(cache_entries, len(cache)):])
            keep.update(key_of(best[1]) for best in (self.best_feasible, self.best_any) if best is not None)
            cache = OrderedDict((k, entry) for k, entry in cache.items() if k in keep)
        return {"cache": cache, "ids": self._ids, "calls": self.calls, "call_log": self.call_log,
                "n_rollouts": self.n_rollouts, "n_engine_calls": self.n_engine_calls,
                "n_cache_hits": self.n_cache_hits, "best_feasible": self.best_feasible,
                "best_any": self.best_any, "history": self.history, "options": asdict(self.options)}

    def load_state_dict(self, state: dict):
        if state["options"] != asdict(self.options):
            raise ValueError("checkpoint was written for other problem options")
        self.reset()
        for name in ("calls", "call_log", "n_rollouts", "n_engine_calls", "n_cache_hits", "best_feasible",
                     "best_any", "history"):
            setattr(self, name, state[name])
        self._cache, self._ids = state["cache"], state["ids"]

    def close(self):
        if self._own_engine:
            self.engine.close()
        if self._transition is not None:
            self._transition.close()

    # -- batch evaluation -----------------------------------------------------------------------
    def evaluate(self, X) -> Evaluation:
        """Objective, constraint rows and failure of every row of X (B, n): ONE engine call for the
        rows not cached. Counts each row as a vector asked for by the optimizer."""
        X = self.spline.check(X)
        self.calls["evaluate"] += 1
        for x in X:
            self._ids.setdefault(key_of(x), len(self._ids))
        return self._values(X)

    def _values(self, X: np.ndarray) -> Evaluation:
        keys = [key_of(x) for x in X]
        missing = list(dict.fromkeys(k for k in keys if k not in self._cache))  # unique, in order
        self.n_cache_hits += len(keys) - len(missing)
        if missing:
            self._simulate(np.vstack([np.frombuffer(k) for k in missing]), missing)
        entries = [self._cache[k] for k in keys]
        for k in keys:
            self._cache.move_to_end(k)
        while len(self._cache) > self.options.cache_size:
            self._cache.popitem(last=False)
        objective, rows, violation, feasible, failure = zip(*entries)
        return Evaluation(np.array(objective), np.vstack(rows), np.array(violation), np.array(feasible),
                          np.array([f is not None for f in failure]), list(failure))

    def _simulate(self, X: np.ndarray, keys: list[bytes]):
        state0, state, sens = self.engine.raw(self.spline.excitations(X), variants=True)
        q_path = self.engine.q_path(state0, state)
        metrics = worst_case(list(self.engine.variant_metrics(state0, state, sens, q_path).values()))
        rows = self._rows(q_path, sens[:, -1, self._point_pos][:, 0])
        rows = rows.reshape(len(X), -1)  # rollout b's variants side by side
        rows[metrics.failed] = np.nan
        for i, k in enumerate(keys):
            self._cache[k] = (float(metrics.objective[i]), rows[i], float(metrics.violation[i]),
                              bool(metrics.feasible[i]), metrics.failure[i])
        self.n_rollouts += len(X) * len(self.variants)
        self.n_engine_calls += 1
        self._track_best(X, metrics.objective, metrics.feasible, metrics.failed)

    def _track_best(self, X, v, feasible, failed):
        for mask, name in ((feasible, "best_feasible"), (~failed, "best_any")):
            if mask.any():
                i = int(np.flatnonzero(mask)[np.argmax(v[mask])])
                best = getattr(self, name)
                if best is None or v[i] > best[0]:
                    setattr(self, name, (float(v[i]), X[i].copy()))
        self._log_history()

    def _log_history(self):
        self.history.append((self.n_rollouts, self.best_feasible[0] if self.best_feasible else np.nan,
                             self.best_any[0] if self.best_any else np.nan))

    # -- constraint rows ------------------------------------------------------------------------
    def worst_rows(self, rows: np.ndarray) -> np.ndarray:
        """(B, m / K): each row's lowest value over the K variants (a one-model task's rows as they are)."""
        rows = np.asarray(rows)
        return rows.reshape(len(rows), len(self.variants), -1).min(axis=1)

    def _sensor(self, name: str) -> slice:
        s = self.task.model.sensor(name)
        return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

    def _row_names(self) -> list[str]:
        coords = self.task.coordinates
        if self.options.constraints == "sampled":
            k = range(self.task.n_controls)
            return ["hand_anterior"] + [f"{c}_{side}[{i}]" for c in coords for side in ("lower", "upper") for i in k]
        return ["hand_anterior"] + [f"{c}_{side}" for c in coords for side in ("lower", "upper")]

    def _rows(self, q_path: np.ndarray, hand_x: np.ndarray) -> np.ndarray:
        """(B, m) constraint rows from the path (B, steps + 1, nq) and the hand's x at T."""
        o, batch = self.options, q_path.shape[0]
        hand = (hand_x - self.task.anterior_limit) / o.position_scale
        if o.constraints == "sampled":
            per_interval = q_path[:, 1:].reshape(batch, self.task.n_controls, self.task.n_substeps, -1)
            low = per_interval.min(axis=2) - self._lower  # (B, N, nq)
            high = self._upper - per_interval.max(axis=2)
        elif o.constraints == "smooth":
            low = -smooth_max(-q_path, o.smooth_width) - self._lower
            high = self._upper - smooth_max(q_path, o.smooth_width)
        else:
            low = q_path.min(axis=1) - self._lower
            high = self._upper - q_path.max(axis=1)
        return self._layout(hand, low, high)

    def _row_jacobian(self, lin: PathLinearization) -> np.ndarray:
        """(m, n) derivatives of :meth:`_rows` from a linearised path: a min or max over time moves
        with the angle at its arg-min or arg-max step; the log-sum-exp with its softmax weights."""
        o, q, dq = self.options, lin.q_path, lin.q_path_jacobian
        hand = lin.endpoint_jacobian[0] / o.position_scale
        coords = np.arange(q.shape[1])
        if o.constraints == "sampled":
            shape = (self.task.n_controls, self.task.n_substeps)
            per_interval, d_interval = q[1:].reshape(*shape, -1), dq[1:].reshape(*shape, *dq.shape[1:])
            intervals = np.arange(shape[0])[:, None]
            low = d_interval[intervals, per_interval.argmin(axis=1), coords]  # (N, nq, n)
            high = -d_interval[intervals, per_interval.argmax(axis=1), coords]
        elif o.constraints == "smooth":
            low = np.einsum("tj,tjn->jn", softmax(-q, o.smooth_width), dq)
            high = -np.einsum("tj,tjn->jn", softmax(q, o.smooth_width), dq)
        else:
            low, high = dq[q.argmin(axis=0), coords], -dq[q.argmax(axis=0), coords]
        return self._layout(hand[None], low[None], high[None])[0]

    def _layout(self, hand: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """Stack rows: the hand row, then per coordinate its lower rows then its upper rows. ``low`` and
        ``high`` are (B, [N,] nq, ...) with trailing axes (e.g. parameters) kept; ``hand`` (B, ...)."""
        batch, trailing = hand.shape[0], hand.shape[1:]
        sides = np.stack([low, high], axis=low.ndim - len(trailing))  # (B, [N,] nq, 2, ...)
        if sides.ndim == 4 + len(trailing):
            sides = np.moveaxis(sides, 1, 3)  # (B, nq, 2, N, ...)
        return np.concatenate([hand[:, None], sides.reshape(batch, -1, *trailing)], axis=1)

    # -- the cyipopt-style interface --------------------------------------------------------------
    def _point(self, x, callback: str) -> tuple[np.ndarray, bytes]:
        """Check x, count the call and log it with the id of its vector."""
        x = self.spline.check(x)[0]
        k = key_of(x)
        self.calls[callback] += 1
        self.call_log.append((callback, self._ids.setdefault(k, len(self._ids))))
        return x, k

    def _entry(self, x, callback: str) -> tuple:
        x, k = self._point(x, callback)
        self._values(x[None])
        entry = self._cache[k]
        if entry[4] is not None:
            raise RolloutFailed(entry[4])
        return entry

    def objective(self, x) -> float:
        """f(x) = -objective_scale * v(x)."""
        return -self.options.objective_scale * self._entry(x, "objective")[0]

    def constraints(self, x) -> np.ndarray:
        """c(x) (m,), to be >= constraint_lower."""
        return self._entry(x, "constraints")[1].copy()

    def gradient(self, x) -> np.ndarray:
        """df/dx (n,) by finite differences (shared with :meth:`jacobian`)."""
        return -self.options.objective_scale * self._derivatives(x, "gradient")[0]

    def jacobian(self, x) -> np.ndarray:
        """dc/dx (m, n), dense, by finite differences (shared with :meth:`gradient`)."""
        return self._derivatives(x, "jacobian")[1].copy()

    def _derivatives(self, x, callback: str) -> tuple[np.ndarray, np.ndarray]:
        """(dv/dx, dc/dx) from ONE batch of the stencil's points (base point included), memoised by x."""
        x, k = self._point(x, callback)
        if k in self._cache and self._cache[k][4] is not None:  # known to fail: no stencil rollouts
            raise RolloutFailed(self._cache[k][4])
        if k not in self._derivative_cache:
            self._derivative_cache[k] = (self._transition_derivatives(x) if self._transition is not None
                                         else self._difference_derivatives(x))
            while len(self._derivative_cache) > 8:
                self._derivative_cache.popitem(last=False)
        return self._derivative_cache[k]

    def _difference_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        st = stencil(x, self.lb, self.ub, self.options.difference, self.options.step)
        ev = self._values(st.points)
        if ev.failed[0]:
            raise RolloutFailed(ev.failure[0])
        if ev.failed.any():
            raise RolloutFailed(f"a finite-difference point diverged: {next(f for f in ev.failure if f)}")
        jac = st.jacobian(np.hstack([ev.objective[:, None], ev.constraints]))
        return jac[0], jac[1:]

    def _transition_derivatives(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ev = self._values(x[None])  # the values stay the engine's; the linearisation gives slopes only
        if ev.failed[0]:
            raise RolloutFailed(ev.failure[0])
        lin = self._transition.linearize(x)
        self.n_rollouts += self._transition.rollouts_per_call
        self._log_history()
        return lin.endpoint_jacobian[1], self._row_jacobian(lin)

    # -- results --------------------------------------------------------------------------------
    def rollout(self, x) -> Rollouts:
        """The full rollout record of one parameter vector (for run folders; not counted)."""
        return self.engine.simulate(self.spline.excitations(self.spline.check(x)))


def softmax(values: np.ndarray, width: float) -> np.ndarray:
    """exp(values / w) normalised over axis 0: the derivative of w log sum exp(values / w)."""
    weights = np.exp((values - values.max(axis=0)) / width)
    return weights / weights.sum(axis=0)


def smooth_max(values: np.ndarray, width: float) -> np.ndarray:
    """w log sum_i exp(values_i / w) over axis 1, computed stably; >= the maximum."""
    top = values.max(axis=1)
    return top + width * np.log(np.exp((values - top[:, None]) / width).sum(axis=1))
