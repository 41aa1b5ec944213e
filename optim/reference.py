"""Toss references by direct multiple shooting on the simulator itself, computed once and cached.

A reference is the best open-loop excitation series found for a :class:`envs.task.TossTask`:
(a) ``free``: excitations free at every control interval (the upper reference); (b) ``spline``:
excitations confined to the shooting methods' spline space (``optim.spline``: 32 knots for
Arm28). Replayed open loop through :class:`envs.rollout.RolloutEngine`, each must reproduce its
own objective, so the transition is the simulator's own (a collocation solution of the
continuous dynamics does not survive an open-loop replay of this unstable arm).

Multiple shooting. Nodes s_k = (qpos, qvel, act) at t_k = k L dt_c, k = 0 .. N (N = n_controls / L,
s_0 the task's static start, fixed; L = ``block``, 4 by default: 40-ms shots, each of them the
simulator's own steps, so the 10-ms excitations and the 10-ms activation time constant are
resolved whatever L is); controls U (n_controls x n_muscles). Segment k is L control intervals
of MuJoCo steps (10 per interval: the engine's dynamics exactly):

    (F_k(s_k, U_k) - s_{k+1}) / state_scale = 0      defects
    KSmax_k(q) <= hi - margin, KSmin_k(q) >= lo + margin   the physics steps inside segment k
                                                     (at the nodes: bounds of their angles)
    hand_x(s_N) - anterior_limit >= margin           (m)
    minimise  -objective_scale * v_hand,y(s_N)       (m/s)

``margin`` (1e-6 rad or m) keeps the replay strictly feasible despite the solver's tolerances.
Only the angles of the nodes are bounded (the simulator keeps the activations in range).
KSmax and KSmin are Kreisselmeier-Steinhauser smooth bounds of each coordinate over a segment's
inner steps, conservative by construction (``MultipleShooting._path``): every step stays in range
with two rows per coordinate and segment instead of one per step (in the first ``START_WINDOW_S``,
and with ``path_sharpness=None`` everywhere, every step is its own row).
Spline (b): the free knots K (within the spline's bounds) replace U as variables and
U = clip(W K + W_0 a_0, 0, 1) feeds every segment, exactly as in the shooting methods: MuJoCo
clamps the excitations to their range and its transition derivatives are zero there, which is
the derivative of the clip (result.json records how much of the spline is clipped). Constraining
0 <= W K + W_0 a_0 <= 1 instead (1 600 linear rows on 32 knots) made the KKT systems degenerate:
MUMPS kept enlarging its workspace and one guess ran for over 20 minutes. Every segment shares K,
so the per-segment curvature updates below all refine the 32-dimensional curvature in K.

Robust tasks (``model_error > 0``, ``envs.task``): the NLP holds one chain of N segments per
variant of the model-error set, every chain driven by the same controls from the same start, each
with its own defects, path rows and hand row; the objective is the epigraph of the worst case,
maximise t subject to v^k(s^k_N) >= t for every chain k. The Hessian stays block diagonal (one
block per segment of every chain) and the replays are the engine's worst case.

Derivatives. The segment Jacobians come from MuJoCo's one-step transition derivatives
(``mjd_transitionFD``, forward differences by default, skipping the position stage where it can),
chained over the segment: cheaper than one batched call of N (1 + nx + L n_muscles)
forward-difference segment rollouts and more accurate (differences over a whole 10-step segment
had left IPOPT's dual infeasibility stalled near 0.2). The muscles' rows and columns are closed
form (:func:`muscle_step_derivatives`: an excitation moves only its
own activation within a step, and an activation depends on no other state), which leaves MuJoCo the
joint rows (a probe on Arm28: 29 us per call with the control columns, 19 without). Those change
smoothly with the state, so MuJoCo differences every ``HOLD_STEPS`` (5)-th physics step and the
segment's last, and the joint rows are linear in time in between: 450 calls per iteration instead
of 2 000, for segment Jacobians within 1e-3 of every step's. The Lagrangian is a sum of per-segment terms, so its Hessian
is block diagonal: one (nx + L n_muscles)^2 block per segment plus the (nq + nv)^2 endpoint block
(differences of ``mj_forward``). ``hessian='block-bfgs'`` (default) keeps one damped-BFGS
matrix per segment, updated from y_k = (J_k(z) - J_k(z_prev))^T lambda_k (partitioned
quasi-Newton); ``'finite-difference'`` takes every block by second differences of the segment
map (one batched rollout call of N (1 + n + n (n + 1) / 2), n = nx + L n_muscles: ~10 times the
cost of an iteration); ``'limited-memory'`` is IPOPT's L-BFGS.

Several initial guesses (``n_guesses``): the static excitations, the best tosses of short CMA-ES
searches over the knots (``cmaes_guesses``) and random spline perturbations of the static knots,
shrunk until the arm stays within its ranges; for (a) also the best (b). Every guess is screened
(:func:`screen_guess`: its first ``screen_iterations``) and the best ``polish_guesses`` by their
screens are polished (:func:`polish_guess`: on from there); more are polished while the best is unconfirmed. Every accepted iterate with a small violation
is replayed open loop (one rollout); a polish ends when neither that best replay nor the iterates'
objective has moved for ``stall_iterations`` (or at ``max_iter``, or by IPOPT's own tests). The
best replayed feasible solve is kept; until a second solve confirms it (``confirm_tol``), rounds of
further guesses run (at most ``extra_guesses``, each screened and polished): new CMA-ES seeds, for (b) alternating with hops
from the best solve; a (b) still unconfirmed then solves (a) from its best and starts once more
from the spline fits of that (a)'s best solves (``fit_free_round``). A confirmation counts starts,
not solves: two solves whose guesses share an origin count once. result.json records the spread of
all of them and whether the best was confirmed.

Cache: ``runs/reference/<model>-<free|spline>-<hash>/`` (hash of the task dict, the compiled
model, the start state, the settings and :data:`VERSION`) holds ``result.json``, ``excitations.npy``, the trajectory files
and ``digests.json`` (the SHA-256 of each of them); :func:`reference` returns it without recomputing. An entry
whose files do not match their digests, or whose replay no longer gives its objective, is recomputed and
replaced (one line on stderr says so); an entry appears and is replaced by one rename, so a reader never
sees half of one, and of concurrent writers the last complete write wins.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from envs.records import read_json
from envs.rollout import RolloutEngine, Rollouts
from envs.task import CompiledTask, TossTask
from optim.collocation import coo_sum_index
from optim.ipopt import solve_ipopt
from optim.record import RunResult, replays_to, write_config, write_run
from optim.segments import TRANSITION_EPS, Endpoint, Segments, check_count
from optim.spline import SplineParameterization

VERSION = 12
"""Bumped when the method changes what it returns; part of the cache key."""
DEFAULT_CACHE = Path("runs") / "reference"
HESSIANS = ("block-bfgs", "finite-difference", "limited-memory")
SECOND_STEP = np.finfo(float).eps ** (1 / 3)  # forward second differences: truncation h f''' against rounding eps f / h^2
ITERATE_TOL = 1e-6
"""Constraint violation (scaled defects, rad, m) up to which an iterate is a candidate trajectory."""
HOLD_STEPS = 5
"""Physics steps per transition derivative of the joint rows (``Segments.linearize``: linear in
time in between, the muscles' rows closed form at every step). Evidence: ``docs/decisions.md``, reference constants."""
SCREEN_RANK_VIOLATION = 0.1
"""A screen's objective ranks its guess if its violation is at most this (scaled defects, rad, m):
a screen cut at ``screen_iterations`` is still infeasible (Arm28 (b), iteration 100: 2e-3 to 3e-2).
Evidence: ``docs/decisions.md``, reference constants."""
START_WINDOW_S = 0.05
"""A coordinate that starts on its bound keeps the bound itself, not bound + margin, this long."""
PATH_SHARPNESS = 1e4
"""rho (per rad or m) of the smooth max and min that bound the angles over a segment's inner steps
(``MultipleShooting._path``); None: one constraint row per step. Evidence: ``docs/decisions.md``, reference constants."""
REPLAY_TOL = 0.01
"""The replayed objective must be within this relative error of the method's own."""
FIT_FREE_TOL, FIT_FREE_STARTS = 0.01, 2
"""(b)'s last round (``fit_free_round``) starts from the spline fits of at most FIT_FREE_STARTS solves of
its free reference (a), the best, within FIT_FREE_TOL (relative) of that (a)."""
BEATEN_TOL = 1e-3
"""Relative margin by which a feasible toss of the same spline space must beat reference (b) to
show that the reference solve missed its optimum (below it: solver tolerances)."""


def _check_sharpness(value) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                              or not (np.isfinite(value) and value > 0)):
        raise ValueError(f"path_sharpness must be None or a positive number, got {value!r}")


