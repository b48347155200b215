"""JointVelocityIntegrator: a held joint-velocity command, clipped to the velocity limits
and stopped at the position limits, integrated into a desired state."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator

from uvs.diagrams.joint_velocity_integrator import JointVelocityIntegrator, integrate_velocity_command

LOWER = np.array([-1.0, -2.0, -0.5])
UPPER = np.array([1.0, 2.0, 0.5])
V_LIMIT = np.array([2.0, 3.0, 1.0])
PERIOD = 0.05


def test_a_command_within_the_limits_is_held_exactly() -> None:
    q = np.array([0.1, -0.2, 0.0])
    v = np.array([0.5, -1.0, 0.2])
    v_held, q_next = integrate_velocity_command(q, v, 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, v, atol=1e-12)
    np.testing.assert_allclose(q_next, q + v * 0.05, atol=1e-15)


def test_commands_are_clipped_to_the_velocity_limits() -> None:
    v_held, q_next = integrate_velocity_command(np.zeros(3), np.array([10.0, -10.0, 0.5]), 0.01, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, [2.0, -3.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(q_next, [0.02, -0.03, 0.005], atol=1e-15)


def test_joints_stop_exactly_at_their_position_limits() -> None:
    q = np.array([UPPER[0] - 0.01, LOWER[1] + 0.02, 0.0])
    v_held, q_next = integrate_velocity_command(q, np.array([1.0, -1.0, 0.0]), 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(q_next, [UPPER[0], LOWER[1], 0.0], atol=1e-15)
    np.testing.assert_allclose(v_held, [0.2, -0.4, 0.0], atol=1e-12)
    # At a limit, pushing on it holds the joint; pulling away moves it.
    v_held, q_next = integrate_velocity_command(UPPER.copy(), np.array([1.0, -1.0, 0.5]), 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(q_next, UPPER + np.array([0.0, -0.05, 0.0]), atol=1e-15)


def test_a_nan_command_holds_the_joint() -> None:
    v = np.array([np.nan, 0.5, np.nan])
    v_held, q_next = integrate_velocity_command(np.zeros(3), v, 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, [0.0, 0.5, 0.0])
    np.testing.assert_allclose(q_next, [0.0, 0.025, 0.0])


finite = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    q=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
    v=st.lists(finite, min_size=3, max_size=3),
    dt=st.floats(1e-4, 0.2),
)
def test_step_properties(q, v, dt) -> None:
    q = LOWER + np.array(q) * (UPPER - LOWER)
    v = np.array(v)
    v_held, q_next = integrate_velocity_command(q, v, dt, LOWER, UPPER, V_LIMIT)
    assert np.all(q_next >= LOWER) and np.all(q_next <= UPPER)
    assert np.all(np.abs(v_held) <= V_LIMIT * (1 + 1e-9))
    np.testing.assert_allclose(q + v_held * dt, q_next, atol=1e-12)
    # Never faster than commanded, never the other way.
    assert np.all(np.abs(v_held) <= np.abs(v) + 1e-9) and np.all(v_held * v >= -1e-12)
    free = (q + np.clip(v, -V_LIMIT, V_LIMIT) * dt > LOWER) & (q + np.clip(v, -V_LIMIT, V_LIMIT) * dt < UPPER)
    np.testing.assert_allclose(v_held[free], np.clip(v, -V_LIMIT, V_LIMIT)[free], rtol=1e-9, atol=1e-9)


# -------------------------------------------------------------------- the system


def make(q0: np.ndarray, t0: float = 0.0):
    system = JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    context.SetTime(t0)
    system.set_position(context, q0)
    return system, simulator, context


def desired(system, context) -> np.ndarray:
    return system.get_output_port(0).Eval(context)


def test_ports_and_period() -> None:
    system = JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD)
    assert system.get_input_port(0).get_name() == "velocity_command" and system.get_input_port(0).size() == 3
    assert system.get_output_port(0).get_name() == "desired_state" and system.get_output_port(0).size() == 6
    assert system.period_s == PERIOD


def test_set_position_holds_the_arm_at_rest() -> None:
    q0 = np.array([0.3, -0.4, 0.1])
    system, simulator, context = make(q0, t0=0.37)
    system.get_input_port(0).FixValue(context, np.zeros(3))
    np.testing.assert_allclose(desired(system, context), np.concatenate([q0, np.zeros(3)]))
    simulator.AdvanceTo(1.0)
    np.testing.assert_allclose(desired(system, context), np.concatenate([q0, np.zeros(3)]), atol=1e-15)


def test_a_constant_command_ramps_the_desired_position() -> None:
    q0 = np.array([0.0, 0.5, -0.1])
    v = np.array([0.4, -0.8, 0.3])
    system, simulator, context = make(q0)
    system.get_input_port(0).FixValue(context, v)
    for t in (0.01, 0.05, 0.125, 0.5):
        simulator.AdvanceTo(t)
        # Between samples too: the reference ramps continuously (no steps).
        np.testing.assert_allclose(desired(system, context), np.concatenate([q0 + v * t, v]), atol=1e-12)


def test_a_held_command_drives_from_the_position_reached() -> None:
    # The command is held by its source (the servo block's ZeroOrderHold): a new value
    # takes effect at once, from the position reached so far, with no extra period of delay.
    q0 = np.zeros(3)
    v1, v2 = np.array([0.2, 0.0, 0.0]), np.array([-0.4, 0.6, 0.0])
    system, simulator, context = make(q0)
    system.get_input_port(0).FixValue(context, v1)
    simulator.AdvanceTo(0.11)  # the tick at 0.10 has stored the position reached
    np.testing.assert_allclose(desired(system, context), np.concatenate([v1 * 0.11, v1]), atol=1e-12)
    system.get_input_port(0).FixValue(context, v2)  # as a hold that changed at the tick
    simulator.AdvanceTo(0.125)
    np.testing.assert_allclose(desired(system, context), np.concatenate([v1 * 0.10 + v2 * 0.025, v2]), atol=1e-12)


def test_the_desired_state_stops_at_the_limit_and_respects_speed_limits() -> None:
    q0 = np.array([UPPER[0] - 0.01, 0.0, 0.0])
    system, simulator, context = make(q0)
    system.get_input_port(0).FixValue(context, np.array([1.0, 100.0, 0.0]))
    simulator.AdvanceTo(0.03)
    x = desired(system, context)
    assert x[0] == pytest.approx(q0[0] + 0.2 * 0.03) and x[3] == pytest.approx(0.2)  # reaches the limit at 0.05
    assert x[4] == pytest.approx(V_LIMIT[1])
    simulator.AdvanceTo(0.075)
    x = desired(system, context)
    assert x[0] == pytest.approx(UPPER[0], abs=1e-12) and x[3] == 0.0
    simulator.AdvanceTo(2.0)
    x = desired(system, context)
    assert x[0] == pytest.approx(UPPER[0], abs=1e-12) and x[1] == pytest.approx(UPPER[1], abs=1e-12)
    assert np.all(x[:3] <= UPPER + 1e-12)


def test_one_discrete_update_by_evaluation() -> None:
    # CalcDiscreteVariableUpdate is not bound in Python: EvalUniquePeriodicDiscreteUpdate is.
    q0 = np.array([0.1, 0.2, 0.3])
    system, _, context = make(q0)
    system.get_input_port(0).FixValue(context, np.array([0.5, 5.0, -0.2]))
    update = system.EvalUniquePeriodicDiscreteUpdate(context).get_vector().CopyToVector()
    np.testing.assert_allclose(update[:3], q0)  # no time has passed since set_position
    assert update[3] == 0.0
    context.SetTime(0.02)
    update = system.EvalUniquePeriodicDiscreteUpdate(context).get_vector().CopyToVector()
    np.testing.assert_allclose(update[:3], q0 + np.array([0.5, 3.0, -0.2]) * 0.02)  # speed-clipped
    assert update[3] == 0.02
