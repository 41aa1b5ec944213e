"""The native Thelen 2003 muscle (envs/native/thelen.c through envs.thelen).

Expected values come from OpenSim 4.6's own Thelen2003Muscle (the same equations, evaluated by
OpenSim at the same states), from central differences of the library's own functions, and from a
ten-times finer physics step of the same model.
"""
import ctypes

import mujoco
import numpy as np
import opensim
import pytest
from scipy.integrate import solve_ivp

from envs import thelen
from envs.bench import smooth_random_excitations
from envs.models import ARM26, ARM28
from envs.muscle import MIN_ACTIVATION
from envs.opensim_model import build_opensim_model
from envs.rollout import RolloutEngine, state_slices
from envs.task import TossTask


@pytest.fixture(scope="module")
def arm28_thelen():
    return TossTask(model="arm28", muscle="thelen").compile()


@pytest.mark.opensim
@pytest.mark.parametrize("definition", [ARM28, ARM26], ids=["arm28", "arm26"])
def test_tendon_force_and_fibre_velocity_are_opensims(definition):
    """At random states (pose, activation, fibre length), OpenSim's tendon force and fibre velocity
    and the library's agree to round-off (measured: 2e-13 and 1e-12 relative), but for the fibre
    velocity within ``FV_BLEND`` of isometric, where the library blends Thelen's two branches."""
    opensim.Logger.setLevelString("warn")
    task = TossTask(model=definition.name, muscle="thelen").compile()
    model = build_opensim_model(definition)
    state = model.initSystem()
    coordinates = [model.getCoordinateSet().get(c) for c in definition.coordinate_names]
    muscles = [opensim.Thelen2003Muscle.safeDownCast(model.getMuscles().get(n)) for n in definition.muscle_names]
    rng = np.random.default_rng(0)
    for _ in range(10):
        for c, lo, hi in zip(coordinates, (0.0, 0.2), (1.2, 1.8)):
            c.setValue(state, rng.uniform(lo, hi), False)
        model.realizePosition(state)
        for m in muscles:
            m.setActivation(state, rng.uniform(0.02, 1.0))
            fibre = m.getLength(state) - m.getTendonSlackLength() * rng.uniform(1.0, 1.03)
            m.setFiberLength(state, max(fibre, 0.3 * m.getOptimalFiberLength()))
        model.realizeDynamics(state)
        for k, m in enumerate(muscles):
            lopt = m.getOptimalFiberLength()
            force, rate, _ = thelen.fiber_state(thelen.model_params(task.model, k), m.getActivation(state),
                                                m.getFiberLength(state) / lopt, m.getLength(state))
            assert force == pytest.approx(m.getTendonForce(state), rel=1e-10, abs=1e-9)
            expected = m.getFiberVelocity(state) / lopt
            if abs(m.getForceVelocityMultiplier(state) - 1.0) > thelen.FV_BLEND:
                assert rate == pytest.approx(expected, rel=1e-9, abs=1e-9)
            else:  # the smooth blend of Thelen's two branches around isometric
                assert abs(rate - expected) < 1e-2 * m.getMaxContractionVelocity() * thelen.FV_BLEND


def test_fibre_rate_slope_is_its_derivative(arm28_thelen):
    """The analytic slope that drives the implicit step's Newton iteration, against central
    differences (measured: within 3e-6 relative, the differences' own error at the curves' kinks)."""
    rng = np.random.default_rng(1)
    for k, name in enumerate(arm28_thelen.muscles):
        spec = arm28_thelen.definition.muscle(name)
        params = thelen.model_params(arm28_thelen.model, k)
        a = rng.uniform(0.01, 1.0, 200)
        y = rng.uniform(0.5, 1.5, 200)
        lmt = spec.tendon_slack_length + spec.optimal_fiber_length * rng.uniform(0.6, 1.5, 200)
        _, _, slope = thelen.fiber_state(params, a, y, lmt)
        step = 1e-6
        fd = (thelen.fiber_state(params, a, y + step, lmt)[1] - thelen.fiber_state(params, a, y - step, lmt)[1]) / (2 * step)
        np.testing.assert_allclose(slope, fd, rtol=1e-4, atol=1e-3)