# ---- the simulator over shooting segments ----------------------------------------------------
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


# ---- the NLP ---------------------------------------------------------------------------------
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
        if hessian not in HESSIANS:
            raise ValueError(f"unknown hessian {hessian!r}; choose from {', '.join(HESSIANS)}")
        if differences not in TRANSITION_EPS:
            raise ValueError(f"unknown differences {differences!r}; choose from {', '.join(TRANSITION_EPS)}")
        if spline is not None and spline.task is not task:
            raise ValueError("the spline parameterization belongs to another compiled task")
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be >= 0, got {margin}")
        _check_sharpness(path_sharpness)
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
        self.best: dict | None = None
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
        # Node activations are unbounded: MuJoCo clamps them to their range at the first step, so a
        # solution (zero defects) has them in range anyway, and bounds would only add barrier terms
        # (800 on Arm28) that pull the solution (docs/decisions.md, reference constants).
        x_lo = np.concatenate([q_lo, np.full(seg.nv + seg.na, -np.inf)])
        x_hi = np.concatenate([q_hi, np.full(seg.nv + seg.na, np.inf)])
        c_lo, c_hi = (np.zeros(self.nc), np.ones(self.nc)) if self.spline is None else self.spline.bounds
        N, nq, inf = self.N, seg.nq, np.full(seg.nq, np.inf)
        node_lo, node_hi = np.tile(x_lo, (N, 1)), np.tile(x_hi, (N, 1))
        # Path rows of a segment: smooth max <= hi, smooth min >= lo, then every inner step.
        path_lo = np.tile(np.concatenate([-inf, q_lo, np.tile(q_lo, self.n_sub)]), (N, 1))
        path_hi = np.tile(np.concatenate([q_hi, inf, np.tile(q_hi, self.n_sub)]), (N, 1))
        # A start on a bound (Arm26's elbow rests at 0, its hyperextension limit) cannot leave it by the
        # margin while the activations build up, whatever the controls: there the bound itself applies.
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
        40-ms segments). It replaces 39 rows per coordinate and segment by two: with one row per step,
        the barrier terms of thousands of inactive rows pulled the solution off the optimum (Arm28 (b)
        7.372 against 7.407 m/s) and the KKT systems were larger (see ``PATH_SHARPNESS``).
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

    def replay(self, z: np.ndarray, method_mps: float) -> dict:
        """z's excitations simulated open loop by the engine, beside the method's objective ``method_mps``."""
        played, unclipped = self.excitations(z)
        self.n_replays += 1
        return {"z": z.copy(), "C": self.unpack(z)[1], "excitations": played, "unclipped": unclipped,
                "method_objective_mps": method_mps, "record": self.engine.simulate(played[None]).metrics.record(0)}

    def on_iterate(self, iteration: int, z: np.ndarray) -> bool:
        """Replay every accepted iterate within ITERATE_TOL whose objective beats the best replay so far
        (one rollout) and keep the best feasible replay that agrees with its iterate; stop when that best and the iterates' own objective have
        both stayed within ``stall_tol`` (relative) of it for ``stall_iterations`` (or at
        :attr:`screen_limit`). IPOPT's own tests seldom
        pass here: on the kinks of the clip and of the activation clamp the iterates chatter
        (defects 1e-14, then 1e-4) and the dual infeasibility stalls near 1e-2, for hundreds of
        iterations that no longer change the trajectory (measured on Arm28, block 1: the best replay was
        final to 1e-4 by iteration 200 to 330 of 500)."""
        iteration += self.iteration_offset
        method, violation = -self.objective(z) / self.objective_scale, self.violation(z)
        best = -np.inf if self.best is None else self.best["record"]["objective_mps"]
        # An iterate no better than the best replay would need a replay above its own objective to beat it.
        if violation <= ITERATE_TOL and method > best:
            run = self.replay(z, method)
            if _rank(run)[0] and run["record"]["objective_mps"] > best:
                self.best = run | {"iteration": iteration}
                best = run["record"]["objective_mps"]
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


