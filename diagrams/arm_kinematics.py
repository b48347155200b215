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


def solve_frame_ik(
    plant: MultibodyPlant,
    frame: Frame,
    X_WF: RigidTransform,
    q_seed: np.ndarray,
    tolerance_m: float = 1e-6,
    tolerance_rad: float = 1e-6,
    what: str = "pose",
) -> np.ndarray:
    """Joint positions that put ``frame`` at ``X_WF``, nearest to ``q_seed``.

    Raises:
        UnreachablePoseError: naming ``what`` and the residual error when it fails.
    """
    ik = InverseKinematics(plant)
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
    q_sol = _polish(plant, context, frame, X_WF, result.GetSolution(q))
    plant.SetPositions(context, q_sol)
    err_m, err_rad = pose_error(X_WF, frame.CalcPoseInWorld(context))
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    within = bool(np.all(q_sol >= lower - 1e-9) and np.all(q_sol <= upper + 1e-9))
    if not result.is_success() or err_m > 10 * tolerance_m or err_rad > 10 * tolerance_rad or not within:
        raise UnreachablePoseError(
            f"{what}: the arm cannot reach it (IK {'failed' if not result.is_success() else 'residual'}: "
            f"{err_m * 1000:.3f} mm, {np.degrees(err_rad):.4f} deg)"
        )
    return q_sol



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
