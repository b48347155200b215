"""Inverse kinematics on the robot's own model (the robot's kinematics are known)."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable
from pydrake.solvers import Solve


class UnreachablePoseError(ValueError):
    """No joint configuration within the limits puts the frame at the pose."""


def pose_error(X_AB: RigidTransform, X_AC: RigidTransform) -> tuple[float, float]:
    """(translation error m, rotation error rad) between two poses."""
    X_BC = X_AB.inverse() @ X_AC
    return float(np.linalg.norm(X_BC.translation())), float(
        abs(X_BC.rotation().ToAngleAxis().angle())
    )


def _solve(plant, frame, X_WF, q_seed, tolerance_m, tolerance_rad, with_joint_limits: bool) -> tuple[bool, np.ndarray]:
    ik = InverseKinematics(plant, with_joint_limits=with_joint_limits)
    q = ik.q()
    ik.AddPositionConstraint(
        frame, np.zeros(3), plant.world_frame(), X_WF.translation() - tolerance_m, X_WF.translation() + tolerance_m
    )
    ik.AddOrientationConstraint(frame, RotationMatrix(), plant.world_frame(), X_WF.rotation(), tolerance_rad)
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(len(q_seed)), q_seed, q)
    prog.SetInitialGuess(q, q_seed)
    result = Solve(prog)
    context = plant.CreateDefaultContext()
    return result.is_success(), _polish(plant, context, frame, X_WF, result.GetSolution(q))


def _residual(plant, frame, X_WF, q) -> tuple[float, float]:
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    return pose_error(X_WF, frame.CalcPoseInWorld(context))


def solve_frame_ik(
    plant: MultibodyPlant,
    frame: Frame,
    X_WF: RigidTransform,
    q_seed: np.ndarray,
    tolerance_m: float = 1e-6,
    tolerance_rad: float = 1e-6,
    what: str = "pose",
) -> np.ndarray:
    """Joint positions that put ``frame`` at ``X_WF``, nearest to ``q_seed``, within the joint limits.

    When no solution within the limits is found, the pose is solved without them: a
    joint that only needs a turn of 2 pi to come within its limits is wrapped (a
    revolute joint's angle is periodic); otherwise the error names the joints that
    would pass their limits.

    Raises:
        UnreachablePoseError: naming ``what`` and the cause (the joints past their
            limits, or the residual pose error when the pose is out of reach).
    """
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()

    def ok(success: bool, q: np.ndarray) -> bool:
        err_m, err_rad = _residual(plant, frame, X_WF, q)
        return success and err_m <= 10 * tolerance_m and err_rad <= 10 * tolerance_rad

    def within(q: np.ndarray) -> bool:
        return bool(np.all(q >= lower - 1e-9) and np.all(q <= upper + 1e-9))

    success, q_sol = _solve(plant, frame, X_WF, q_seed, tolerance_m, tolerance_rad, True)
    if ok(success, q_sol) and within(q_sol):
        return q_sol
    free_ok, q_free = _solve(plant, frame, X_WF, q_seed, tolerance_m, tolerance_rad, False)
    if not ok(free_ok, q_free):
        err_m, err_rad = _residual(plant, frame, X_WF, q_free)
        raise UnreachablePoseError(
            f"{what}: out of the arm's reach (closest IK solution {err_m * 1000:.3f} mm, "
            f"{np.degrees(err_rad):.4f} deg off)"
        )
    # Wrap joints by whole turns into their limits where that is possible.
    with np.errstate(invalid="ignore"):
        turns = np.where(q_free > upper, np.floor((upper - q_free) / (2 * np.pi)),
                         np.where(q_free < lower, np.ceil((lower - q_free) / (2 * np.pi)), 0.0))
    q_wrapped = q_free + 2 * np.pi * np.where(np.isfinite(turns), turns, 0.0)
    if within(q_wrapped) and ok(True, q_wrapped):
        return q_wrapped
    names = {plant.get_joint(j).position_start(): plant.get_joint(j).name() for j in plant.GetJointIndices()
             if plant.get_joint(j).num_positions() == 1}
    past = [
        f"joint {i} ({names.get(i, '?')}) would pass its limit ({np.degrees(q_wrapped[i]):+.1f} deg, limits "
        f"[{np.degrees(lower[i]):+.1f}, {np.degrees(upper[i]):+.1f}] deg)"
        for i in np.flatnonzero((q_wrapped < lower - 1e-9) | (q_wrapped > upper + 1e-9))
    ]
    raise UnreachablePoseError(f"{what}: the arm cannot reach it: " + "; ".join(past))



def _polish(plant: MultibodyPlant, context, frame: Frame, X_WF: RigidTransform, q: np.ndarray) -> np.ndarray:
    """Gauss-Newton steps on the frame's pose error, from within the IK tolerance to ~1e-12."""
    for _ in range(8):
        plant.SetPositions(context, q)
        X_WFq = frame.CalcPoseInWorld(context)
        R_err = X_WF.rotation() @ X_WFq.rotation().inverse()
        aa = R_err.ToAngleAxis()
        twist = np.concatenate([aa.angle() * aa.axis(), X_WF.translation() - X_WFq.translation()])
        if np.linalg.norm(twist) < 1e-13:
            break
        J = plant.CalcJacobianSpatialVelocity(
            context, JacobianWrtVariable.kQDot, frame, np.zeros(3), plant.world_frame(), plant.world_frame()
        )
        q = q + np.linalg.lstsq(J, twist, rcond=None)[0]
    return q