# ---- settings, guesses, one solve ------------------------------------------------------------
@dataclass(frozen=True)
class ReferenceSettings:
    """How a reference is computed; all of it is part of the cache key."""

    spline: bool = False
    """False: reference (a), free excitations; True: reference (b), the spline's knots."""
    n_knots: int = 5
    block: int = 4
    """Control intervals per shooting segment (nodes every ``block`` x 10 ms; the excitations still
    change every 10 ms and the joint ranges hold at every physics step). Which optimum a solve
    finds depends on it. Fewer nodes cost the same transition derivatives (one call per physics step)
    and a smaller KKT system. Evidence: ``docs/decisions.md``, reference constants."""
    path_sharpness: float | None = PATH_SHARPNESS
    """Joint ranges inside a segment: smooth max and min per coordinate (rho, per rad), or None: a row
    per physics step (see ``PATH_SHARPNESS``). Either way every step stays within range."""
    hessian: str = "block-bfgs"
    hold_steps: int = HOLD_STEPS
    """Physics steps per transition derivative of the joint rows (``HOLD_STEPS``; 1: every step)."""
    differences: str = "forward"
    """Transition derivatives: ``forward`` (half the cost of ``central``; measured on Arm28 (b), block 1, from
    the static guess and four random ones, step 1e-6, 500 iterations without the stall stop: forward
    4 of 5 at 7.350-7.354 m/s, central 2 of 5, the others at 7.244)."""
    stall_iterations: int = 20
    stall_tol: float = 1e-4
    """A solve stops when its best replay and its iterates stayed this close this long (``on_iterate``). Evidence: ``docs/decisions.md``, reference constants."""
    n_guesses: int = 5
    cmaes_guesses: int = 2
    """Of the guesses after the static one, this many start from a short CMA-ES search over the
    spline knots (seeds ``seed``, ``seed + 1``, ...), the rest are random perturbations."""
    cmaes_rollouts: int = 300
    """Rollouts of each CMA-ES search. A short search starts IPOPT from a rougher toss, which is as
    good a start, and more diverse. Evidence: ``docs/decisions.md``, reference constants."""
    screen_iterations: int = 70
    """A screen (:func:`screen_guess`) stops here; a polish goes on from there. Evidence: ``docs/decisions.md``, reference constants."""
    polish_guesses: int = 2
    """Of the screened guesses (:func:`screen_guess`), this many, the best by their screen, are solved on
    (:func:`polish_guess`); then one more per worker at a time while the best is
    unconfirmed. Two can confirm each other."""
    extra_guesses: int = 5
    """At most this many more guesses (see ``hop_amplitude``), a round of one per worker at a time,
    while the best replay is unconfirmed: no second independent guess (a hop is not one) within
    ``confirm_tol`` (relative) of it."""
    confirm_tol: float = 1e-3
    hop_amplitude: float = 0.1
    """(b): confirming rounds alternate a hop from the best solve (its knots + U(-a, a), shrunk by
    halves until the toss is feasible) with a new CMA-ES seed: the hop tells a solve stopped short
    from a local optimum (Arm26, block 1: four hops from a 2.258 m/s best gave 2.255 to 2.279), the seed
    looks for other optima. (a) takes seeds only: the free optimum sits on a knife edge, and on
    Arm28 hops of its excitations started infeasible and ended at 5.1 and 7.3 m/s after 500 iterations."""
    fit_free_round: bool = True
    """(b): if still unconfirmed after its rounds, one more round: the spline fits of the best solves of
    a free reference (a) solved from this (b)'s best and its own guesses (it costs that (a);
    ``FIT_FREE_*``). A fit is as independent as its (a) solve's start. Evidence: ``docs/decisions.md``, reference constants."""
    seed: int = 0
    guess_amplitude: float = 0.3
    """Random guesses: static knots + U(-a, a), shrunk by halves until the arm stays in range. Starts
    that leave the ranges do not converge: Arm28 (b), five unshrunk a = 0.3 starts (violations 0.09 to
    0.3 rad), none reached a feasible iterate (four hit 500 iterations, one failed restoration)."""
    warm_from_spline: bool = True
    """(a): the best (b) is one more guess, so that (a) >= (b)."""
    warm_guesses: int | None = None
    """(a): the guesses of that (b) (None: ``n_guesses``), so that (a) can use fewer of its own."""
    max_iter: int = 500
    tol: float = 1e-6
    margin: float = 1e-6
    mu_init: float | None = None
    """IPOPT's initial barrier parameter; None: 1e-5 for (b), 1e-3 for (a) (see :meth:`ipopt_options`)."""

    def validate(self) -> None:
        if self.hessian not in HESSIANS:
            raise ValueError(f"unknown hessian {self.hessian!r}; choose from {', '.join(HESSIANS)}")
        if self.differences not in TRANSITION_EPS:
            raise ValueError(f"unknown differences {self.differences!r}; choose from {', '.join(TRANSITION_EPS)}")
        _check_sharpness(self.path_sharpness)
        if self.warm_guesses is not None and (isinstance(self.warm_guesses, bool)
                                              or int(self.warm_guesses) != self.warm_guesses or self.warm_guesses < 1):
            raise ValueError(f"warm_guesses must be None or a positive integer, got {self.warm_guesses!r}")
        for name in ("n_knots", "block", "n_guesses", "max_iter", "seed", "stall_iterations", "cmaes_guesses",
                     "cmaes_rollouts", "extra_guesses", "hold_steps", "polish_guesses", "screen_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value:
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if min(self.n_knots - 1, self.block, self.n_guesses, self.max_iter, self.stall_iterations, self.hold_steps,
               self.polish_guesses, self.screen_iterations) < 1:
            raise ValueError("need n_knots >= 2, block >= 1, n_guesses >= 1, max_iter >= 1, stall_iterations >= 1, "
                             "hold_steps >= 1, polish_guesses >= 1 and screen_iterations >= 1")
        if self.cmaes_guesses < 0 or self.cmaes_rollouts < 1 or self.extra_guesses < 0:
            raise ValueError("need cmaes_guesses >= 0, cmaes_rollouts >= 1 and extra_guesses >= 0")
        for name in ("guess_amplitude", "tol", "margin", "mu_init", "stall_tol", "confirm_tol", "hop_amplitude"):
            value = getattr(self, name)
            if name == "mu_init" and value is None:
                continue
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.tol <= 0 or self.mu_init == 0:
            raise ValueError("tol and mu_init must be positive")

    def warm_settings(self) -> "ReferenceSettings":
        """The settings of the (b) that warm-starts this (a)."""
        return replace(self, spline=True, n_guesses=self.warm_guesses or self.n_guesses, warm_guesses=None)

    def ipopt_options(self) -> dict:
        """IPOPT options; measured on Arm28 from the static guess (2-s toss, one run each, block 1, central
        transition differences):

        - monotone barrier (the adaptive rule wandered, mu fell to 1e-11 with tiny steps);
        - mu_init: (b) 1e-5: 7.183 m/s in 264 iterations (1e-3: 7.176 in 371; 1e-4 stopped at a
          barrier plateau); (a) 1e-3: 8.109 m/s (1e-5: stuck at 6.04); again with block 4 and forward
          differences ((b) static guess, a row per inner step): 1e-5: 7.372, 1e-4: 7.074,
          1e-3: 7.233; with the smooth path bounds 1e-6 and 1e-7 found no feasible iterate in 500;
        - mu stays at mu_init: the solves stall before the barrier problem is solved to
          ``barrier_tol_factor`` (10) x mu. barrier_tol_factor 1e3 lets mu fall: Arm28 (b) 7.419 m/s
          in 107 s against 7.406 in 79 s, but (a) then left the 8.10 optimum (best 8.080, 1 of 11
          guesses, 437 s), so it stays at IPOPT's default;
        - tight defects (the unstable arm amplifies them in the replay);
        - 'acceptable' once the objective has stalled (relative 1e-6) for 10 iterations with the
          defects below 1e-8 and the complementarity below 1e-4: the dual infeasibility stalls
          near 1e-3 to 1e-1 (difference noise times the large multipliers of the unstable
          dynamics; the kinks of the clipped spline and of the activation clamp), which keeps
          the barrier parameter near 1e-5 to 3e-5 and IPOPT's own test from passing.
        """
        mu_init = self.mu_init if self.mu_init is not None else (1e-5 if self.spline else 1e-3)
        options = {"tol": self.tol, "max_iter": int(self.max_iter), "mu_init": mu_init,
                   "constr_viol_tol": 1e-8, "acceptable_constr_viol_tol": 1e-8, "acceptable_tol": 1e10,
                   "acceptable_compl_inf_tol": 1e-4, "acceptable_obj_change_tol": 1e-6, "acceptable_iter": 10}
        if self.hessian == "limited-memory":
            options["hessian_approximation"] = "limited-memory"
        return options


@dataclass
class Guess:
    """An initial guess: excitations (n_controls x n_muscles) and, for the spline, its knots; or
    the seed of a CMA-ES search that makes them (:func:`cmaes_guess`, run by the solving worker)."""

    name: str
    excitations: np.ndarray | None = None
    params: np.ndarray | None = None
    cmaes_seed: int | None = None
    independent: bool = True
    """False for a hop from another solve: it can refine that solve's optimum but not confirm it."""
    origin: str | None = None
    """A hop's independent ancestor (the guess whose solve it, or the hop it hops from, refined)."""


def initial_guesses(task: CompiledTask, settings: ReferenceSettings, engine: RolloutEngine) -> list[Guess]:
    """Static excitations, CMA-ES searches, then random spline perturbations kept within the
    joint ranges (amplitude 0.3 shrinks to 0.009 on Arm28: near-static starts). The searches start
    elsewhere: Arm28 (b) (block 4), both seeds end within 0.01% of the static guess's 7.406 m/s;
    Arm26 (a) (block 1), of eleven guesses only CMA-ES seed 5 and the warm start from (b) left the
    1.07 m/s optimum (5.10 m/s)."""
    spline = SplineParameterization(task, settings.n_knots)
    static = spline.static_params()
    guesses = [Guess("static", spline.excitations(static)[0], static)]
    n_cmaes = min(settings.cmaes_guesses, settings.n_guesses - 1)
    guesses += [Guess(f"cmaes-{settings.seed + i}", cmaes_seed=settings.seed + i) for i in range(n_cmaes)]
    rng = np.random.default_rng(settings.seed)
    for i in range(1, settings.n_guesses - n_cmaes):
        delta = rng.uniform(-settings.guess_amplitude, settings.guess_amplitude, static.size)
        guesses.append(_perturbed(f"random-{i}", spline, engine, delta, static, independent=True))
    return guesses


def _perturbed(name: str, spline: SplineParameterization, engine: RolloutEngine, delta: np.ndarray,
               params: np.ndarray, independent: bool, origin: str | None = None) -> Guess:
    """Knots ``params`` + s delta with s = 1, 1/2, ... 1/32, the first whose toss is feasible (else the smallest)."""
    shrink = 0.5 ** np.arange(6)
    knots = np.clip(params + shrink[:, None] * delta, *spline.bounds)
    candidates = spline.excitations(knots)
    feasible = engine.simulate(candidates).metrics.feasible
    k = int(np.argmax(feasible)) if feasible.any() else shrink.size - 1
    return Guess(f"{name} (x{shrink[k]:g})", candidates[k], knots[k], independent=independent, origin=origin)


def cmaes_guess(task: CompiledTask, settings: ReferenceSettings, seed: int, nthread: int | None = None) -> tuple[Guess, dict]:
    """The best toss of a ``cmaes_rollouts`` CMA-ES search over the spline knots (the shooting
    methods' own, ``optim.population``): the best feasible one, else the search's final mean."""
    from optim.population import CMAES, CMAESOptions, run_population
    from optim.problem import ProblemOptions, ShootingProblem

    problem = ShootingProblem(task, ProblemOptions(n_knots=settings.n_knots), RolloutEngine(task, nthread=nthread))
    try:
        optimizer = CMAES(problem.spline.static_params(), problem.lb, problem.ub, seed, CMAESOptions())
        run = run_population(optimizer, problem, settings.cmaes_rollouts, progress=False)
        best = problem.best_feasible
        params = np.asarray(best[1] if best is not None else optimizer.final_point(), float)
        guess = Guess(f"cmaes-{seed}", problem.spline.excitations(params)[0], params)
    finally:
        problem.engine.close()
    return guess, {"search_rollouts": problem.n_rollouts, "search_wall_s": run.wall_s}


def _node_states(problem: MultipleShooting, excitations: np.ndarray) -> np.ndarray:
    """(NT, nx) states at the shooting nodes of the guess's simulation, on every variant."""
    _, state, _ = problem.engine.raw(excitations[None], variants=True)
    rows = np.arange(1, problem.N + 1) * problem.seg.n_steps - 1
    return state[:, rows][:, :, problem.seg.state_index].reshape(problem.NT, -1)


WARM_START = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9, "warm_start_bound_frac": 1e-9,
              "warm_start_slack_bound_push": 1e-9, "warm_start_slack_bound_frac": 1e-9,
              "warm_start_mult_bound_push": 1e-9}
