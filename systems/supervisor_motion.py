"""The joint motions the Supervisor commands itself: probe legs, calibration rotations, returns, the dither."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

from uvs.systems.dither import dither_offsets
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.supervisor_state import Motion, SupervisorConfig


#: Damping of the tool moves' least-squares joint velocities (rad or m) at a singularity,
#: fading to none as the tool Jacobian's smallest singular value reaches SINGULAR_SIGMA.
TOOL_MOTION_DAMPING = 0.02
SINGULAR_SIGMA = 0.05


def rest_to_rest_duration(distance: float, speed: float, ramp_s: float) -> float:
    """The duration of a move over ``distance`` from rest to rest at most at ``speed``,
    reaching it in ``ramp_s`` at constant acceleration (speed / ramp_s) and stopping the
    same way: distance / speed + ramp_s, or, too short to reach the speed, the triangle
    2 sqrt(distance ramp_s / speed). Zero for no distance."""
    distance = abs(float(distance))
    if not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"speed: must be positive and finite, got {speed}")
    if not math.isfinite(distance):
        raise ValueError(f"distance: must be finite, got {distance}")
    if distance == 0.0:
        return 0.0
    if distance >= speed * ramp_s:
        return distance / speed + ramp_s
    return 2.0 * math.sqrt(distance * ramp_s / speed)


def rest_to_rest_fraction(t: float, duration: float, ramp_s: float) -> float:
    """The fraction of the way (0 to 1) at time t (from the move's start) of the
    trapezoidal move of :func:`rest_to_rest_duration`: constant acceleration over
    min(ramp_s, duration / 2), cruise, the mirror image to a stop at ``duration``."""
    if duration <= 0.0 or t >= duration:
        return 1.0
    if t <= 0.0:
        return 0.0
    r = min(ramp_s, duration / 2.0)
    c = 1.0 / (duration - r)  # the cruise speed, in fractions per second
    if t < r:
        return c * t * t / (2.0 * r)
    if t > duration - r:
        return 1.0 - c * (duration - t) ** 2 / (2.0 * r)
    return c * (t - r / 2.0)


def joint_move(q_from: np.ndarray, q_to: np.ndarray, t: float, config: SupervisorConfig) -> Motion:
    """A move of the joints from ``q_from`` (where they are, at rest) to ``q_to`` starting
    at t: a straight line in joint space, timed rest to rest so that the fastest joint
    keeps ``max_motion_speed_rad_s`` (:func:`rest_to_rest_duration`). Started while the arm
    moves (REFINE's last move leaves the dither's orbit), the pull takes up the difference.
    Joint positions that are not finite (a bad reading): a hold at ``q_to`` instead."""
    q_from, q_to = np.array(q_from, dtype=float), np.array(q_to, dtype=float)
    if not np.all(np.isfinite(q_from)):
        return hold_joints(q_to)
    distance = float(np.max(np.abs(q_to - q_from))) if q_to.size else 0.0
    duration = rest_to_rest_duration(distance, config.max_motion_speed_rad_s, config.motion_ramp_s)
    return Motion(kind="joint", q_ref=q_to, q_from=q_from, t0=float(t), duration=duration)


def hold_joints(q: np.ndarray) -> Motion:
    """Hold the joints at ``q`` (a proportional pull onto it, no planned motion)."""
    return Motion(kind="joint", q_ref=np.array(q, dtype=float))


def tool_move(
    q: np.ndarray, X_to: RigidTransform, t: float, max_rate: float, kinematics: RobotKinematics,
    config: SupervisorConfig,
) -> Motion:
    """A move of the tool frame from where it is at joint positions ``q`` (at rest) to
    ``X_to`` starting at t: its rotation about one axis at most at ``max_rate`` (rad/s),
    its origin on a straight line, timed rest to rest so that the joints also keep
    ``max_motion_speed_rad_s`` (to first order: the damped J_F+ of the whole move, as the
    command takes it), but never longer than 0.4 ``move_timeout_s`` (near a singularity the
    first order is no guide; the calibration stops a move still short at half of it)."""
    X_from = kinematics.tool_pose(q)
    twist = twist_between(X_from, X_to)
    duration = rest_to_rest_duration(float(np.linalg.norm(twist[:3])), max_rate, config.motion_ramp_s)
    J_F = kinematics.tool_jacobian(q)
    dq = kinematics.joint_velocity_for_tool_twist(q, twist, damping=tool_motion_damping(J_F), J_F=J_F)
    joints = float(np.max(np.abs(dq))) if np.all(np.isfinite(dq)) else 0.0
    by_joints = rest_to_rest_duration(joints, config.max_motion_speed_rad_s, config.motion_ramp_s)
    duration = max(duration, min(by_joints, 0.4 * config.move_timeout_s))
    return Motion(kind="tool", X_target=X_to.GetAsMatrix4(), X_from=X_from.GetAsMatrix4(), t0=float(t),
                  duration=duration, max_rate=float(max_rate))


def tool_motion_damping(J_F: np.ndarray) -> float:
    """The damping of a tool move's least-squares joint velocities at tool Jacobian J_F:
    none to speak of (1e-4) away from a singularity, growing to TOOL_MOTION_DAMPING as the
    smallest singular value falls from SINGULAR_SIGMA to 0, so that the arm slows down there
    instead of chattering across it (the calibration then stops: stalled)."""
    sigma_min = float(np.linalg.svd(J_F, compute_uv=False)[-1])
    if sigma_min < SINGULAR_SIGMA:
        return max(1e-4, TOOL_MOTION_DAMPING * math.sqrt(1.0 - (sigma_min / SINGULAR_SIGMA) ** 2))
    return 1e-4


def hold_tool(X: RigidTransform, max_rate: float) -> Motion:
    """Hold the tool frame at ``X`` (a proportional pull onto it, no planned motion)."""
    return Motion(kind="tool", X_target=X.GetAsMatrix4(), max_rate=float(max_rate))


def _tool_pose_along(X_from: RigidTransform, twist: np.ndarray, s: float) -> RigidTransform:
    """The tool pose the fraction s of the way of ``twist`` (twist_between(X_from, X_to))."""
    angle = float(np.linalg.norm(twist[:3]))
    R = RotationMatrix(AngleAxis(s * angle, twist[:3] / angle)) if angle > 0 else RotationMatrix()
    return X_from @ RigidTransform(R, s * twist[3:])


def _fractions(motion: Motion, t: float, period_s: float, config: SupervisorConfig) -> tuple[float, float]:
    """The planned fraction of the way at t and at t + period_s (the next tick)."""
    r = config.motion_ramp_s
    return (rest_to_rest_fraction(t - motion.t0, motion.duration, r),
            rest_to_rest_fraction(t + period_s - motion.t0, motion.duration, r))


def _capped(qdot: np.ndarray, config: SupervisorConfig) -> np.ndarray:
    """``qdot`` scaled down as a whole so that no joint exceeds ``max_motion_speed_rad_s``."""
    peak = np.max(np.abs(qdot))
    return qdot * min(1.0, config.max_motion_speed_rad_s / peak) if peak > 0 else qdot


def motion_command(
    motion: Motion, q: np.ndarray, t: float, kinematics: RobotKinematics, config: SupervisorConfig,
    period_s: float,
) -> np.ndarray:
    """Joint velocities of the Supervisor's own motion at time t and joint positions q.

    A planned move (``joint_move``, ``tool_move``) commands the way it covers from t to
    the next tick ``period_s`` later, divided by the period (the feedforward of a
    command held over the period), plus ``motion_gain`` times the error to where the
    plan is at t.
    """
    n = kinematics.num_joints
    if motion.kind == "hold" or not np.all(np.isfinite(q)):
        return np.zeros(n)
    k = config.motion_gain
    if motion.kind == "probe":
        # q_ref + a sin^2(pi tau): out and back, zero velocity at both ends.
        tau = min(max((t - motion.t0) / motion.duration, 0.0), 1.0)
        offset = motion.amplitude * np.sin(np.pi * tau) ** 2
        rate = motion.amplitude * np.pi / motion.duration * np.sin(2.0 * np.pi * tau) if tau < 1.0 else 0.0
        target = motion.q_ref.copy()
        target[motion.joint] += offset
        qdot = k * (target - q)
        qdot[motion.joint] += rate
        return qdot
    if motion.kind == "dither":
        tau = 2.0 * np.pi * (t - motion.t0) / motion.duration
        offset, rate = dither_offsets(tau, motion.amplitude, n)
        return k * (motion.q_ref + offset - q) + rate * 2.0 * np.pi / motion.duration
    if motion.kind == "joint":
        if motion.q_from is None:
            qdot = k * (motion.q_ref - q)
        else:
            s_now, s_next = _fractions(motion, t, period_s, config)
            way = motion.q_ref - motion.q_from
            qdot = (s_next - s_now) / period_s * way + k * (motion.q_from + s_now * way - q)
        return _capped(qdot, config)
    if motion.kind == "tool":
        X_WF = kinematics.tool_pose(q)
        if motion.X_from is None:
            twist = k * twist_between(X_WF, RigidTransform(motion.X_target))
        else:
            s_now, s_next = _fractions(motion, t, period_s, config)
            X_from = RigidTransform(motion.X_from)
            way = twist_between(X_from, RigidTransform(motion.X_target))
            X_now = _tool_pose_along(X_from, way, s_now)
            twist = (twist_between(X_now, _tool_pose_along(X_from, way, s_next)) / period_s
                     + k * twist_between(X_WF, X_now))
        w = np.linalg.norm(twist[:3])
        if motion.max_rate > 0 and w > motion.max_rate:
            twist *= motion.max_rate / w
        # Damped near a singularity (an arm stretched out); exact elsewhere.
        J_F = kinematics.tool_jacobian(q)
        qdot = kinematics.joint_velocity_for_tool_twist(q, twist, damping=tool_motion_damping(J_F), J_F=J_F)
        if motion.X_from is not None:
            # The joint velocity held over the period that gives the twist at its middle
            # (midpoint rule, the middle reached at the capped speed): J_F at the start alone
            # leaves the way of a turn of a degree or two per period off by its square, which
            # moved the tool origin 0.045 mm a period, 0.24 mm over a 25 deg calibration turn.
            q_mid = q + _capped(qdot, config) * (period_s / 2.0)
            J_mid = kinematics.tool_jacobian(q_mid)
            qdot = kinematics.joint_velocity_for_tool_twist(q_mid, twist, damping=tool_motion_damping(J_mid), J_F=J_mid)
        return _capped(qdot, config)
    raise ValueError(f"unknown motion kind {motion.kind!r}")


def view_reach(points: np.ndarray, valid: np.ndarray, J_points: np.ndarray, image_size: tuple[int, int],
               margin_px: float) -> np.ndarray:
    """How far (rad) each joint may turn up (column 0) and down (column 1), alone, with every
    valid mark ``margin_px`` inside the image, as the image Jacobian predicts (``p + a J_j``).

    Args:
        points: (N, 2) the marks where the turn starts (px).
        valid: (N,) marks seen there.
        J_points: (2N, n) their rows of the joint-space image Jacobian (px/rad), rows [u0, v0, ...].
        image_size: (width, height).
        margin_px: how far inside the image every mark must stay.

    Returns:
        (n, 2) reaches, >= 0 (inf where no valid mark moves that way; 0 for a joint whose
        rows of a valid mark J does not know: that mark could go anywhere).
    """
    p = np.asarray(points, dtype=float)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(p), axis=1)
    J = np.asarray(J_points, dtype=float).reshape(p.shape[0], 2, -1)[ok]
    q = p[ok]
    lo = np.full(2, float(margin_px))
    hi = np.asarray(image_size, dtype=float) - float(margin_px)
    out = np.zeros((J.shape[2], 2))
    for j in range(J.shape[2]):
        for side, sign in enumerate((1.0, -1.0)):
            d = sign * J[:, :, j]
            if not np.all(np.isfinite(d)):
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                limits = np.where(d > 0, (hi - q) / d, np.where(d < 0, (q - lo) / -d, math.inf))
            out[j, side] = max(float(np.min(limits, initial=math.inf)), 0.0)
    return out


def probe_amplitudes_in_view(
    points: np.ndarray, valid: np.ndarray, J_points: np.ndarray, image_size: tuple[int, int], margin_px: float,
    wanted: float, least: float, room_up: np.ndarray, room_down: np.ndarray,
) -> np.ndarray:
    """Signed amplitude (rad) of each joint's probe, as large as ``wanted`` where the image allows.

    Per joint the side (sign) whose largest amplitude keeps every valid mark
    ``margin_px`` inside the image (:func:`view_reach`) and the joint inside its limits
    (``room_up`` / ``room_down``, rad) is larger is taken, and the amplitude is
    ``wanted`` or that largest one, whichever is smaller, but never below ``least``
    (the earlier probe's, which the marks survived) nor beyond the joint's room.

    Args:
        points, valid, J_points, image_size, margin_px: as :func:`view_reach`.
        wanted: the amplitude asked for (rad, > 0).
        least: the smallest amplitude given (rad, 0 < least <= wanted).
        room_up, room_down: (n,) how far each joint may turn up / down (rad, >= 0).

    Returns:
        (n,) amplitudes (rad), each signed by its side.
    """
    reach = view_reach(points, valid, J_points, image_size, margin_px)
    out = np.zeros(reach.shape[0])
    for j in range(reach.shape[0]):
        options = []
        for column, sign, room in ((0, 1.0, max(float(room_up[j]), 0.0)), (1, -1.0, max(float(room_down[j]), 0.0))):
            r = min(wanted, reach[j, column], room)
            options.append((r, min(max(r, least), room), sign))
        # The side that reaches farthest in view, then (ties, e.g. no room in view either way) the
        # one whose joint has room for the least amplitude.
        _, amplitude, sign = max(options, key=lambda option: (option[0], option[1]))
        out[j] = sign * amplitude
    return out


def symmetric_amplitudes_in_view(
    points: np.ndarray, valid: np.ndarray, J_points: np.ndarray, image_size: tuple[int, int], margin_px: float,
    wanted: float, room_up: np.ndarray, room_down: np.ndarray,
) -> np.ndarray:
    """The amplitude (rad, >= 0) each joint may turn by to either side, alone: ``wanted``, or
    less where a mark would come within ``margin_px`` of the image border
    (:func:`view_reach`) or the joint would leave its limits (``room_up`` / ``room_down``)
    on one side. Central differences (the REFINE goal probe) need both sides alike."""
    reach = view_reach(points, valid, J_points, image_size, margin_px)
    room = np.maximum(np.column_stack([np.asarray(room_up, dtype=float), np.asarray(room_down, dtype=float)]), 0.0)
    return np.minimum(float(wanted), np.min(np.minimum(reach, room), axis=1))
