"""The Supervisor's own point-to-point moves: rest-to-rest profiles that end on time."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinematic_world import KinematicWorld
from uvs.systems.robot_kinematics import twist_between
from uvs.systems.supervisor_motion import (
    joint_move,
    motion_command,
    rest_to_rest_duration,
    rest_to_rest_fraction,
    tool_move,
)
from uvs.systems.supervisor_state import SupervisorConfig

DT = 0.05


@settings(max_examples=200, deadline=None)
@given(
    distance=st.floats(1e-6, 3.0),
    speed=st.floats(0.01, 5.0),
    ramp=st.floats(0.0, 1.0),
)
def test_rest_to_rest_profile_keeps_its_speed_and_acceleration_and_ends_at_rest(distance, speed, ramp):
    T = rest_to_rest_duration(distance, speed, ramp)
    t = np.linspace(0.0, T, 4001)
    p = distance * np.array([rest_to_rest_fraction(x, T, ramp) for x in t])
    assert p[0] == 0.0 and p[-1] == distance
    v = np.diff(p) / np.diff(t)
    assert np.all(v >= -1e-9 * speed)  # never backwards
    assert np.max(v) <= speed * (1 + 1e-6)  # never faster than the speed
    if ramp > 0:
        # Constant acceleration speed / ramp at most (a finite difference of a finite difference).
        a = np.diff(v) / np.diff(t)[1:]
        assert np.max(np.abs(a)) <= speed / ramp * (1 + 1e-3) + 1e-9
        # At rest at both ends: the first and last steps cover the way of a constant acceleration.
        assert v[0] <= speed / ramp * (t[1] - t[0]) * (1 + 1e-6)
        assert v[-1] <= speed / ramp * (t[1] - t[0]) * (1 + 1e-6)
    # The shortest such move: it reaches the speed and cruises whenever the way allows.
    if distance >= speed * ramp:
        assert T == pytest.approx(distance / speed + ramp, rel=1e-12)
        assert np.max(v) == pytest.approx(speed, rel=1e-3)
    else:  # a triangle at the full acceleration
        assert T == pytest.approx(2.0 * math.sqrt(distance * ramp / speed), rel=1e-12)


def test_rest_to_rest_profile_refuses_a_bad_speed():
    with pytest.raises(ValueError, match="speed"):
        rest_to_rest_duration(1.0, 0.0, 0.1)
    assert rest_to_rest_duration(0.0, 1.0, 0.1) == 0.0
    assert rest_to_rest_fraction(0.3, 0.0, 0.1) == 1.0


@pytest.fixture(scope="module")
def world() -> KinematicWorld:
    return KinematicWorld.of("case2")


def _play(motion, q, t, world, config, steps):
    """The command held over each period, integrated exactly (a kinematic arm)."""
    qs, ts = [q.copy()], [t]
    for _ in range(steps):
        q = q + motion_command(motion, q, t, world.kinematics, config, DT) * DT
        t += DT
        qs.append(q.copy())
        ts.append(t)
    return np.array(qs), np.array(ts)


def test_a_joint_move_arrives_at_rest_when_its_profile_ends(world):
    config = SupervisorConfig()
    q0 = world.start_q.copy()
    q1 = q0 + np.radians([20.0, -5.0, 10.0, 0.0, 25.0, -15.0])
    move = joint_move(q0, q1, 1.0, config)
    # Fastest joint 25 deg at 0.6 rad/s, reached in 0.15 s: 0.727 + 0.15 s.
    assert move.duration == pytest.approx(np.radians(25.0) / config.max_motion_speed_rad_s + 0.15, rel=1e-12)
    steps = math.ceil(move.duration / DT) + 1
    qs, _ = _play(move, q0, 1.0, world, config, steps)
    speeds = np.abs(np.diff(qs, axis=0)) / DT
    assert np.max(speeds) <= config.max_motion_speed_rad_s + 1e-9
    # On a straight line in joint space, there on time and at rest (the proportional move
    # it replaces was still 2 % short of the way after 1.6 s).
    np.testing.assert_allclose(qs[-1], q1, atol=1e-9)
    np.testing.assert_allclose(qs[-2], q1, atol=1e-9)
    way = (qs - q0) @ (q1 - q0) / np.dot(q1 - q0, q1 - q0)
    off = qs - (q0 + np.outer(way, q1 - q0))
    assert np.max(np.abs(off)) < 1e-9


def test_a_tool_rotation_turns_about_the_tool_origin_and_ends_on_time(world):
    config = SupervisorConfig()
    k = world.kinematics
    q0 = world.start_q.copy()
    X0 = k.tool_pose(q0)
    X1 = k.rotate_tool(q0, np.array([1.0, 0.0, 0.0]), np.radians(25.0))
    rate = np.radians(config.calibration_rate_deg_per_s)
    move = tool_move(q0, X1, 0.0, rate, k, config)
    assert move.duration >= np.radians(25.0) / rate + config.motion_ramp_s - 1e-12
    steps = math.ceil(move.duration / DT) + 2
    qs, _ = _play(move, q0, 0.0, world, config, steps)
    poses = [k.tool_pose(q) for q in qs]
    # The tool origin stays put (a pure rotation) to a tenth of a millimetre all the way.
    drift = max(np.linalg.norm(X.translation() - X0.translation()) for X in poses)
    assert drift < 1e-4, drift
    # About the one axis, never faster than the rate cap.
    turns = [twist_between(X0, X)[:3] for X in poses]
    for w in turns[1:]:
        if np.linalg.norm(w) > 1e-3:
            np.testing.assert_allclose(w / np.linalg.norm(w), [1.0, 0.0, 0.0], atol=1e-3)
    rates = [np.linalg.norm(twist_between(a, b)[:3]) / DT for a, b in zip(poses, poses[1:])]
    assert max(rates) <= rate * (1 + 1e-3)
    # There within the point-to-point tolerances one period after the profile ends.
    left = twist_between(poses[-1], X1)
    assert np.linalg.norm(left[:3]) < config.rest_angle_tol_rad
    assert np.linalg.norm(left[3:]) < config.rest_pose_tol_m


def test_bad_move_settings_name_their_field():
    for field, value in (("motion_ramp_s", -0.1), ("motion_ramp_s", 3.0), ("max_motion_speed_rad_s", math.inf),
                         ("calibration_rate_deg_per_s", math.inf)):
        with pytest.raises(ValueError, match=field):
            SupervisorConfig(**{field: value})
    with pytest.raises(ValueError, match="distance"):
        rest_to_rest_duration(math.nan, 1.0, 0.1)


def test_a_move_from_a_bad_joint_reading_holds_at_its_goal(world):
    """A non-finite reading when a move starts must not poison the move: it holds at the goal,
    and the arm goes there as soon as the readings are finite again."""
    config = SupervisorConfig()
    q1 = world.start_q.copy()
    move = joint_move(np.full_like(q1, np.nan), q1, 0.0, config)
    assert move.q_from is None and move.duration == 0.0
    q = q1 + 0.01
    qdot = motion_command(move, q, 0.0, world.kinematics, config, DT)
    np.testing.assert_allclose(qdot, config.motion_gain * (q1 - q))


def test_a_tool_move_is_timed_within_the_calibration_s_patience_near_a_singularity(world):
    """Near a wrist singularity the first-order joint distance of a turn is no guide (the
    damped J+ makes this 25 deg turn about tool y a 10 s move, the undamped one longer); the
    profile ends within 0.4 move_timeout_s, before the calibration's 'not there after half
    the move timeout' stop."""
    config = SupervisorConfig()
    k = world.kinematics
    q = world.start_q.copy()
    q[4] = -0.05  # the wrist's two outer axes nearly aligned
    assert float(np.linalg.svd(k.tool_jacobian(q), compute_uv=False)[-1]) < 0.05
    X1 = k.rotate_tool(q, np.array([0.0, 1.0, 0.0]), np.radians(25.0))
    move = tool_move(q, X1, 0.0, np.radians(config.calibration_rate_deg_per_s), k, config)
    assert move.duration == pytest.approx(0.4 * config.move_timeout_s, rel=1e-12)
    # Away from it the joints' distance times the move as the rotation rate does.
    X1 = k.rotate_tool(world.start_q, np.array([0.0, 1.0, 0.0]), np.radians(25.0))
    move = tool_move(world.start_q, X1, 0.0, np.radians(config.calibration_rate_deg_per_s), k, config)
    assert move.duration < 0.2 * config.move_timeout_s