"""IPOPT options of a solve continued from an earlier one's point, multipliers and barrier parameter
(``mu_init``: restarted at its initial 1e-3 instead, Arm28 (a) polishes took twice the iterations or
failed to find a feasible iterate in 257). Evidence: ``docs/decisions.md``, reference constants."""


def _shooting_problem(task: CompiledTask, settings: ReferenceSettings, nthread: int | None) -> MultipleShooting:
    spline = SplineParameterization(task, settings.n_knots) if settings.spline else None
    return MultipleShooting(task, settings.block, spline, settings.hessian, settings.margin, nthread=nthread,
                            differences=settings.differences, stall_iterations=settings.stall_iterations,
                            stall_tol=settings.stall_tol, path_sharpness=settings.path_sharpness,
                            hold_steps=settings.hold_steps)


def _steps(problem: MultipleShooting, task: CompiledTask) -> int:
    return problem.seg.steps_run + problem.n_replays * task.n_controls * task.n_substeps


def screen_guess(task: CompiledTask, settings: ReferenceSettings, guess: Guess, nthread: int | None = None) -> dict:
    """The first ``screen_iterations`` of a solve from ``guess`` (fewer if IPOPT or the stall rule ends it
    sooner). Its multiple-shooting objective there ranks the
    guesses (:func:`compute_reference`, ``SCREEN_RANK_VIOLATION``); :func:`polish_guess` goes on from
    its point, multipliers and curvature. (The open-loop replay of such a point says
    little: Arm28 (b), static guess, 7.404 m/s at a violation of 1.4e-5 replayed to 5.41.)"""
    search = {"search_rollouts": 0, "search_wall_s": 0.0}
    independent, origin = guess.independent, guess.origin or guess.name
    if guess.cmaes_seed is not None:
        guess, search = cmaes_guess(task, settings, guess.cmaes_seed, nthread)
    problem = _shooting_problem(task, settings, nthread)
    try:
        lb, ub, cl, cu = problem.bounds()
        spline = problem.spline
        params = guess.params if spline is not None else None
        if spline is not None and params is None:
            params = spline.fit(guess.excitations)
        excitations = spline.excitations(params)[0] if spline is not None else guess.excitations
        S = _node_states(problem, excitations)
        problem.n_replays += 1
        z0 = np.clip(problem.pack(S, excitations, params), lb, ub)
        # The guess itself is a candidate: a solve may wander off a good start (on Arm26 (a) the
        # solve from the 3.13-m/s spline optimum ended at 0.64 m/s after 500 iterations).
        initial = problem.replay(z0, -problem.objective(z0) / problem.objective_scale) | {"iteration": 0}
        problem.screen_limit = settings.screen_iterations
        result = solve_ipopt(problem, z0, lb, ub, cl, cu, settings.ipopt_options())
        screen_mps, screen_violation = -result.objective / problem.objective_scale, problem.violation(result.x)
        snapshot = problem.snapshot()
        steps = _steps(problem, task)
    finally:
        problem.close()
    start = initial["record"]
    known = [screen_mps if screen_violation <= SCREEN_RANK_VIOLATION else -np.inf,
             start["objective_mps"] if start["feasible"] and start["objective_mps"] is not None else -np.inf]
    return {"guess": guess.name, "independent": independent, "origin": origin, "initial": initial,
            "ipopt": result, "snapshot": snapshot, "search": search, "steps": steps + search["search_rollouts"]
            * task.n_controls * task.n_substeps, "guess_mps": start["objective_mps"], "guess_feasible": start["feasible"],
            "screen_mps": screen_mps, "screen_violation": screen_violation, "screen_iterations": result.n_iter,
            "screen_rank": max(known)}


