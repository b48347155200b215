"""JointVelocityIntegrator: a held joint-velocity command, clipped to the velocity limits
and stopped at the position limits, integrated into a desired state."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator

from uvs.diagrams.joint_velocity_integrator import (
    JointVelocityIntegrator,
    integrate_velocity_command,
    velocity_ramp_state,
)

LOWER = np.array([-1.0, -2.0, -0.5])
UPPER = np.array([1.0, 2.0, 0.5])
V_LIMIT = np.array([2.0, 3.0, 1.0])
PERIOD = 0.05


def test_a_command_within_the_limits_is_held_exactly() -> None:
    q = np.array([0.1, -0.2, 0.0])
    v = np.array([0.5, -1.0, 0.2])
    v_held, q_next, _ = integrate_velocity_command(q, v, 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, v, atol=1e-12)
    np.testing.assert_allclose(q_next, q + v * 0.05, atol=1e-15)


def test_commands_beyond_the_velocity_limits_are_scaled_down_as_a_whole() -> None:
    # Joint 0 is 5x over its limit, the most: the whole command is divided by 5, so the
    # motion keeps its direction (as the servo's own limit does).
    v_held, q_next, _ = integrate_velocity_command(np.zeros(3), np.array([10.0, -10.0, 0.5]), 0.01, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, [2.0, -2.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(q_next, [0.02, -0.02, 0.001], atol=1e-15)


def test_joints_stop_exactly_at_their_position_limits() -> None:
    q = np.array([UPPER[0] - 0.01, LOWER[1] + 0.02, 0.0])
    v_held, q_next, _ = integrate_velocity_command(q, np.array([1.0, -1.0, 0.0]), 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(q_next, [UPPER[0], LOWER[1], 0.0], atol=1e-15)
    np.testing.assert_allclose(v_held, [0.2, -0.4, 0.0], atol=1e-12)
    # At a limit, pushing on it holds the joint; pulling away moves it.
    v_held, q_next, _ = integrate_velocity_command(UPPER.copy(), np.array([1.0, -1.0, 0.5]), 0.05, LOWER, UPPER, V_LIMIT)
    np.testing.assert_allclose(v_held, [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(q_next, UPPER + np.array([0.0, -0.05, 0.0]), atol=1e-15)


def test_a_nan_command_holds_the_joint() -> None:
    v = np.array([np.nan, 0.5, np.nan])
    v_held, q_next, _ = integrate_velocity_command(np.zeros(3), v, 0.05, LOWER, UPPER, V_LIMIT)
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
    v_held, q_next, _ = integrate_velocity_command(q, v, dt, LOWER, UPPER, V_LIMIT)
    assert np.all(q_next >= LOWER) and np.all(q_next <= UPPER)
    assert np.all(np.abs(v_held) <= V_LIMIT * (1 + 1e-9))
    np.testing.assert_allclose(q + v_held * dt, q_next, atol=1e-12)
    # Never faster than commanded, never the other way.
    assert np.all(np.abs(v_held) <= np.abs(v) + 1e-9) and np.all(v_held * v >= -1e-12)
    scaled = v / max(1.0, float(np.max(np.abs(v) / V_LIMIT)))  # the command, its direction kept
    free = (q + scaled * dt > LOWER) & (q + scaled * dt < UPPER)
    np.testing.assert_allclose(v_held[free], scaled[free], rtol=1e-9, atol=1e-9)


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
    system.get_input_port(0).FixValue(context, np.array([1.0, 6.0, 0.0]))  # scaled by 1/2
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
    system.get_input_port(0).FixValue(context, np.array([0.5, 5.0, -0.2]))  # scaled by 3/5
    update = system.EvalUniquePeriodicDiscreteUpdate(context).get_vector().CopyToVector()
    np.testing.assert_allclose(update[:3], q0)  # no time has passed since set_position
    assert update[6] == 0.0  # state [q_k, v_k, t_k]
    context.SetTime(0.02)
    update = system.EvalUniquePeriodicDiscreteUpdate(context).get_vector().CopyToVector()
    np.testing.assert_allclose(update[:3], q0 + np.array([0.3, 3.0, -0.12]) * 0.02)
    np.testing.assert_allclose(update[3:6], [0.3, 3.0, -0.12])
    assert update[6] == 0.02


# ------------------------------------------- ramps and the acceleration limit (the station's)

A_LIMIT = np.array([10.0, 10.0, 10.0])
RAMP = 0.02


def make_ramped(q0: np.ndarray, a_limit=A_LIMIT, ramp_s: float = RAMP):
    system = JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD, ramp_s=ramp_s, a_limit=a_limit)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.set_position(context, q0)
    return system, simulator, context


def sample(system, simulator, context, until: float, dt: float = 1e-3):
    """(t, q, v, a) of the desired trajectory every ``dt`` up to ``until``."""
    rows = []
    for t in np.arange(context.get_time() + dt, until + 1e-12, dt):
        simulator.AdvanceTo(t)
        x = system.get_desired_state_output_port().Eval(context)
        a = system.get_desired_acceleration_output_port().Eval(context)
        rows.append(np.concatenate([[t], x, a]))
    rows = np.array(rows)
    return rows[:, 0], rows[:, 1:4], rows[:, 4:7], rows[:, 7:10]


def test_a_change_of_command_ramps_all_joints_together_at_the_acceleration_limit() -> None:
    q0 = np.array([0.0, 0.0, 0.0])
    command = np.array([1.5, -0.6, 0.3])  # the first joint leads: 1.5 / 10 = 0.15 s
    system, simulator, context = make_ramped(q0)
    system.get_input_port(0).FixValue(context, command)
    t, q, v, a = sample(system, simulator, context, 0.3)
    r = 0.15
    expected_v = command * np.minimum(t / r, 1.0)[:, None]
    np.testing.assert_allclose(v, expected_v, atol=1e-9)  # the velocity keeps its direction
    expected_q = command * np.where(t < r, t**2 / (2 * r), t - r / 2)[:, None]
    np.testing.assert_allclose(q, expected_q, atol=1e-9)
    on_ramp = t < r - 1e-9
    np.testing.assert_allclose(a[on_ramp], np.tile(command / r, (on_ramp.sum(), 1)), atol=1e-9)
    assert np.all(a[t > r + 1e-9] == 0.0)
    assert np.max(np.abs(a)) <= A_LIMIT[0] * (1 + 1e-9)


def test_a_small_change_takes_the_ramp_time_and_the_acceleration_is_the_velocity_s_slope() -> None:
    v1, v2 = np.array([0.1, -0.2, 0.05]), np.array([-0.3, 0.2, 0.05])
    system, simulator, context = make_ramped(np.zeros(3), a_limit=None)
    system.get_input_port(0).FixValue(context, v1)
    simulator.AdvanceTo(0.1001)  # the tick at 0.1 is done with v1 ...
    system.get_input_port(0).FixValue(context, v2)  # ... and v2 is held from it
    t, q, v, a = sample(system, simulator, context, 0.3, dt=5e-4)
    after = t >= 0.12 + 1e-9
    np.testing.assert_allclose(v[after], np.tile(v2, (after.sum(), 1)), atol=1e-12)
    on_ramp = t < 0.12 - 1e-9
    # Linear from v1 (at the tick) to v2, all joints together.
    expected = v1 + (v2 - v1) * ((t[on_ramp] - 0.1) / RAMP)[:, None]
    np.testing.assert_allclose(v[on_ramp], expected, atol=1e-12)
    np.testing.assert_allclose(a[on_ramp], np.tile((v2 - v1) / RAMP, (on_ramp.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(a[~on_ramp], 0.0, atol=1e-9)
    # The position is the velocity's integral (trapezoids between samples).
    np.testing.assert_allclose(np.diff(q, axis=0), (v[1:] + v[:-1]) / 2 * np.diff(t)[:, None], atol=5e-7)  # kinks: h^2 a/8


@pytest.mark.parametrize("period", [0.005, 0.01, 0.05])
@pytest.mark.parametrize("ramp_s", [0.0, 0.02, 0.2])
def test_a_joint_brakes_for_its_position_limit_at_any_rate_and_ramp(period: float, ramp_s: float) -> None:
    system = JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, period, ramp_s=ramp_s, a_limit=A_LIMIT)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    system.set_position(context, np.zeros(3))
    system.get_input_port(0).FixValue(context, np.array([2.0, 0.0, 0.0]))  # full speed toward UPPER[0] = 1
    t, q, v, a = sample(system, simulator, context, 2.0)
    assert np.max(v[:, 0]) >= 0.99 * V_LIMIT[0]
    assert np.all(q[:, 0] <= UPPER[0] + 1e-12) and abs(v[-1, 0]) < 1e-6
    assert q[-1, 0] >= UPPER[0] - 0.05  # stopped near the limit, not far before it
    assert np.max(np.abs(np.diff(v[:, 0]))) <= A_LIMIT[0] * 1e-3 * (1 + 1e-6)  # braking included


finite_speed = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    q=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
    v0=st.lists(finite_speed, min_size=3, max_size=3),
    v=st.lists(finite, min_size=3, max_size=3),
    ramp_s=st.floats(0.0, 0.1),
)
def test_ramped_step_properties(q, v0, v, ramp_s) -> None:
    q = LOWER + np.array(q) * (UPPER - LOWER)
    v0, v = np.array(v0) * V_LIMIT, np.array(v)
    v_target, q_next, ramp = integrate_velocity_command(
        q, v, PERIOD, LOWER, UPPER, V_LIMIT, v_start=v0, ramp_s=ramp_s, a_limit=A_LIMIT
    )
    assert np.all(q_next >= LOWER) and np.all(q_next <= UPPER)
    assert np.all(np.abs(v_target) <= V_LIMIT * (1 + 1e-12))
    # Joints with room to stop anywhere (no limit within two steps and a stop) ramp together.
    room = np.minimum(UPPER - q, q - LOWER)
    ample = room > 2 * V_LIMIT * PERIOD + V_LIMIT**2 / (2 * A_LIMIT)
    if ample.sum() > 1 and np.any(ramp[ample] > 0):
        np.testing.assert_allclose(ramp[ample], ramp[ample][0], rtol=1e-12)
        assert ramp[ample][0] >= min(ramp_s, PERIOD) - 1e-12
    moving = ramp > 0
    assert np.all(np.abs(v_target - v0)[moving] <= A_LIMIT[moving] * ramp[moving] * (1 + 1e-9))
    for dt in np.linspace(0.0, PERIOD, 6):
        qt, vt, at = velocity_ramp_state(q, v0, v_target, ramp, dt)
        assert np.all(np.abs(vt) <= V_LIMIT * (1 + 1e-12)) and np.all(np.abs(at) <= A_LIMIT * (1 + 1e-9))
    q_end, _, _ = velocity_ramp_state(q, v0, v_target, ramp, PERIOD)
    np.testing.assert_allclose(np.clip(q_end, LOWER, UPPER), q_next, atol=1e-12)
    # Never the other way than commanded once the ramp is done, and no faster.
    assert np.all(np.abs(v_target) <= np.abs(np.clip(v, -V_LIMIT, V_LIMIT)) + 1e-12)
    assert np.all(v_target * v >= -1e-12)


def test_bad_ramp_and_acceleration_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="ramp_s"):
        JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD, ramp_s=-0.1)
    with pytest.raises(ValueError, match="a_limit"):
        JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD, a_limit=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="a_limit"):
        JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, PERIOD, a_limit=[1.0, np.inf, 1.0])
    with pytest.raises(ValueError, match="period_s"):
        JointVelocityIntegrator(LOWER, UPPER, V_LIMIT, 0.0)
