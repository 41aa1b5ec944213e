"""The multiple-shooting NLP of a toss reference (:class:`MultipleShooting`, cyipopt's callback names).

Nodes s_k = (qpos, qvel, act) at t_k = k L dt_c, k = 0 .. N (N = n_controls / L, s_0 the task's
static start, fixed; L = ``block``); controls U (n_controls x n_muscles). Segment k is L control
intervals of the simulator's own steps (``optim.segments.Segments``), so the 10-ms excitations and
the 10-ms activation time constant are resolved whatever L is:

    (F_k(s_k, U_k) - s_{k+1}) / state_scale = 0      defects
    KSmax_k(q) <= hi - margin, KSmin_k(q) >= lo + margin   the physics steps inside segment k
                                                     (at the nodes: bounds of their angles)
    hand_x(s_N) - anterior_limit >= margin           (m)
    minimise  -objective_scale * v_hand,y(s_N)       (m/s)

``margin`` (1e-6 rad or m) keeps the replay strictly feasible despite the solver's tolerances.
Only the angles of the nodes are bounded (the simulator keeps the activations in their range).
KSmax and KSmin are Kreisselmeier-Steinhauser smooth bounds of each coordinate over a segment's
inner steps, conservative by construction (``MultipleShooting._path``): every step stays in range
with two rows per coordinate and segment instead of one per step (in the first ``START_WINDOW_S``,
and with ``path_sharpness=None`` everywhere, every step is its own row).

Spline (b): the free knots K (within the spline's bounds) replace U as variables and
U = clip(W K + W_0 a_0, 0, 1) feeds every segment, exactly as in the shooting methods: MuJoCo
clamps the excitations to their range and its transition derivatives are zero there, which is
the derivative of the clip (result.json records how much of the spline is clipped; why not linear
rows: docs/decisions.md#transcription). Every segment shares K, so the per-segment curvature
updates below all refine the curvature in K.

Robust tasks (``model_error > 0``, ``envs.task``): the NLP holds one chain of N segments per
variant of the model-error set, every chain driven by the same controls from the same start, each
with its own defects, path rows and hand row; the objective is the epigraph of the worst case,
maximise t subject to v^k(s^k_N) >= t for every chain k. The Hessian stays block diagonal (one
block per segment of every chain) and the replays are the engine's worst case.

Derivatives: the segment Jacobians are ``Segments.linearize``'s. The Lagrangian is a sum of
per-segment terms, so its Hessian is block diagonal: one (nx + L n_muscles)^2 block per segment
plus the (nq + nv)^2 endpoint block (differences of ``mj_forward``). ``hessian='block-bfgs'``
(default) keeps one damped-BFGS matrix per segment, updated from y_k = (J_k(z) - J_k(z_prev))^T
lambda_k (partitioned quasi-Newton); ``'finite-difference'`` takes every block by second
differences of the segment map (one batched rollout call of N (1 + n + n (n + 1) / 2) segments,
n = nx + L n_muscles); ``'limited-memory'`` is IPOPT's L-BFGS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.rollout import RolloutEngine
from envs.task import CompiledTask
from optim.collocation import coo_sum_index
from optim.result import rank
from optim.reference.settings import REFERENCE_HESSIANS, ITERATE_TOL, PATH_SHARPNESS, REPLAY_TOL, check_sharpness
from optim.segments import TRANSITION_EPS, Endpoint, Segments, check_count
from optim.spline import SplineParameterization

SECOND_STEP = np.finfo(float).eps ** (1 / 3)  # forward second differences: truncation h f''' against rounding eps f / h^2
START_WINDOW_S = 0.05
"""A coordinate that starts on its bound keeps the bound itself, not bound + margin, this long."""


def angle_bounds(task: CompiledTask, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of qpos: the coordinates' ranges narrowed by ``margin``, the elbow also above its
    hyperextension limit + ``margin``; unbounded elsewhere."""
    qadr = np.array([task.model.joint(c).qposadr[0] for c in task.coordinates])
    lo, hi = np.full(task.model.nq, -np.inf), np.full(task.model.nq, np.inf)
    lo[qadr] = [task.ranges[c][0] + margin for c in task.coordinates]
    hi[qadr] = [task.ranges[c][1] - margin for c in task.coordinates]
    elbow = qadr[task.coordinates.index("r_elbow_flex")]
    lo[elbow] = max(lo[elbow], task.hyperextension_limit + margin)
    return lo, hi