def polish_guess(task: CompiledTask, settings: ReferenceSettings, screened: dict, nthread: int | None = None) -> dict:
    """The rest of a solve screened by :func:`screen_guess`: on from its point, warm-started, until its
    replays stall, IPOPT's own tests pass or ``max_iter``; after a failure of IPOPT's (a restoration
    that failed, a search direction too small) it goes on again from there. Returns the excitations
    of the best candidate (the guess, the best replayed iterate, the last iterate) and the numbers."""
    problem = _shooting_problem(task, settings, nthread)
    result = screened["ipopt"]
    try:
        problem.restore(screened["snapshot"])
        lb, ub, cl, cu = problem.bounds()
        while not (problem.stalled or result.success or result.n_iter >= settings.max_iter):
            problem.iteration_offset = result.n_iter
            options = settings.ipopt_options() | WARM_START | {"max_iter": settings.max_iter - result.n_iter}
            if np.isfinite(result.mu):  # where the barrier had got to (Arm28 (a): from 1e-3 to 3e-5)
                options["mu_init"] = result.mu
            more = solve_ipopt(problem, result.x, lb, ub, cl, cu, options, multipliers=result)
            result = replace(more, n_iter=result.n_iter + more.n_iter, wall_s=result.wall_s + more.wall_s,
                             calls={k: result.calls.get(k, 0) + more.calls.get(k, 0) for k in more.calls})
            if more.n_iter == 0:
                break
        final_violation = problem.violation(result.x)
        final_mps = -result.objective / problem.objective_scale
        initial = screened["initial"]
        candidates = [initial] if problem.best is None else [initial, problem.best]
        if final_violation <= ITERATE_TOL:
            candidates.append(problem.replay(result.x, final_mps) | {"iteration": result.n_iter})
        chosen = max(candidates, key=_rank)  # judged by their replays, like the guesses
        max_defect = float(np.max(np.abs(problem.constraints(chosen["z"])[: problem.n_def])))
        steps = screened["steps"] + _steps(problem, task)
    finally:
        problem.close()
    unclipped, C = chosen["unclipped"], chosen["C"]
    return _run_fields(screened, result) | {
        "polished": True, "excitations": chosen["excitations"], "params": None if problem.spline is None else C,
        "method_objective_mps": chosen["method_objective_mps"], "best_iteration": chosen["iteration"],
        "stalled": problem.stalled,
        "final_iterate_mps": final_mps, "final_iterate_violation": final_violation, "record": chosen["record"],
        "max_defect": max_defect, "unclipped_range": [float(unclipped.min()), float(unclipped.max())],
        "clipped_fraction": float(np.mean((unclipped < 0.0) | (unclipped > 1.0))), "steps": steps,
    }


def _run_fields(screened: dict, result) -> dict:
    """The fields every run record has: the guess and its screen, and the IPOPT numbers of ``result``
    (the screen's own, or the polish that went on from it), CMA-ES search included."""
    keys = ("guess", "independent", "origin", "guess_mps", "guess_feasible", "screen_mps", "screen_violation",
            "screen_iterations", "screen_rank")
    search = screened["search"]
    return {k: screened[k] for k in keys} | {
        "iterations": result.n_iter, "ipopt_status": result.status, "ipopt_status_name": result.status_name,
        "success": result.success, "wall_s": result.wall_s + search["search_wall_s"], "ipopt_wall_s": result.wall_s,
        **search, "calls": result.calls,
    }


def unpolished(screened: dict) -> dict:
    """The record of a screened guess that was not polished: its screen's numbers, no trajectory."""
    return _run_fields(screened, screened["ipopt"]) | {
        "polished": False, "excitations": None, "params": None, "method_objective_mps": None, "best_iteration": None,
        "stalled": False, "final_iterate_mps": screened["screen_mps"],
        "final_iterate_violation": screened["screen_violation"], "record": None, "max_defect": None,
        "steps": screened["steps"],
    }


def solve_guess(task: CompiledTask, settings: ReferenceSettings, guess: Guess, nthread: int | None = None) -> dict:
    """One whole multiple-shooting solve from ``guess``: its screen, then its polish."""
    return polish_guess(task, settings, screen_guess(task, settings, guess, nthread), nthread)


def _worker(stage, task_dict: dict, settings: ReferenceSettings, item) -> dict:
    """Process-pool entry: ``stage`` (:func:`screen_guess`, :func:`polish_guess` or :func:`solve_guess`)
    on one core, the task rebuilt from its dict."""
    return stage(TossTask.from_dict(task_dict).compile(), settings, item, nthread=1)


# ---- references --------------------------------------------------------------------------------
@dataclass
class Reference:
    """A reference: the record, its replay through the engine, the excitations, where it lives."""

    result: RunResult
    rollouts: Rollouts
    excitations: np.ndarray
    task: CompiledTask
    """The compiled task the rollouts were simulated on."""
    path: Path | None = None
    from_cache: bool = False
    runs: list[dict] | None = None
    """The solves of a freshly computed reference, excitations included (None from the cache)."""

    @property
    def params(self) -> np.ndarray | None:
        return None if self.result.params is None else np.asarray(self.result.params)


