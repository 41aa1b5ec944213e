"""The report's pendulum solved by OpenSim Moco and by ours, in one process, with both times
(``predkin report moco``).

Moco (opensim 4.6 from PyPI, optional) gets the same task: a pin joint, a 1 kg point mass 1 m
below it, gravity 9.81, a coordinate actuator (optimal force 1 N m), from hanging at rest to
inverted at rest in T, minimising the integral of the squared control, N nodes (N - 1 mesh
intervals), its default Hermite-Simpson transcription, a hanging initial guess. Ours solves the
report's formulation and, for the same discretization as Moco's, our Hermite-Simpson. Moco's
time is the wall time of ``MocoStudy.solve()``; ours that of IPOPT.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from optim.pendulum import PendulumParameters, solve_pendulum


@dataclass
class MocoRun:
    duration: float
    nodes: int
    wall_s: float
    success: bool
    status: str
    cost: float
    times: np.ndarray
    angles: np.ndarray
    torques: np.ndarray


def import_opensim():
    """The opensim module; RuntimeError saying how to install it if it is missing."""
    try:
        import opensim
    except ImportError as err:
        raise RuntimeError("OpenSim Moco is not installed: pip install opensim==4.6 "
                           "(the 'opensim' extra of predkin)") from err
    return opensim


def pendulum_osim_model(params: PendulumParameters = PendulumParameters()):
    """The pendulum as an OpenSim model (angle from hanging down, torque actuator ``/forceset/tau``)."""
    osim = import_opensim()
    model = osim.Model()
    model.setName("pendulum")
    model.set_gravity(osim.Vec3(0, -params.gravity, 0))
    body = osim.Body("pendulum", params.mass, osim.Vec3(0, -params.distance, 0), osim.Inertia(0))
    model.addBody(body)
    joint = osim.PinJoint("pin", model.getGround(), osim.Vec3(0), osim.Vec3(0), body, osim.Vec3(0), osim.Vec3(0))
    joint.updCoordinate().setName("q")
    model.addJoint(joint)
    actuator = osim.CoordinateActuator("q")
    actuator.setName("tau")
    actuator.setOptimalForce(1.0)
    model.addForce(actuator)
    model.finalizeConnections()
    return model


def solve_moco(duration: float, nodes: int = 100, target: float = np.pi) -> MocoRun:
    """Solve the swing-up with Moco's CasADi solver (IPOPT inside)."""
    osim = import_opensim()
    study = osim.MocoStudy()
    problem = study.updProblem()
    problem.setModel(pendulum_osim_model())
    problem.setTimeBounds(0, duration)
    problem.setStateInfo("/jointset/pin/q/value", [-10, 10], 0, target)
    problem.setStateInfo("/jointset/pin/q/speed", [-50, 50], 0, 0)
    problem.setControlInfo("/forceset/tau", [-100, 100])
    problem.addGoal(osim.MocoControlGoal("effort"))
    solver = study.initCasADiSolver()
    solver.set_num_mesh_intervals(nodes - 1)
    solver.set_verbosity(0)
    solver.set_optim_ipopt_print_level(0)
    osim.Logger.setLevelString("Error")
    guess = solver.createGuess("bounds")
    samples = guess.getNumTimes()
    for name in ("/jointset/pin/q/value", "/jointset/pin/q/speed"):
        guess.setState(name, osim.Vector(samples, 0.0))
    guess.setControl("/forceset/tau", osim.Vector(samples, 0.0))
    solver.setGuess(guess)
    start = time.perf_counter()
    solution = study.solve()
    wall = time.perf_counter() - start
    solution.unseal()
    return MocoRun(
        duration=duration, nodes=nodes, wall_s=wall, success=bool(solution.success()),
        status=solution.getStatus(), cost=float(solution.getObjective()),
        times=np.array(solution.getTimeMat()).ravel(),
        angles=np.array(solution.getStateMat("/jointset/pin/q/value")).ravel(),
        torques=np.array(solution.getControlMat("/forceset/tau")).ravel(),
    )


def compare(durations=(1.0, 3.0), nodes: int = 100) -> list[dict]:
    """Moco and ours (report formulation and Hermite-Simpson) on each duration: times (s),
    costs, and the largest angle / torque gaps to Moco at our nodes (Moco interpolated; the
    report's end torques, 0 by construction, are left out)."""
    rows = []
    for duration in durations:
        moco = solve_moco(duration, nodes)
        row = {"duration": duration, "nodes": nodes, "moco_s": moco.wall_s, "moco_success": moco.success,
               "moco_status": moco.status, "moco_cost": moco.cost}
        for scheme in ("report", "hermite-simpson"):
            ours = solve_pendulum(duration, nodes, scheme)
            times = ours.times[ours.is_node]
            angle_gap = np.interp(times, moco.times, moco.angles) - ours.states[ours.is_node, 0]
            torque_gap = np.interp(times, moco.times, moco.torques) - ours.controls[ours.is_node, 0]
            row[scheme] = {"wall_s": ours.wall_s, "success": ours.success, "cost": ours.objective,
                           "max_angle_gap_rad": float(np.max(np.abs(angle_gap))),
                           "max_torque_gap_Nm": float(np.max(np.abs(torque_gap[1:-1])))}
        rows.append(row)
    return rows