def replay_summary(method_mps: float, record: dict) -> dict:
    """result.json's ``replay``: a method's own objective against its open-loop replay's ``record``."""
    replayed = record["objective_mps"]
    error = np.inf if replayed is None else abs(replayed - method_mps) / max(abs(method_mps), 1e-12)
    return {"objective_method_mps": method_mps, "objective_replayed_mps": replayed, "relative_error": error,
            "within_tolerance": error <= REPLAY_TOL, "tolerance": REPLAY_TOL, "feasible": record["feasible"]}


@dataclass
class Replay:
    """An iterate's excitations simulated open loop by the engine (:meth:`MultipleShooting.replay`)."""

    z: np.ndarray
    """The iterate (scaled)."""
    controls: np.ndarray
    """Its controls: the excitations U (n_controls, n_muscles) or the spline's knots K."""
    excitations: np.ndarray
    """(n_controls, n_muscles) as the engine played them."""
    unclipped: np.ndarray
    """The same before the clip to [0, 1]."""
    method_objective_mps: float
    """The NLP's own objective at the iterate (m/s)."""
    record: dict
    """The replay's metrics (``Metrics.record``: objective_mps, violation, feasible, ...)."""
    iteration: int
    """The iterate's IPOPT iteration (0: the guess itself)."""

    @property
    def counts(self) -> bool:
        """Whether the replay is a solution: feasible, and reproducing its method's objective (REPLAY_TOL)."""
        error = replay_summary(self.method_objective_mps, self.record)["relative_error"]
        return bool(self.record["feasible"] and error <= REPLAY_TOL)

    def rank(self) -> tuple:
        """``optim.result.rank`` of the replay, one that does not count (:attr:`counts`) taken as infeasible."""
        return rank({**self.record, "feasible": self.counts})


@dataclass(frozen=True)
class ShootingScales:
    """Typical magnitudes: the optimizer sees x / scale; defects are divided by the state scales."""

    qpos: float = 1.0  # rad
    qvel: float = 10.0  # rad/s
    act: float = 1.0
    control: float = 1.0
    knot: float = 1.0
    objective: float = 0.1  # per m/s