def model_digest(model: mujoco.MjModel) -> str:
    """sha256 of the compiled model (MJB bytes): a change to the model generator changes the key."""
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def cache_key(task: TossTask, settings: ReferenceSettings, compiled: CompiledTask | None = None) -> str:
    """``<model>-<free|spline>-<12 hex of sha256(task dict, compiled model, start state, settings,
    VERSION)>``; ``compiled``: the caller's compilation of ``task``, if it has one. The start state
    is in the key because the open-loop toss is unstable: a start moved at the 1e-8 level (another
    static-pose solve) no longer replays a reference's objective."""
    compiled = task.compile() if compiled is None else compiled
    start = hashlib.sha256(np.ascontiguousarray(compiled.initial_state).tobytes()).hexdigest()
    blob = json.dumps({"task": task.to_dict(), "model_digest": model_digest(compiled.model), "start_digest": start,
                       "settings": asdict(settings), "version": VERSION}, sort_keys=True, default=str)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return f"{task.model}-{'spline' if settings.spline else 'free'}-{digest}"


def _check_inputs(task, settings) -> ReferenceSettings:
    if not isinstance(task, TossTask):
        raise ValueError(f"task must be an envs.task.TossTask, got {type(task).__name__}")
    settings = ReferenceSettings() if settings is None else settings
    if not isinstance(settings, ReferenceSettings):
        raise ValueError(f"settings must be a ReferenceSettings, got {type(settings).__name__}")
    settings.validate()
    return settings


def _spread(objectives: list[float | None]) -> dict:
    values = np.array([np.nan if v is None else v for v in objectives], float)
    ok = values[np.isfinite(values)]
    if not ok.size:
        return {"n": int(values.size), "n_feasible": 0}
    return {"n": int(values.size), "n_feasible": int(ok.size), "best_mps": float(ok.max()),
            "worst_mps": float(ok.min()), "median_mps": float(np.median(ok)), "std_mps": float(ok.std()),
            "range_mps": float(ok.max() - ok.min())}


def compute_reference(task: TossTask, settings: ReferenceSettings | None = None, workers: int | None = None,
                      cache_dir: Path | str | None = None, compiled: CompiledTask | None = None,
                      start_from: Guess | None = None) -> Reference:
    """Screen every guess, polish the best, keep the best feasible replay (no caching of this result).

    ``workers``: parallel solves (one core each; default min(cores, guesses)); results do not depend
    on it. ``cache_dir``: where (a) looks up (b) for its warm start (None: (b) is computed).
    ``compiled``: the caller's compilation of ``task``, if it has one. ``start_from``: one more
    guess (the best (b) solve, when (b)'s ``fit_free_round`` solves (a) from it).
    """
    settings = _check_inputs(task, settings)
    if workers is not None:
        check_count("workers", workers)
    start = time.perf_counter()
    compiled = task.compile() if compiled is None else compiled
    if compiled.n_controls % settings.block:
        raise ValueError(f"block {settings.block} does not divide the {compiled.n_controls} control intervals")
    with RolloutEngine(compiled) as engine:
        guesses = initial_guesses(compiled, settings, engine)
    if start_from is not None:
        guesses.append(start_from)
    warm = None
    if not settings.spline and settings.warm_from_spline:
        spline_settings = settings.warm_settings()
        warm_start = time.perf_counter()
        warm = (reference(task, spline_settings, cache_dir, compiled=compiled) if cache_dir is not None
                else compute_reference(task, spline_settings, workers, compiled=compiled))
        start += time.perf_counter() - warm_start  # (a)'s own time excludes (b)'s
        guesses.append(Guess("best spline reference (b)", warm.excitations))
    workers = min(os.cpu_count() or 1, len(guesses)) if workers is None else int(workers)
    with ExitStack() as stack:
        if workers == 1:
            def run(stage, items: list) -> list[dict]:
                return [stage(compiled, settings, item) for item in items]
        else:
            # fork: the children build their own MuJoCo objects and never touch the parent's idle
            # thread pools; spawn would re-run an unguarded calling script in every child.
            methods = multiprocessing.get_all_start_methods()
            context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            if settings.cmaes_guesses or settings.extra_guesses:
                import cma  # noqa: F401  (its imports take 1.3 s: once here, not in every forked worker)
            pool = stack.enter_context(ProcessPoolExecutor(max_workers=workers, mp_context=context))

            def run(stage, items: list) -> list[dict]:
                n = len(items)
                return list(pool.map(_worker, [stage] * n, [task.to_dict()] * n, [settings] * n, items))
        # Screen every guess, polish the best, more of them while the best is unconfirmed.
        screens = run(screen_guess, guesses)
        order = sorted(range(len(screens)), key=lambda i: screens[i]["screen_rank"], reverse=True)
        n_polish = min(settings.polish_guesses, len(screens))
        polished = dict(zip(order[:n_polish], run(polish_guess, [screens[i] for i in order[:n_polish]])))
        pending = order[n_polish:]
        while _confirmations(list(polished.values()), settings.confirm_tol) < 2 and pending:
            batch, pending = pending[:workers], pending[workers:]
            polished.update(zip(batch, run(polish_guess, [screens[i] for i in batch])))
        runs = [polished[i] if i in polished else unpolished(screens[i]) for i in range(len(screens))]
        seed, limit = settings.seed + min(settings.cmaes_guesses, settings.n_guesses - 1), len(guesses) + settings.extra_guesses
        hop_rng, spline, hops = np.random.default_rng([settings.seed, 1]), SplineParameterization(compiled, settings.n_knots), 0
        engine = stack.enter_context(RolloutEngine(compiled))
        while _confirmations(runs, settings.confirm_tol) < 2 and len(runs) < limit:
            batch, best = [], _best(runs)
            for _ in range(min(workers, limit - len(runs))):
                if settings.spline and (len(runs) + len(batch) - len(guesses)) % 2 == 0 and _rank(best)[0]:
                    hops += 1
                    delta = hop_rng.uniform(-settings.hop_amplitude, settings.hop_amplitude, spline.n_params)
                    batch.append(_perturbed(f"hop-{hops} of {best['origin']}", spline, engine, delta,
                                            best["params"], independent=False, origin=best["origin"]))
                else:
                    batch.append(Guess(f"cmaes-{seed}", cmaes_seed=seed))
                    seed += 1
            runs += run(solve_guess, batch)
        n_rounds = len(runs) - len(guesses)
        fit_free = None
        if settings.spline and settings.fit_free_round and _confirmations(runs, settings.confirm_tol) < 2:
            free_start = time.perf_counter()
            warm_name = "best spline solve (b)"
            free = compute_reference(task, replace(settings, spline=False, warm_from_spline=False), workers,
                                     compiled=compiled, start_from=Guess(warm_name, _best(runs)["excitations"]))
            top = free.result.objective_mps
            near = sorted((r for r in free.runs
                           if _rank(r)[0] and r["record"]["objective_mps"] >= top - FIT_FREE_TOL * abs(top)),
                          key=_rank, reverse=True)[:FIT_FREE_STARTS]
            # A fit inherits its (a) solve's start: independent if that was (the same origin cannot confirm twice).
            fits = [Guess(f"spline fit of (a) from {r['guess']}", r["excitations"],
                          independent=r["independent"] and r["origin"] != warm_name, origin=r["origin"]) for r in near]
            fit_runs = run(solve_guess, fits)
            runs += fit_runs
            fit_free = {"free_objective_mps": top, "free_wall_s": time.perf_counter() - free_start,
                        "fits": [{"from": r["guess"], "free_mps": r["record"]["objective_mps"],
                                  "objective_mps": fit["record"]["objective_mps"], "feasible": _rank(fit)[0],
                                  "independent": fit["independent"]} for r, fit in zip(near, fit_runs)]}
    wall = time.perf_counter() - start

    best = _best(runs)
    confirmations = _confirmations(runs, settings.confirm_tol)
    with RolloutEngine(compiled) as engine:
        rollouts = engine.simulate(best["excitations"][None])
    steps_per_rollout = compiled.n_controls * compiled.n_substeps
    extra = {
        "reference": "b: spline knots" if settings.spline else "a: free excitations",
        "transcription": f"multiple shooting: {compiled.n_controls // settings.block} segments of "
                         f"{settings.block} control interval(s) of MuJoCo steps; joint ranges inside a segment: "
                         + ("every step" if settings.path_sharpness is None
                            else f"smooth max and min (rho {settings.path_sharpness:g})"),
        "settings": asdict(settings), "version": VERSION,
        "cost": -best["method_objective_mps"],
        "iterations": best["iterations"], "ipopt_status": best["ipopt_status"],
        "ipopt_status_name": best["ipopt_status_name"], "best_guess": best["guess"],
        "best_iteration": best["best_iteration"], "stalled": best["stalled"],
        "replay": replay_summary(best["method_objective_mps"], rollouts.metrics.record(0)),
        "max_defect": best["max_defect"],
        "spread": _spread([r["record"]["objective_mps"] if _rank(r)[0] else None for r in runs]),
        "screen_spread": _spread([r["screen_mps"] if r["screen_violation"] <= SCREEN_RANK_VIOLATION else None
                                  for r in runs]),
        "polished": sum(r["polished"] for r in runs),
        "confirmations": confirmations, "confirmed": confirmations >= 2, "extra_guesses_run": n_rounds,
        "fit_free_round": fit_free,
        "guesses": [{k: r[k] for k in ("guess", "independent", "origin", "guess_mps", "guess_feasible", "search_rollouts",
                                       "screen_mps", "screen_violation", "screen_iterations", "polished",
                                       "method_objective_mps", "iterations", "ipopt_status_name", "wall_s",
                                       "search_wall_s", "max_defect", "best_iteration", "stalled",
                                       "final_iterate_mps", "final_iterate_violation")}
                    | {key: None if r["record"] is None else r["record"][key] for key in ("objective_mps", "violation")}
                    | {"feasible": r["record"] is not None and bool(r["record"]["feasible"]),
                       "screen_rank": float(r["screen_rank"]) if np.isfinite(r["screen_rank"]) else None} for r in runs],
        "workers": workers, "peak_control": float(np.max(best["excitations"])),
    }
    if settings.spline:
        lo, hi = best["unclipped_range"]
        extra["spline_clip"] = {"unclipped_min": lo, "unclipped_max": hi, "active": bool(lo < 0.0 or hi > 1.0),
                                "clipped_fraction": best["clipped_fraction"]}
    if warm is not None:
        extra["warm_start"] = {"objective_mps": warm.result.objective_mps, "path": str(warm.path) if warm.path else None,
                               "wall_s": warm.result.wall_s, "from_cache": warm.from_cache}
    result = RunResult.from_rollout(
        "multiple-shooting/" + ("spline" if settings.spline else "free"), compiled, rollouts,
        seed=settings.seed, n_rollouts=int(round(sum(r["steps"] for r in runs) / steps_per_rollout)),
        wall_s=wall, status=best["ipopt_status_name"],
        params=None if best["params"] is None else best["params"].tolist(), extra=extra)
    return Reference(result, rollouts, best["excitations"], compiled, runs=runs)


