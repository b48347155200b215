"""The robot's own kinematics, as the servo side may know it (no camera, no target)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable

from uvs.models import model_path


def twist_between(X_WA: RigidTransform, X_WB: RigidTransform) -> np.ndarray:
    """Body twist [w; v] (expressed in A) that carries A onto B in unit time (log map, first order in v)."""
    X_AB = X_WA.inverse() @ X_WB
    aa = X_AB.rotation().ToAngleAxis()
    return np.concatenate([aa.angle() * aa.axis(), X_AB.translation()])


class RobotKinematics:
    """Forward kinematics and Jacobians of the arm's tool frame F (known to the servo).

    Built from the arm's model file alone: it knows nothing of the camera mount,
    the camera or the target.

    Args:
        model: the arm model (a file in uvs.models or a path).
        base_frame: the frame welded to the world.
        tool_frame: the task frame F.
    """

    def __init__(self, model: str = "ur10e.urdf", base_frame: str = "base_link", tool_frame: str = "tool") -> None:
        path = Path(model) if Path(model).is_file() else model_path(model)
        self._plant = MultibodyPlant(0.0)
        (instance,) = Parser(self._plant).AddModels(str(path))
        self._plant.WeldFrames(self._plant.world_frame(), self._plant.GetFrameByName(base_frame, instance))
        self._plant.Finalize()
        self._context = self._plant.CreateDefaultContext()
        self._tool = self._plant.GetFrameByName(tool_frame, instance)
        self.num_joints = self._plant.num_positions()
        self.q_lower = self._plant.GetPositionLowerLimits()
        self.q_upper = self._plant.GetPositionUpperLimits()
        self.v_limit = self._plant.GetVelocityUpperLimits()

    def _set(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.num_joints,):
            raise ValueError(f"expected {self.num_joints} joint positions, got shape {q.shape}")
        self._plant.SetPositions(self._context, q)

    def tool_pose(self, q: np.ndarray) -> RigidTransform:
        """X_WF at joint positions q."""
        self._set(q)
        return self._tool.CalcPoseInWorld(self._context)

    def tool_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, n) Jacobian of F's spatial velocity [w; v] w.r.t. qdot, expressed in F (body twist)."""
        self._set(q)
        return self._plant.CalcJacobianSpatialVelocity(
            self._context, JacobianWrtVariable.kQDot, self._tool, np.zeros(3), self._plant.world_frame(), self._tool
        )

    def joint_velocity_for_tool_twist(self, q: np.ndarray, V_F: np.ndarray, damping: float = 1e-4) -> np.ndarray:
        """Joint velocities giving the body twist V_F = [w; v] (in F), damped near singularities."""
        J = self.tool_jacobian(q)
        return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), np.asarray(V_F, dtype=float))

    def rotate_tool(self, q: np.ndarray, axis_F: np.ndarray, angle_rad: float) -> RigidTransform:
        """The pose of F after a pure rotation about its own origin and an axis given in F."""
        from pydrake.common.eigen_geometry import AngleAxis

        axis = np.asarray(axis_F, dtype=float)
        axis = axis / np.linalg.norm(axis)
        return self.tool_pose(q) @ RigidTransform(RotationMatrix(AngleAxis(angle_rad, axis)), np.zeros(3))
