"""OpenSim's own muscle paths over one coordinate, tabulated, for paths MuJoCo cannot wrap.

MuJoCo wraps tendons over spheres and cylinders only; the report's deltoids wrap over ellipsoids.
A muscle that crosses one joint has a path of that joint's coordinate alone, so OpenSim's path
can be carried into MuJoCo exactly as a table on a uniform grid of ``q``: its length (with the
slope of a central difference of OpenSim's length, ``SLOPE_STEP``) and OpenSim's moment arm
(``computeMomentArm``, with Catmull-Rom slopes), read by the native muscle (``envs.thelen``) as
cubic Hermite interpolations, C1 in ``q``, linear beyond the table's ends. OpenSim applies the
tension, and takes the lengthening speed, through its moment arm, which near a wrap's release
is not the derivative of its path length (up to 12 mm apart for DeltPost near 160 deg): the
table keeps both, as OpenSim has them. The muscle's actuator acts on the joint (torque ``F_T r``,
speed ``-r qdot``); its spatial tendon stays in the model for display only.

Tables ship with the project (``envs/data/<model>_paths.json``) and are regenerated from the
definition by :func:`tabulate` (OpenSim 4.6; ``predkin tabulate-paths``). Each records the
coordinate range over which OpenSim's path is valid: outside it a wrap releases and the path
length jumps (DeltAnt below -70.93 deg of shoulder elevation, DeltPost above 160.97 deg).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

DATA = Path(__file__).parent / "data"
TABULATED = {"arm28": (("DeltAnt", "r_shoulder_elev"), ("DeltPost", "r_shoulder_elev"))}
"""Per model, the (muscle, coordinate) paths that are tabulated."""
STEP_DEG = 0.2
"""Grid spacing of the tables (interpolation error: docs/decisions.md#path-tables)."""
SLOPE_STEP = 1e-4
"""rad: the central difference of OpenSim's path length for the table's slopes (OpenSim's iterative
ellipsoid wrap leaves noise in the length that a smaller step would amplify)."""
SCAN_BEYOND_DEG = 10.0
"""How far beyond the coordinate's range a table reaches (or to where the path jumps)."""


@dataclass(frozen=True)
class PathTable:
    """A muscle's path length over one coordinate (m, on ``start + k step`` rad)."""

    muscle: str
    coordinate: str
    start: float
    step: float
    length: tuple[float, ...]
    slope: tuple[float, ...]
    """dl/dq, m/rad (central differences of OpenSim's path length)."""
    moment_arm: tuple[float, ...]
    """OpenSim's ``computeMomentArm``, m."""
    valid: tuple[float, float]
    """The coordinate range (rad) in which OpenSim's path is continuous."""
    source: str

    def data(self) -> np.ndarray:
        """The native muscle's layout: start, step, n, then n each of lengths, their slopes, moment
        arms and their (Catmull-Rom) slopes."""
        r = np.asarray(self.moment_arm)
        dr = np.gradient(r, self.step)
        return np.concatenate([[self.start, self.step, len(self.length)], self.length, self.slope, r, dr])

    def evaluate(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(length m, minus the moment arm m/rad) at coordinate values ``q``, as the native muscle
        computes them."""
        from envs.thelen import table_path

        return table_path(self.data(), q)


@lru_cache(maxsize=None)
def tables(model: str) -> dict[str, PathTable]:
    """The shipped tables of ``model`` by muscle name (empty for a model without any)."""
    path = DATA / f"{model}_paths.json"
    if model not in TABULATED:
        return {}
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the {model} path tables ship with predkin "
                                "(regenerate them with predkin tabulate-paths)")
    raw = json.loads(path.read_text())
    return {row["muscle"]: PathTable(row["muscle"], row["coordinate"], row["start"], row["step"],
                                     tuple(row["length"]), tuple(row["slope"]), tuple(row["moment_arm"]),
                                     tuple(row["valid"]), raw["source"])
            for row in raw["tables"]}


def _path_jump(model, state, muscle, coordinate, lo: float, hi: float) -> float:
    """Bisection for the coordinate value at which the path length jumps between lo and hi."""
    def length(q):
        coordinate.setValue(state, float(q), False)
        model.realizePosition(state)
        return muscle.getLength(state)

    low_length = length(lo)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if abs(length(mid) - low_length) < 1e-3:
            lo, low_length = mid, length(mid)
        else:
            hi = mid
    return 0.5 * (lo + hi)


def tabulate(model_name: str, step_deg: float = STEP_DEG) -> dict:
    """The tables of ``model_name`` computed by OpenSim from the project's definition (a JSON-ready
    dict). Each path's valid range is found by scanning the coordinate's range, widened by
    ``SCAN_BEYOND_DEG`` on each side, for a jump of the path length (>= 1 mm between neighbouring 0.05-deg samples) and bisecting it; the table spans
    the valid range less one grid step at each jump. Raises if a path depends on another
    coordinate (it could not be tabulated over one)."""
    import opensim

    from envs.models import get_definition
    from envs.opensim_model import build_opensim_model

    opensim.Logger.setLevelString("warn")
    definition = get_definition(model_name)
    model = build_opensim_model(definition)
    state = model.initSystem()
    coords = {c: model.getCoordinateSet().get(c) for c in definition.coordinate_names}
    joints = {j.name: j for j in definition.joints}
    step = float(np.radians(step_deg))
    rows = []
    for muscle_name, coordinate_name in TABULATED[model_name]:
        muscle = model.getMuscles().get(muscle_name)
        coordinate = coords[coordinate_name]
        # Beyond the coordinate's range too: the passive stops let a toss reach past it.
        lo, hi = np.array(joints[coordinate_name].range) + np.radians([-SCAN_BEYOND_DEG, SCAN_BEYOND_DEG])
        scan = np.arange(lo, hi, np.radians(0.05))
        lengths = []
        for q in scan:
            coordinate.setValue(state, float(q), False)
            model.realizePosition(state)
            lengths.append(muscle.getLength(state))
        jumps = np.flatnonzero(np.abs(np.diff(lengths)) >= 1e-3)
        valid_lo, valid_hi = lo, hi
        for j in jumps:
            at = _path_jump(model, state, muscle, coordinate, scan[j], scan[j + 1])
            centre = 0.5 * (lo + hi)
            valid_lo, valid_hi = (max(valid_lo, at), valid_hi) if at < centre else (valid_lo, min(valid_hi, at))
        start = valid_lo + (step if valid_lo > lo else 0.0)
        n = int(np.floor((valid_hi - (step if valid_hi < hi else 0.0) - start) / step)) + 1
        grid = start + step * np.arange(n)
        length, slope, arm = np.empty(n), np.empty(n), np.empty(n)
        others = [c for c in coords.values() if c is not coordinate]

        def path_at(q, other):
            coordinate.setValue(state, float(q), False)
            for c in others:
                c.setValue(state, other, False)
            model.realizePosition(state)
            return muscle.getLength(state)

        for k, q in enumerate(grid):
            # the path must not depend on the other coordinates
            if abs(path_at(q, 0.3) - path_at(q, 1.5)) > 1e-12:
                raise ValueError(f"{muscle_name}'s path depends on more than {coordinate_name}; it cannot be tabulated")
            slope[k] = (path_at(q + SLOPE_STEP, 0.3) - path_at(q - SLOPE_STEP, 0.3)) / (2 * SLOPE_STEP)
            length[k] = path_at(q, 0.3)
            arm[k] = muscle.computeMomentArm(state, coordinate)
        rows.append({"muscle": muscle_name, "coordinate": coordinate_name, "start": float(start), "step": step,
                     "length": length.tolist(), "slope": slope.tolist(), "moment_arm": arm.tolist(),
                     "valid": [float(valid_lo), float(valid_hi)]})
    return {"source": f"OpenSim {opensim.__version__}, build_opensim_model({model_name!r}), "
                      f"getLength (slopes by central differences of {SLOPE_STEP:g} rad) and computeMomentArm "
                      f"every {step_deg:g} deg", "tables": rows}