def test_start_state_is_at_rest(arm28_thelen):
    """The static-pose activations with the fibres at rest: no joint acceleration, fibre rates at the
    level of the equilibrium's bisection (1e-15 in fibre length times slopes up to 1e6 / s; measured
    1.3e-9 / s), and the static excitations keep the arm still (measured: 1e-10 deg over 2 s)."""
    task = arm28_thelen
    data = mujoco.MjData(task.model)
    mujoco.mj_setState(task.model, data, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    data.ctrl[: task.n_muscles] = task.initial_activation
    mujoco.mj_forward(task.model, data)
    assert np.abs(data.qacc).max() < 1e-8
    assert np.abs(data.act_dot[task.fiber_index]).max() < 1e-8
    with RolloutEngine(task, nthread=1) as engine:
        rollout = engine.simulate(task.static_excitations())
    assert np.degrees(np.abs(rollout.q[0] - rollout.q[0, 0]).max()) < 1e-6


def test_implicit_fibre_step_converges_with_the_step(arm28_thelen):
    """The task's 1-ms step against 0.1 ms on random excitations (the whole step: arm, activation and
    the implicit fibre): no rollout fails where the stiff fibre would defeat an explicit step, RMS
    joint angles agree within 0.5 deg, tendon forces within 2 % of their RMS and the objective
    within 0.003 m/s (measured: 0.29 deg, 0.27 % and 2.0e-3 m/s; the objective's error is the
    arm's first-order step, halving with the step: 9e-4 at 0.5 ms, 3e-4 at 0.2 ms). Forces are compared off the
    strikes of the joint stops (the 10-ms sample at which a joint enters its stop and the next):
    a strike is an impact the two steps resolve differently (the third rollout's elbow strikes at
    0.68 s, and DeltAnt's force there differs by 1.3 kN, 2.5 % of its RMS with those samples)."""
    fine = TossTask(model="arm28", muscle="thelen", timestep=0.0001).compile()
    exc = smooth_random_excitations(arm28_thelen, 3, seed=4)
    with RolloutEngine(arm28_thelen) as coarse_engine, RolloutEngine(fine) as fine_engine:
        coarse, ref = coarse_engine.simulate(exc), fine_engine.simulate(exc)
    assert not coarse.metrics.failed.any() and not ref.metrics.failed.any()
    assert np.degrees(np.sqrt(np.mean((coarse.q - ref.q) ** 2, axis=1))).max() < 0.5
    stops = arm28_thelen.model_options.stops
    lower = np.array([stops[c].lower for c in arm28_thelen.coordinates])
    upper = np.array([stops[c].upper for c in arm28_thelen.coordinates])
    on_stop = np.any((ref.q <= lower) | (ref.q >= upper), axis=2)
    enters = np.zeros_like(on_stop)
    enters[:, 1:] = on_stop[:, 1:] & ~on_stop[:, :-1]
    strike = enters.copy()
    strike[:, 1:] |= enters[:, :-1]
    assert strike.any(axis=1).all()  # every rollout strikes a stop: the check below leaves samples out
    for i in range(len(exc)):
        f, f_ref = coarse.muscle_force[i, ~strike[i]], ref.muscle_force[i, ~strike[i]]
        assert (np.sqrt(np.mean((f - f_ref) ** 2, axis=0)) / np.sqrt(np.mean(f_ref ** 2, axis=0))).max() < 0.02
    np.testing.assert_allclose(coarse.metrics.objective, ref.metrics.objective, atol=0.003)


def _opensim_activation_rate(u, a, tau_act, tau_deact):
    """MuscleFirstOrderActivationDynamicModel::calcDerivative (the abrupt switch)."""
    ac = np.clip(a, MIN_ACTIVATION, 1.0)
    return (u - ac) / np.where(u > ac, tau_act * (0.5 + 1.5 * ac), tau_deact / (0.5 + 1.5 * ac))


def test_activation_step_is_exact_under_jumping_excitations():
    """The 1-ms step's activation against OpenSim's activation equation integrated to 1e-12 over
    each 10-ms interval of held excitation, for excitations that jump between 0, the minimum, 1
    and random levels: within 5e-5 at every physics step (measured 6.3e-6), where one explicit
    Euler step at 1 ms errs by up to 0.04."""
    task = TossTask(model="arm28", muscle="thelen", start_activation=0.05, tausmooth=0.0,
                    duration=0.5).compile()
    rng = np.random.default_rng(7)
    levels = np.array([0.0, MIN_ACTIVATION, 1.0])
    exc = np.where(rng.random((1, task.n_controls, task.n_muscles)) < 0.75,
                   levels[rng.integers(0, 3, (1, task.n_controls, task.n_muscles))],
                   rng.random((1, task.n_controls, task.n_muscles)))
    with RolloutEngine(task, nthread=1) as engine:
        _, state, _ = engine.raw(exc)
    native = state[0, :, state_slices(task.model)["act"]][:, task.activation_index]
    specs = [task.definition.muscle(m) for m in task.muscles]
    tau_act = np.array([m.activation_time_constant for m in specs])
    tau_deact = np.array([m.deactivation_time_constant for m in specs])
    a, exact = np.full(task.n_muscles, 0.05), []
    for u in exc[0]:
        times = np.arange(1, task.n_substeps + 1) * task.model.opt.timestep
        sol = solve_ivp(lambda t, y: _opensim_activation_rate(u, y, tau_act, tau_deact), (0, times[-1]), a,
                        t_eval=times, method="DOP853", rtol=1e-12, atol=1e-14)
        exact.append(sol.y.T)
        a = sol.y[:, -1]
    exact = np.concatenate(exact)
    assert np.abs(native[: len(exact)] - exact).max() < 5e-5
    euler = np.concatenate([[np.full(task.n_muscles, 0.05)], exact[:-1]])
    euler = euler + task.model.opt.timestep * _opensim_activation_rate(np.repeat(exc[0], task.n_substeps, axis=0),
                                                                  euler, tau_act, tau_deact)
    assert np.abs(euler - exact).max() > 0.01  # the excitations are hard enough to defeat Euler


def test_activation_state_falls_below_the_minimum_as_in_opensim():
    """OpenSim's rule (MuscleFirstOrderActivationDynamicModel::calcDerivative clamps the activation,
    not the excitation): from the minimum, a zero excitation lowers the state at
    ``-a_min (0.5 + 1.5 a_min) / tau_deact`` while the force sees the minimum, so the arm moves as
    with an excitation at the minimum; a later rise in excitation (to 0.02 here) acts only once the state is
    back at the minimum, tens of milliseconds later than from an excitation held at the minimum."""
    task = TossTask(model="arm28", muscle="thelen", start_activation=MIN_ACTIVATION, tausmooth=0.0,
                    duration=0.6).compile()
    t = task.control_times[:-1, None]
    zero = np.where(t < 0.4, 0.0, 0.02) * np.ones(task.n_muscles)
    held = np.where(t < 0.4, MIN_ACTIVATION, 0.02) * np.ones(task.n_muscles)
    with RolloutEngine(task, nthread=1) as engine:
        _, state, _ = engine.raw(np.stack([zero, held]))
        rollouts = engine.simulate(np.stack([zero, held]))
    raw = state[:, :, state_slices(task.model)["act"]][:, :, task.activation_index]
    deact = np.array([task.definition.muscle(m).deactivation_time_constant for m in task.muscles])
    step = 399  # the state after the physics step that ends at 0.4 s
    expected = MIN_ACTIVATION - 0.4 * MIN_ACTIVATION * (0.5 + 1.5 * MIN_ACTIVATION) / deact
    np.testing.assert_allclose(raw[0, step], expected, rtol=1e-9)
    np.testing.assert_allclose(raw[1, step], MIN_ACTIVATION, rtol=1e-12)
    before = task.control_times <= 0.4
    np.testing.assert_array_equal(rollouts.q[0, before], rollouts.q[1, before])
    assert rollouts.activation.min() == MIN_ACTIVATION
    rise = task.control_times > 0.4
    assert np.all(rollouts.activation[0, rise] <= rollouts.activation[1, rise])
    at = np.isclose(task.control_times, 0.42)  # 20 ms into the rise: the state is still climbing back
    assert np.all(rollouts.activation[0, at] == MIN_ACTIVATION)
    assert np.all(rollouts.activation[1, at] > MIN_ACTIVATION + 0.005)


def test_callbacks_leave_other_user_actuators_alone():
    """Our callbacks only act on tagged actuators: an untagged user actuator gets no force and no
    activation rate from them."""
    thelen.install()
    xml = """<mujoco><worldbody><body><joint name="j" type="hinge"/><geom size="0.1" mass="1"/></body></worldbody>
      <actuator><general joint="j" dyntype="user" gaintype="fixed" gainprm="0" biastype="user"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.ctrl[0], data.act[0] = 0.7, 0.3
    mujoco.mj_forward(model, data)
    assert data.actuator_force[0] == 0.0 and data.act_dot[0] == 0.0


def test_install_refuses_a_foreign_python_callback():
    thelen.install()
    mujoco.set_mjcb_act_dyn(lambda m, d, i: 0.0)
    try:
        with pytest.raises(RuntimeError, match="mjcb_act_dyn already holds a Python callback"):
            thelen.install()
    finally:
        mujoco.set_mjcb_act_dyn(None)
        thelen.install()
    assert isinstance(mujoco.get_mjcb_act_dyn(), ctypes._CFuncPtr)


def test_parameter_rows_are_checked():
    with pytest.raises(ValueError, match=r"Thelen parameters must be a \(30,\) row"):
        thelen.fiber_state(np.zeros(29), 0.5, 1.0, 0.3)
    with pytest.raises(ValueError, match="unknown fibre integration mode 'rk'"):
        thelen.actuator_params(ARM28.muscles[0], 0.05, mode="rk")


def _static_drift_in_worker(task) -> float:
    with RolloutEngine(task, nthread=1) as engine:
        rollout = engine.simulate(task.static_excitations())
    return float(np.degrees(np.abs(rollout.q[0] - rollout.q[0, 0]).max()))


def test_a_compiled_task_shipped_to_a_fresh_process_has_its_muscles(arm28_thelen):
    """A spawned worker that receives a compiled task (no model build of its own) gets the native
    callbacks from the engine: the static start holds there too (without them the arm falls)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_static_drift_in_worker, (arm28_thelen,)) < 1e-6