def _best(runs: list[dict]) -> dict:
    return max((r for r in runs if r["polished"]), key=_rank)


def _rank(run: dict) -> tuple[bool, float]:
    """Feasible replays that reproduce their method's objective first, then the replayed objective."""
    rec = run["record"]
    if rec is None:  # screened, not polished
        return False, -np.inf
    ok = rec["feasible"] and _replay_error(run) <= REPLAY_TOL
    return ok, -np.inf if rec["objective_mps"] is None else rec["objective_mps"]


def _confirmations(runs: list[dict], tol: float) -> int:
    """How many independent starts (guesses, not hops; distinct origins) have a solve that reached the
    best feasible replay, to ``tol`` relative: two mean that the best is not one start's accident."""
    ok = [(r["record"]["objective_mps"], r["independent"], r["origin"]) for r in runs if _rank(r)[0]]
    if not ok:
        return 0
    best = max(v for v, _, _ in ok)
    return len({origin for v, independent, origin in ok if independent and v >= best - tol * max(abs(best), 1e-12)})


def _replay_error(run: dict) -> float:
    return replay_summary(run["method_objective_mps"], run["record"])["relative_error"]


def reference(task: TossTask | None = None, settings: ReferenceSettings | None = None,
              cache_dir: Path | str | None = DEFAULT_CACHE, recompute: bool = False,
              workers: int | None = None, compiled: CompiledTask | None = None) -> Reference:
    """The cached reference of ``task`` (default: Arm28's toss) with ``settings`` (default: (a)).

    Looks in ``cache_dir/<cache_key>``; computes and stores it if missing, damaged (its files do not
    match their digests), stale (its replay no longer gives the stored objective, e.g. after a model
    change) or ``recompute``.
    ``cache_dir=None`` computes without caching. ``compiled``: the caller's compilation of ``task``.
    """
    task = TossTask() if task is None else task
    settings = _check_inputs(task, settings)
    compiled = task.compile() if compiled is None else compiled  # once: key, replay, solve and store share it
    if cache_dir is None:
        return compute_reference(task, settings, workers, compiled=compiled)
    folder = Path(cache_dir) / cache_key(task, settings, compiled)
    if not recompute:
        cached = load_reference(folder, task, compiled)
        if cached is not None:
            return cached
    ref = compute_reference(task, settings, workers, cache_dir, compiled=compiled)
    ref.path = _store(folder, ref)
    return ref


