"""The joint motions the Supervisor commands itself: probe legs, calibration rotations, returns, the dither."""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform

from uvs.systems.dither import dither_offsets
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.supervisor_state import Motion, SupervisorConfig


#: Damping of the tool moves' least-squares joint velocities (rad or m) at a singularity,
#: fading to none as the tool Jacobian's smallest singular value reaches SINGULAR_SIGMA.
TOOL_MOTION_DAMPING = 0.02
SINGULAR_SIGMA = 0.05


def motion_command(
    motion: Motion, q: np.ndarray, t: float, kinematics: RobotKinematics, config: SupervisorConfig
) -> np.ndarray:
    """Joint velocities of the Supervisor's own motion at time t and joint positions q."""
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
        qdot = k * (motion.q_ref - q)
        peak = np.max(np.abs(qdot))
        return qdot * min(1.0, config.max_motion_speed_rad_s / peak) if peak > 0 else qdot
    if motion.kind == "tool":
        X_WF = kinematics.tool_pose(q)
        twist = k * twist_between(X_WF, RigidTransform(motion.X_target))
        w = np.linalg.norm(twist[:3])
        if motion.max_rate > 0 and w > motion.max_rate:
            twist *= motion.max_rate / w
        # Damped near a singularity (an arm stretched out), so that the arm slows down there
        # instead of chattering across it (the calibration then stops: stalled); exact elsewhere.
        J_F = kinematics.tool_jacobian(q)
        sigma_min = float(np.linalg.svd(J_F, compute_uv=False)[-1])
        damping = 1e-4
        if sigma_min < SINGULAR_SIGMA:
            damping = max(damping, TOOL_MOTION_DAMPING * math.sqrt(1.0 - (sigma_min / SINGULAR_SIGMA) ** 2))
        qdot = kinematics.joint_velocity_for_tool_twist(q, twist, damping=damping, J_F=J_F)
        peak = np.max(np.abs(qdot))
        return qdot * min(1.0, config.max_motion_speed_rad_s / peak) if peak > 0 else qdot
    raise ValueError(f"unknown motion kind {motion.kind!r}")