class MultipleShooting:
    """The multiple-shooting NLP of one task (module docstring), with cyipopt's callback names.

    Free vector (scaled): z = [s_1 .. s_N (row-major), C] / scale, where C is the excitations U
    (n_controls x n_muscles, row-major) or, with a spline, its free knots K (its layout). Segment
    k's local variables are [s_k, U_k (its L intervals)] or [s_k, K]: with a spline every segment
    shares K, so each iteration's N block updates all refine the curvature in K.
    Constraints: [defects (N nx), path rows (per segment its kept rows of :meth:`_path`: smooth max
    and min, or every inner step in the start window), hand x at T].

    A robust task (K > 1 variants, ``CompiledTask.variants``) has K chains of N segments, one per
    variant, all driven by the same C from the same start: z = [s^1 .. s^K, C, t] / scale, with
    every chain's defects, path rows and hand row, and the epigraph of the worst-case objective:
    maximise t subject to v^k(s^k_N) - t >= 0 for every chain k.
    """

    def __init__(self, task: CompiledTask, block: int = 1, spline: SplineParameterization | None = None,
                 hessian: str = "block-bfgs", margin: float = 1e-6, scales: ShootingScales = ShootingScales(),
                 nthread: int | None = None, differences: str = "forward", stall_iterations: int = 20,
                 stall_tol: float = 1e-4, path_sharpness: float | None = PATH_SHARPNESS, hold_steps: int = 1):
        if hessian not in REFERENCE_HESSIANS:
            raise ValueError(f"unknown hessian {hessian!r}; choose from {', '.join(REFERENCE_HESSIANS)}")
        if differences not in TRANSITION_EPS:
            raise ValueError(f"unknown differences {differences!r}; choose from {', '.join(TRANSITION_EPS)}")
        if spline is not None and spline.task is not task:
            raise ValueError("the spline parameterization belongs to another compiled task")
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be >= 0, got {margin}")
        check_sharpness(path_sharpness)
        check_count("hold_steps", hold_steps)
        self.task, self.spline, self.hessian_mode, self.margin = task, spline, hessian, float(margin)
        self.seg, self.end = Segments(task, block, nthread, differences == "central"), Endpoint(task)
        self.engine = RolloutEngine(task, nthread=1)
        seg, nm, L = self.seg, task.n_muscles, self.seg.block
        self.L, self.nm, self.nx, self.nq, self.nv = L, nm, seg.nx, seg.nq, seg.nv
        self.N = N = task.n_controls // L
        self.K = K = len(task.variants)
        self.NT = NT = K * N
        """Segments of all chains (chain k holds segments k N .. k N + N - 1)."""
        self.epigraph = K > 1
        self._segment_variant = np.repeat(np.arange(K), N)
        self.n_sub = seg.n_steps - 1
        self.path_sharpness = path_sharpness
        self.n_window = min(N, int(np.ceil(START_WINDOW_S / (L * task.task.control_dt))))
        # Segments whose inner steps are each a constraint: the start window (a bound held exactly
        # cannot be aggregated conservatively), or all of them without aggregation.
        self.n_exact = N if path_sharpness is None else self.n_window
        self.n_path_seg = (2 + self.n_sub) * self.nq
        exact = np.arange(N)[:, None] < self.n_exact
        self._path_keep = np.tile(np.hstack([np.broadcast_to(~exact & (self.n_sub > 0), (N, 2 * self.nq)),
                                             np.broadcast_to(exact, (N, self.n_sub * self.nq))]), (K, 1))
        if spline is None:
            self.nc, self.nc_seg, c_scale = task.n_controls * nm, L * nm, scales.control
        else:
            self.nc = self.nc_seg = spline.n_params
            c_scale = scales.knot
            n_free = spline.n_knots - 1
            # dU_k / dK (N, L nm, n_params): U[j, m] = sum_i W[j, 1 + i] K[m n_free + i] + W[j, 0] a0[m].
            G = np.zeros((N, L, nm, nm, n_free))
            G[:, :, np.arange(nm), np.arange(nm), :] = spline.basis[:, None, 1:].reshape(N, L, 1, n_free)
            self._G = np.tile(G.reshape(N, L * nm, nm * n_free), (K, 1, 1))
            self._u_fixed = np.tile((spline.basis[:, :1] * task.initial_activation[None, :]).reshape(N, L * nm), (K, 1))
        self.nz_seg = self.nx + self.nc_seg
        self.off_c = NT * self.nx
        self.n = self.off_c + self.nc + int(self.epigraph)
        self.x_scale = np.concatenate([np.full(seg.nq, scales.qpos), np.full(seg.nv, scales.qvel),
                                       np.full(seg.na, scales.act)])
        self.local_scale = np.concatenate([self.x_scale, np.full(self.nc_seg, c_scale)])
        self.scale = np.concatenate([np.tile(self.x_scale, NT), np.full(self.nc, c_scale), np.ones(int(self.epigraph))])
        self.objective_scale = scales.objective
        self.x0 = task.initial_state[seg.state_index]
        self.n_def, self.n_path = NT * self.nx, int(self._path_keep.sum())
        self.row_end = self.n_def + self.n_path
        """The first hand row (one per chain; then, robust, one epigraph row per chain)."""
        self.m = self.row_end + K * (1 + int(self.epigraph))
        self._end_nodes = np.arange(K) * N + N - 1
        self._end_cols = self._end_nodes[:, None] * self.nx + np.arange(self.nq + self.nv)  # (K, nq + nv)
        self._cache: dict[bytes, dict] = {}
        self._bfgs: dict | None = None
        self._build_structure()
        self._cl, self._cu = self.bounds()[2:]
        self.stall_iterations, self.stall_tol = int(stall_iterations), float(stall_tol)
        self.best: Replay | None = None
        """The accepted iterate whose open-loop replay is the best feasible one (see :meth:`on_iterate`)."""
        self.history: list[tuple[float, float]] = []
        """(iterate objective, best replayed objective so far) per accepted iterate, m/s."""
        self.stalled = False
        self.hold_steps = int(hold_steps)
        """Physics steps per transition derivative (``Segments.linearize``, ``HOLD_STEPS``)."""
        self.iteration_offset = 0
        """Added to IPOPT's iteration count (a continued solve counts on)."""
        self.n_replays = 0
        """Whole-toss rollouts of ``engine`` (replays, the guess's own)."""
        self.screen_limit: int | None = None
        """Set for a screen (:func:`screen_guess`): IPOPT stops at this iteration; None: the solve goes on."""

    # ---- layout -------------------------------------------------------------------------------
    def pack(self, S: np.ndarray, U: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        """Physical nodes S (NT, nx) (s_1 .. s_N of each chain) and controls U (n_controls, nm) or
        knots K -> z (robust: t the lowest objective of the chains' end nodes)."""
        controls = np.ravel(U) if self.spline is None else np.ravel(K)
        t = [min(self.end.value(y)[1] for y in S[self._end_nodes, : self.nq + self.nv])] if self.epigraph else []
        return np.concatenate([np.ravel(S), controls, t]) / self.scale

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled z -> physical (S (NT, nx), C: U (n_controls, nm) or K (n_params,))."""
        p = z * self.scale
        S, C = p[: self.off_c].reshape(self.NT, self.nx), p[self.off_c: self.off_c + self.nc]
        return S, (C.reshape(-1, self.nm) if self.spline is None else C)

    def unclipped(self, C: np.ndarray) -> np.ndarray:
        """(n_controls, nm) excitations before the clip to [0, 1]: U itself, or W K + W_0 a_0."""
        if self.spline is None:
            return C
        return self.spline.basis @ self.spline.knots(C)[0]

    def _local(self, S: np.ndarray, C: np.ndarray) -> np.ndarray:
        """(NT, nz_seg) physical [start state, controls] of every segment."""
        chains = S.reshape(self.K, self.N, self.nx)
        starts = np.concatenate([np.broadcast_to(self.x0, (self.K, 1, self.nx)), chains[:, :-1]], axis=1)
        controls = (np.tile(C.reshape(self.N, self.nc_seg), (self.K, 1)) if self.spline is None
                    else np.broadcast_to(C, (self.NT, self.nc)))
        return np.hstack([starts.reshape(self.NT, self.nx), controls])

    def _inputs(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local variables (NT, P, nz_seg) -> segment starts (NT P, nx), excitations (NT P, L, nm)
        and the variant of each (NT P,)."""
        x, c = local[..., : self.nx], local[..., self.nx:]
        u = c if self.spline is None else np.einsum("nuk,npk->npu", self._G, c) + self._u_fixed[:, None]
        variant = np.repeat(self._segment_variant, local.shape[1])
        return x.reshape(-1, self.nx), u.reshape(-1, self.L, self.nm), variant

    def bounds(self):
        """(lb, ub) of z and (cl, cu) of the constraints."""
        t, seg, mg = self.task, self.seg, self.margin
        q_lo, q_hi = angle_bounds(t, mg)
        # Node activations are unbounded: the simulator keeps them in their range from the first step
        # (MuJoCo's muscle in [0.01, 1]; the compliant muscle's at most 1, its state free below 0.01
        # as OpenSim's is), so a solution (zero defects) has them in range anyway, and bounds would
        # only add barrier terms that pull the solution (docs/decisions.md#transcription).
        x_lo = np.concatenate([q_lo, np.full(seg.nv + seg.na, -np.inf)])
        x_hi = np.concatenate([q_hi, np.full(seg.nv + seg.na, np.inf)])
        c_lo, c_hi = (np.zeros(self.nc), np.ones(self.nc)) if self.spline is None else self.spline.bounds
        N, nq, inf = self.N, seg.nq, np.full(seg.nq, np.inf)
        node_lo, node_hi = np.tile(x_lo, (N, 1)), np.tile(x_hi, (N, 1))
        # Path rows of a segment: smooth max <= hi, smooth min >= lo, then every inner step.
        path_lo = np.tile(np.concatenate([-inf, q_lo, np.tile(q_lo, self.n_sub)]), (N, 1))
        path_hi = np.tile(np.concatenate([q_hi, inf, np.tile(q_hi, self.n_sub)]), (N, 1))
        # A start on a bound (say Arm26 in its own default pose, elbow 0, the hyperextension limit) cannot
        # leave it by the margin while the activations build up, whatever the controls: there the bound
        # itself applies.
        q0, nodes = self.x0[:nq], self.n_window
        node_lo[:nodes, :nq] = np.where(q0 < q_lo, q_lo - mg, q_lo)
        node_hi[:nodes, :nq] = np.where(q0 > q_hi, q_hi + mg, q_hi)
        path_lo[:nodes, 2 * nq:] = np.tile(node_lo[0, :nq], self.n_sub)
        path_hi[:nodes, 2 * nq:] = np.tile(node_hi[0, :nq], self.n_sub)
        K, epi = self.K, int(self.epigraph)
        node_lo, node_hi, path_lo, path_hi = (np.tile(a, (K, 1)) for a in (node_lo, node_hi, path_lo, path_hi))
        lb = np.concatenate([node_lo.ravel(), c_lo, np.full(epi, -np.inf)])
        ub = np.concatenate([node_hi.ravel(), c_hi, np.full(epi, np.inf)])
        cl = np.concatenate([np.zeros(self.n_def), path_lo[self._path_keep], np.full(K, t.anterior_limit + mg),
                             np.zeros(K * epi)])
        cu = np.concatenate([np.zeros(self.n_def), path_hi[self._path_keep], np.full(K * (1 + epi), np.inf)])
        return lb / self.scale, ub / self.scale, cl, cu

    # ---- evaluation ---------------------------------------------------------------------------
    def _evaluate(self, z: np.ndarray, jacobian: bool = False) -> dict:
        """Segment outputs at z (cached per z: IPOPT asks several callbacks at the same point)."""
        key = z.tobytes()
        entry = self._cache.get(key)
        if entry is None:
            if len(self._cache) >= 4:
                self._cache.pop(next(iter(self._cache)))
            S, C = self.unpack(z)
            entry = {"S": S, "C": C, "local": self._local(S, C), "y": S[self._end_nodes, : self.nq + self.nv]}
            entry["end"] = np.array([self.end.value(y) for y in entry["y"]])  # (K, 2)
            self._cache[key] = entry
        x, u, variant = self._inputs(entry["local"][:, None])
        if "state" not in entry:
            entry["state"] = self.seg.simulate(x, u, variant)
            entry["end_state"], q_inner = self.seg.outputs(entry["state"])
            entry["path"], entry["path_weights"] = self._path(q_inner)
        if jacobian and "J" not in entry:
            _, _, D, inner = self.seg.linearize(x, u, entry["state"], self.hold_steps, variant)
            path_jac = self._path_jacobian(entry["path_weights"], inner)
            # Outputs: end state / state scale, path rows; columns: [start, U_k] -> [start, K].
            J = np.concatenate([D / self.x_scale[:, None], path_jac], axis=1)
            if self.spline is not None:
                J = np.concatenate([J[:, :, : self.nx], J[:, :, self.nx:] @ self._G], axis=2)
            entry["J"] = J * self.local_scale
            entry["end_jac"] = np.array([self.end.jacobian(y) for y in entry["y"]])  # (K, 2, nq + nv)
        return entry

    def _path(self, q: np.ndarray) -> tuple[np.ndarray, list | None]:
        """Path rows (..., n_path_seg) from the angles at the inner steps (..., n_sub, nq): the
        Kreisselmeier-Steinhauser smooth max and min of every coordinate over the segment, then each
        step; and the weights of the steps in the smooth max and min (for :meth:`_path_jacobian`).

        KS(v) = max v + log(sum exp(rho (v - max v))) / rho lies between max v and max v + log(n_sub) / rho,
        so its bound keeps every step within range (conservative by at most 3.7e-4 rad at rho = 1e4,
        40-ms segments), with two rows per coordinate and segment instead of 39 (why:
        docs/decisions.md#transcription).
        """
        lead = q.shape[:-2]
        flat = q.reshape(*lead, -1)
        if self.n_sub == 0 or self.path_sharpness is None:
            smooth, weights = np.zeros((*lead, 2 * self.nq)), None
        else:
            rho, parts, weights = self.path_sharpness, [], []
            for sign in (1.0, -1.0):  # max of q, then -max of -q
                v = sign * q
                top = v.max(axis=-2, keepdims=True)
                w = np.exp(rho * (v - top))
                total = w.sum(axis=-2, keepdims=True)
                parts.append(sign * (top + np.log(total) / rho)[..., 0, :])
                weights.append(w / total)
            smooth = np.concatenate(parts, axis=-1)
        return np.concatenate([smooth, flat], axis=-1), weights

    def _path_jacobian(self, weights: list | None, dq: np.ndarray) -> np.ndarray:
        """(..., n_path_seg, n_cols) Jacobian of the path rows from that of the inner angles dq (...,
        n_sub, nq, n_cols) and the weights of :meth:`_path` (those of the same angles)."""
        lead = dq.shape[:-3]
        flat_jac = dq.reshape(*lead, -1, dq.shape[-1])
        if weights is None:
            smooth_jac = np.zeros((*lead, 2 * self.nq, dq.shape[-1]))
        else:
            smooth_jac = np.concatenate([np.einsum("...sq,...sqc->...qc", w, dq) for w in weights], axis=-2)
        return np.concatenate([smooth_jac, flat_jac], axis=-2)

    def objective(self, z: np.ndarray) -> float:
        if self.epigraph:
            return -self.objective_scale * float(z[-1] * self.scale[-1])
        return -self.objective_scale * float(self._evaluate(z)["end"][0, 1])

    def gradient(self, z: np.ndarray) -> np.ndarray:
        grad = np.zeros(self.n)
        if self.epigraph:
            grad[-1] = -self.objective_scale * self.scale[-1]
            return grad
        e = self._evaluate(z, jacobian=True)
        cols = self._end_cols[0]
        grad[cols] = -self.objective_scale * e["end_jac"][0, 1] * self.scale[cols]
        return grad

    def constraints(self, z: np.ndarray) -> np.ndarray:
        e = self._evaluate(z)
        epigraph = e["end"][:, 1] - z[-1] * self.scale[-1] if self.epigraph else []
        return np.concatenate([((e["end_state"] - e["S"]) / self.x_scale).ravel(), e["path"][self._path_keep],
                               e["end"][:, 0], epigraph])

    def violation(self, z: np.ndarray) -> float:
        """Largest constraint violation at z (scaled defects, rad, m)."""
        g = self.constraints(z)
        return float(np.max(np.maximum(self._cl - g, 0.0) + np.maximum(g - self._cu, 0.0)))

    def excitations(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n_controls, nm) excitations of z as the engine plays them, and before the clip."""
        _, C = self.unpack(z)
        unclipped = self.unclipped(C)
        played = np.clip(unclipped, 0.0, 1.0) if self.spline is None else self.spline.excitations(C)[0]
        return played, unclipped

    def replay(self, z: np.ndarray, method_mps: float, iteration: int) -> Replay:
        """z's excitations simulated open loop by the engine, beside the method's objective ``method_mps``
        at IPOPT's ``iteration``."""
        played, unclipped = self.excitations(z)
        self.n_replays += 1
        return Replay(z.copy(), self.unpack(z)[1], played, unclipped, method_mps,
                      self.engine.simulate(played[None]).metrics.record(0), iteration)

    def on_iterate(self, iteration: int, z: np.ndarray) -> bool:
        """Replay every accepted iterate within ITERATE_TOL whose objective beats the best replay so far
        (one rollout) and keep the best feasible replay that agrees with its iterate (:attr:`best`);
        False (stop) once that best and the iterates' own objective have both stayed within
        ``stall_tol`` (relative) of it for ``stall_iterations``, or at :attr:`screen_limit`. IPOPT's
        own tests seldom pass on these kinked problems (docs/decisions.md#polishes)."""
        iteration += self.iteration_offset
        method, violation = -self.objective(z) / self.objective_scale, self.violation(z)
        best = -np.inf if self.best is None else self.best.record["objective_mps"]
        # An iterate no better than the best replay would need a replay above its own objective to beat it.
        if violation <= ITERATE_TOL and method > best:
            run = self.replay(z, method, iteration)
            if run.counts and run.record["objective_mps"] > best:
                self.best = run
                best = run.record["objective_mps"]
        self.history.append((method, best))
        if self.best is not None and len(self.history) > self.stall_iterations:
            window = np.array(self.history[-self.stall_iterations - 1:])
            tol = self.stall_tol * max(abs(best), 1e-12)
            self.stalled = bool(best - window[0, 1] <= tol and np.max(window[:, 0]) - best <= tol)
        return not self.stalled and (self.screen_limit is None or iteration < self.screen_limit)

    def snapshot(self) -> dict:
        """What a solve continued in another process needs of this one (:meth:`restore`)."""
        return {"bfgs": self._bfgs, "best": self.best, "history": list(self.history), "stalled": self.stalled}

    def restore(self, snapshot: dict) -> None:
        self._bfgs, self.best, self.history = snapshot["bfgs"], snapshot["best"], list(snapshot["history"])
        self.stalled = snapshot["stalled"]

    def _local_columns(self) -> np.ndarray:
        """(NT, nz_seg) global columns of each segment's local variables (-1: the fixed s_0)."""
        k = np.arange(self.N)[:, None]
        state = (k - 1) * self.nx + np.arange(self.nx)
        state[0] = -1
        chains = np.arange(self.K)[:, None, None] * self.N * self.nx
        state = np.where(state >= 0, state[None] + chains, -1).reshape(self.NT, self.nx)
        stride = self.nc_seg if self.spline is None else 0
        controls = np.tile(self.off_c + k * stride + np.arange(self.nc_seg), (self.K, 1))
        return np.hstack([state, controls])

    def _build_structure(self) -> None:
        NT, nx, nz, nq, K = self.NT, self.nx, self.nz_seg, self.nq, self.K
        cols = self._local_columns()
        path_rows = np.full(self._path_keep.shape, -1)
        path_rows[self._path_keep] = self.n_def + np.arange(self.n_path)
        seg_rows = np.hstack([np.arange(NT)[:, None] * nx + np.arange(nx), path_rows])
        self._row_keep = seg_rows >= 0
        self._jac_keep = self._row_keep[:, :, None] & (cols[:, None, :] >= 0)
        end = self._end_cols
        rows = [np.broadcast_to(seg_rows[:, :, None], self._jac_keep.shape)[self._jac_keep],
                np.arange(self.n_def), np.repeat(self.row_end + np.arange(K), nq)]
        columns = [np.broadcast_to(cols[:, None, :], self._jac_keep.shape)[self._jac_keep],
                   np.arange(self.n_def), end[:, :nq].ravel()]  # -s_{k+1}; hand x(qpos of s_N)
        if self.epigraph:  # v^k(s^k_N) - t: the chain's end node, then t
            rows.append(np.repeat(self.row_end + K + np.arange(K), end.shape[1] + 1))
            columns.append(np.hstack([end, np.full((K, 1), self.n - 1)]).ravel())
        self._jac_rows = np.concatenate(rows).astype(np.int32)
        self._jac_cols = np.concatenate(columns).astype(np.int32)
        # Hessian: each segment's lower triangle over its local columns (increasing globally; shared
        # knots are summed), and the endpoint block.
        a, b = np.tril_indices(nz)
        hr, hc = cols[:, a], cols[:, b]
        self._tril, self._hess_keep = (a, b), (hr >= 0) & (hc >= 0)
        ea, eb = np.tril_indices(end.shape[1])
        self._end_tril = (ea, eb)
        self._hess_rows, self._hess_cols, self._hess_index = coo_sum_index(
            np.concatenate([hr[self._hess_keep], end[:, ea].ravel()]),
            np.concatenate([hc[self._hess_keep], end[:, eb].ravel()]), self.n)

    def jacobianstructure(self):
        return self._jac_rows, self._jac_cols

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        e = self._evaluate(z, jacobian=True)
        end_scale = self.scale[self._end_cols]
        hand_x = (e["end_jac"][:, 0, : self.nq] * end_scale[:, : self.nq]).ravel()
        parts = [e["J"][self._jac_keep], -np.ones(self.n_def), hand_x]
        if self.epigraph:
            slopes = e["end_jac"][:, 1] * end_scale
            parts.append(np.hstack([slopes, np.full((self.K, 1), -self.scale[-1])]).ravel())
        return np.concatenate(parts)

    # ---- Hessian of the Lagrangian --------------------------------------------------------------
    def hessianstructure(self):
        return self._hess_rows, self._hess_cols

    def hessian(self, z: np.ndarray, lagrange: np.ndarray, obj_factor: float) -> np.ndarray:
        e = self._evaluate(z, jacobian=True)
        lam = np.zeros(self._row_keep.shape)
        lam[:, : self.nx] = lagrange[: self.n_def].reshape(self.NT, self.nx)
        lam[:, self.nx:][self._path_keep] = lagrange[self.n_def: self.row_end]
        blocks = self._fd_blocks(e, lam) if self.hessian_mode == "finite-difference" else self._bfgs_blocks(e, lam)
        K, a, b = self.K, *self._tril
        ea, eb = self._end_tril
        hand = lagrange[self.row_end: self.row_end + K]
        # The objective's weight on each end node: its epigraph row's multiplier, or -sigma times the scale.
        velocity = lagrange[self.row_end + K:] if self.epigraph else [-obj_factor * self.objective_scale]
        end_blocks = []
        for k in range(K):
            s = self.scale[self._end_cols[k]]
            end_blocks.append((self.end.hessian(e["y"][k], np.array([hand[k], velocity[k]])) * np.outer(s, s))[ea, eb])
        values = np.concatenate([blocks[:, a, b][self._hess_keep], *end_blocks])
        return np.bincount(self._hess_index, values, minlength=self._hess_rows.size)

    def _fd_blocks(self, e: dict, lam: np.ndarray) -> np.ndarray:
        """(NT, nz, nz) second differences of phi_k = lam_k . out_k in scaled local variables:
        H_ab = (phi(z + h_a + h_b) - phi(z + h_a) - phi(z + h_b) + phi(z)) / (h_a h_b)."""
        local, N, nz = e["local"], self.NT, self.nz_seg
        step = SECOND_STEP * np.maximum(np.abs(local) / self.local_scale, 1.0) * self.local_scale
        # Step backwards where two steps would pass the upper limit 1 of an activation, excitation
        # or knot (MuJoCo clamps activations and excitations there, which flattens the differences).
        limit = np.concatenate([np.full(self.nq + self.nv, np.inf), np.ones(nz - self.nq - self.nv)])
        step = np.where(local + 2 * step > limit, -step, step)
        a, b = np.triu_indices(nz)
        batch = np.repeat(local[:, None], 1 + nz + a.size, axis=1)
        batch[:, 1 + np.arange(nz), np.arange(nz)] += step
        pairs = 1 + nz + np.arange(a.size)
        batch[:, pairs, a] += step[:, a]
        batch[:, pairs, b] += step[:, b]  # a == b: 2 h_a
        end_state, q_inner = self.seg.run(*self._inputs(batch))
        out = np.hstack([end_state / self.x_scale, self._path(q_inner)[0]])
        phi = np.einsum("nbo,no->nb", out.reshape(N, batch.shape[1], -1), lam)
        h = step / self.local_scale
        f0, fi, fij = phi[:, :1], phi[:, 1: 1 + nz], phi[:, 1 + nz:]
        H = np.zeros((N, nz, nz))
        H[:, a, b] = (fij - fi[:, a] - fi[:, b] + f0) / (h[:, a] * h[:, b])
        H[:, b, a] = H[:, a, b]
        return H

    def _bfgs_blocks(self, e: dict, lam: np.ndarray) -> np.ndarray:
        """(NT, nz, nz) damped BFGS (Powell's damping keeps every block positive definite): with
        s = z_k - z_k,prev and y = (J_k - J_k,prev)^T lam_k, r = theta y + (1 - theta) B s,
        B+ = B - B s s^T B / s^T B s + r r^T / s^T r; theta = 1 unless s^T y < 0.2 s^T B s.
        B_0 = I, its control part I / (the blocks that share each control: they sum there)."""
        local = e["local"] / self.local_scale
        if self._bfgs is None:
            diag = np.ones(self.nz_seg)
            diag[self.nx:] = 1.0 / (self.NT if self.spline is not None else self.K)
            self._bfgs = {"B": np.tile(np.diag(diag), (self.NT, 1, 1)), "local": local, "J": e["J"]}
            return self._bfgs["B"]
        state = self._bfgs
        s = local - state["local"]
        y = np.einsum("no,noj->nj", lam, e["J"] - state["J"])
        B = state["B"]
        Bs = np.einsum("nij,nj->ni", B, s)
        sBs, sy = np.einsum("ni,ni->n", s, Bs), np.einsum("ni,ni->n", s, y)
        gap = sBs - sy
        theta = np.where(sy >= 0.2 * sBs, 1.0, 0.8 * sBs / np.where(gap == 0, 1.0, gap))
        r = theta[:, None] * y + (1 - theta[:, None]) * Bs
        sr = np.einsum("ni,ni->n", s, r)
        ok = (sBs > 1e-16) & (sr > 1e-16)  # blocks that did not move keep their matrix
        update = (B - np.einsum("ni,nj->nij", Bs, Bs) / np.where(ok, sBs, 1.0)[:, None, None]
                  + np.einsum("ni,nj->nij", r, r) / np.where(ok, sr, 1.0)[:, None, None])
        state["B"] = np.where(ok[:, None, None], update, B)
        state["local"], state["J"] = local, e["J"]
        return state["B"]

    def close(self):
        self.seg.close()
        self.engine.close()
