"""The report's pendulum (section 4.4, Figure 16) as a MuJoCo model.

One hinge about y; a body of mass m whose centre is d below the hinge at q = 0, so the angle is
measured from hanging down and gravity gives the torque -m g d sin(q). The body's own inertia is
negligible, so its inertia about the hinge is I = m d^2 (= 1 kg m^2). A motor applies u (N m).
No damping, no joint limits, no contacts.

``copies`` > 1 puts that many independent pendulums into one model: one ``mj_inverse`` or
``mj_forward`` call then evaluates every collocation node at once (node i is dof i).
"""
from __future__ import annotations

import mujoco

MASS = 1.0  # kg
DISTANCE = 1.0  # m, hinge to mass centre
GRAVITY = 9.81  # m s^-2
BODY_INERTIA = 1e-9  # kg m^2 about the mass centre: "point-like" (MuJoCo needs it positive)


def pendulum_mjcf(copies: int = 1) -> str:
    """MJCF text of ``copies`` independent pendulums."""
    if copies < 1:
        raise ValueError(f"copies must be >= 1, got {copies}")
    bodies = "\n".join(
        f'    <body name="pendulum{i}">\n'
        f'      <joint name="hinge{i}" type="hinge" axis="0 1 0"/>\n'
        f'      <inertial pos="0 0 {-DISTANCE}" mass="{MASS}" '
        f'diaginertia="{BODY_INERTIA} {BODY_INERTIA} {BODY_INERTIA}"/>\n'
        f"    </body>"
        for i in range(copies)
    )
    motors = "\n".join(f'    <motor name="torque{i}" joint="hinge{i}" gear="1"/>' for i in range(copies))
    return (
        '<mujoco model="pendulum">\n'
        f'  <option gravity="0 0 {-GRAVITY}" integrator="Euler"/>\n'
        f"  <worldbody>\n{bodies}\n  </worldbody>\n"
        f"  <actuator>\n{motors}\n  </actuator>\n"
        "</mujoco>\n"
    )


def pendulum_model(copies: int = 1) -> mujoco.MjModel:
    """The compiled model of :func:`pendulum_mjcf`."""
    return mujoco.MjModel.from_xml_string(pendulum_mjcf(copies))