DIGESTS = "digests.json"
"""A cache entry's file -> SHA-256 of its content, for every other file of the entry."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _entry_fault(folder: Path) -> str | None:
    """What is wrong with the cache entry in ``folder`` (its files against their digests), or None."""
    try:
        digests = read_json(folder / DIGESTS)
    except FileNotFoundError:
        return f"has no {DIGESTS}"
    except ValueError as err:
        return str(err)
    for name in ("result.json", "excitations.npy"):
        if name not in digests:
            return f"{DIGESTS} lists no {name}"
    for name, digest in digests.items():
        if not (folder / name).is_file():
            return f"is missing {name}"
        if _sha256(folder / name) != digest:
            return f"{name} does not match its digest (changed or truncated)"
    return None


def load_reference(folder: Path | str, task: TossTask, compiled: CompiledTask | None = None) -> Reference | None:
    """The reference stored in ``folder``, replayed; None if absent, if its files do not match their
    digests or if the replay disagrees (the last two say so in one line on stderr).
    ``compiled``: the caller's compilation of ``task``, if it has one."""
    folder = Path(folder)
    if not folder.exists():
        return None
    fault = _entry_fault(folder)
    if fault is not None:
        print(f"predkin: reference cache entry {folder} {fault}; recomputing it", file=sys.stderr)
        return None
    record = read_json(folder / "result.json")
    excitations = np.load(folder / "excitations.npy")
    compiled = task.compile() if compiled is None else compiled
    engine = RolloutEngine(compiled)
    try:
        rollouts = engine.simulate(excitations[None])
    finally:
        engine.close()
    if not replays_to(record.get("objective_mps"), rollouts.metrics.record(0)["objective_mps"]):
        print(f"predkin: reference cache entry {folder} no longer replays to its objective "
              f"{record.get('objective_mps')} m/s (the model changed); recomputing it", file=sys.stderr)
        return None
    return Reference(RunResult.from_dict(record), rollouts, excitations, compiled, folder, from_cache=True)


def write_reference_run(folder: Path | str, ref: Reference) -> dict[str, Path]:
    """A run folder of the reference: config.json (task, settings), result.json, trajectory, plots;
    ``predkin evaluate`` and ``predkin render`` take it like any run folder."""
    write_config(folder, ref.result.method, ref.task, ref.result.extra["settings"])
    return write_run(folder, ref.result, ref.task, ref.rollouts)


def _store(folder: Path, ref: Reference) -> Path:
    """Write the entry into a temporary sibling with its digests, then rename it into place; an
    existing entry is renamed aside first and removed, so ``folder`` holds one whole entry or none,
    and of concurrent writers the last complete write wins."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would hide the cache from the user's group
    ref.result.extra["task"] = ref.task.task.to_dict()
    np.save(tmp / "excitations.npy", ref.excitations)
    write_reference_run(tmp, ref)
    digests = {p.name: _sha256(p) for p in sorted(tmp.iterdir()) if p.is_file()}
    (tmp / DIGESTS).write_text(json.dumps(digests, indent=2) + "\n")
    try:
        os.replace(tmp, folder)
        return folder
    except OSError:  # the entry exists
        pass
    aside = folder.with_name(f".{folder.name}-replaced-{uuid.uuid4().hex[:8]}")
    try:
        os.replace(folder, aside)
    except FileNotFoundError:  # another writer moved it aside first
        pass
    try:
        os.replace(tmp, folder)
    except OSError:  # another writer's whole entry went in between: it is as good as this one
        shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(aside, ignore_errors=True)
    return folder


def reference_doubt(reference_mps: float | None, reference_feasible: bool, rivals: dict[str, float]) -> str | None:
    """Why reference (b) cannot be the yardstick of fractions, or None: it is infeasible, or a
    feasible toss of the same spline space (``rivals``: name -> m/s) beats it by more than BEATEN_TOL."""
    if not reference_feasible or reference_mps is None:
        return "reference (b) is infeasible; no fractions"
    name, best = max(rivals.items(), key=lambda item: item[1], default=(None, -np.inf))
    if name is not None and best > reference_mps + BEATEN_TOL * max(1.0, abs(reference_mps)):
        return (f"reference (b) ({reference_mps:.3f} m/s) is below {name}'s {best:.3f} m/s in the same spline "
                f"space: its solve did not find the optimum; no fractions")
    return None


# ---- benchmark -------------------------------------------------------------------------------
def bench_reference(model: str = "arm28", settings: ReferenceSettings | None = None,
                    workers: int | None = None) -> dict:
    """Wall times (s) of references (a) and (b) computed from scratch (no cache): (b), then (a)
    with that (b) as its warm start (its time excludes (b)'s, see ``RunResult.wall_s``); and this
    machine's speed (:func:`machine_speed`), measured first, in the same run."""
    settings = ReferenceSettings() if settings is None else settings
    task = TossTask(model=model)
    compiled = task.compile()
    speed = machine_speed(compiled)
    spline = compute_reference(task, replace(settings, spline=True), workers, compiled=compiled)
    with tempfile.TemporaryDirectory() as cache:
        folder = Path(cache) / cache_key(task, replace(settings, spline=True), compiled)
        _store(folder, spline)
        free = compute_reference(task, replace(settings, spline=False), workers, cache, compiled=compiled)

    def summary(ref: Reference) -> dict:
        e = ref.result.extra
        return {"wall_s": ref.result.wall_s, "objective_mps": ref.result.objective_mps,
                "feasible": ref.result.feasible, "replay_relative_error": e["replay"]["relative_error"],
                "iterations_best": e["iterations"], "guesses": len(e["guesses"]), "confirmed": e["confirmed"],
                "per_guess_wall_s": [g["wall_s"] for g in e["guesses"]],
                "per_guess_search_wall_s": [g["search_wall_s"] for g in e["guesses"]],
                "per_guess_iterations": [g["iterations"] for g in e["guesses"]],
                # per IPOPT iteration, CMA-ES searches excluded, with the other solves running beside it
                "seconds_per_iteration": float(sum(g["wall_s"] - g["search_wall_s"] for g in e["guesses"])
                                               / max(1, sum(g["iterations"] for g in e["guesses"]))),
                "spread": e["spread"]}

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"model": model, "cores": os.cpu_count(), "load_average": load, "workers": workers,
            "machine_speed": speed, "spline_b": summary(spline), "free_a": summary(free), "goal_spline_b_s": 30.0,
            "spline_b_meets_goal": spline.result.wall_s <= 30.0}


def machine_speed(compiled: CompiledTask, calls: int = 2000, rollouts: int = 10) -> dict:
    """This machine's speed on the task, one core, best of three: one transition derivative as the
    solves take it (``mjd_transitionFD``, forward differences, state columns) and one whole toss
    rollout at the static excitations. The solves' time scales with them, so they set a reference
    time measured elsewhere against this one."""
    m, d = compiled.model, mujoco.MjData(compiled.model)
    mujoco.mj_setState(m, d, compiled.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.ctrl[: compiled.n_muscles] = compiled.initial_activation
    A = np.empty((2 * m.nv + m.na, 2 * m.nv + m.na))
    excitations = np.tile(compiled.initial_activation, (rollouts, compiled.n_controls, 1))
    derivative, rollout = [], []
    with RolloutEngine(compiled, nthread=1) as engine:
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(calls):
                mujoco.mjd_transitionFD(m, d, TRANSITION_EPS["forward"], False, A, None, None, None)
            derivative.append((time.perf_counter() - start) / calls)
            start = time.perf_counter()
            engine.simulate(excitations)
            rollout.append((time.perf_counter() - start) / rollouts)
    return {"transition_derivative_us": 1e6 * min(derivative), "toss_rollout_ms": 1e3 * min(rollout)}
