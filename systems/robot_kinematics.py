"""The robot's own kinematics, as the servo side may know it (no camera, no target)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FrameIndex, JacobianWrtVariable

from uvs.models import resolve_model_file

#: Degrees of freedom of a rigid body's pose: the most an image of it can constrain.
TASK_DOF = 6


def twist_between(X_WA: RigidTransform, X_WB: RigidTransform) -> np.ndarray:
    """Body twist [w; v] (expressed in A) that carries A onto B in unit time (log map, first order in v)."""
    X_AB = X_WA.inverse() @ X_WB
    aa = X_AB.rotation().ToAngleAxis()
    return np.concatenate([aa.angle() * aa.axis(), X_AB.translation()])


def _frame_names(plant: MultibodyPlant) -> list[str]:
        return sorted({plant.get_frame(FrameIndex(i)).name() for i in range(plant.num_frames())} - {""})


def _frame(plant: MultibodyPlant, name: str, what: str, source: str):
    if not plant.HasFrameNamed(name):
        raise ValueError(
            f"{what} {name!r}: {source} has no frame of that name (frames: {', '.join(_frame_names(plant))})"
        )
    return plant.GetFrameByName(name)


def _load_plant(model: str | Path, base_frame: str) -> MultibodyPlant:
    path = resolve_model_file(model)
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(path))
    base = _frame(plant, base_frame, "base_frame", f"the model {path.name}")
    plant.WeldFrames(plant.world_frame(), base)
    plant.Finalize()
    return plant


def _chain_length_m(plant: MultibodyPlant, context, base, tool) -> float:
    """Sum of the distances between successive joint origins from the base to the tool.

    Each distance is fixed by a rigid link, so the sum bounds how far the tool
    frame's origin can ever be from the base frame's (the arm's reach).
    """
    points = [tool.CalcPoseInWorld(context).translation()]
    body = tool.body()
    while body.index() != base.body().index() and body.index() != plant.world_body().index():
        joint = next((plant.get_joint(j) for j in plant.GetJointIndices() if
                      plant.get_joint(j).child_body().index() == body.index()), None)
        if joint is None:
            break
        points.append(joint.frame_on_child().CalcPoseInWorld(context).translation())
        points.append(joint.frame_on_parent().CalcPoseInWorld(context).translation())
        body = joint.parent_body()
    points.append(base.CalcPoseInWorld(context).translation())
    return float(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:])))


class RobotKinematics:
    """Forward kinematics and Jacobians of the arm's tool frame F (known to the servo).

    Built from the arm's model alone: it knows nothing of the camera mount, the
    camera or the target. Poses are those of F in the base frame B (fixed in the
    world). Any arm with n >= 6 joints: with n > 6 the tool Jacobian has a null
    space, which :meth:`null_space_velocity` uses to keep the joints centred.

    Args:
        model: the arm: a model file (shipped in uvs.models, or a path), whose
            ``base_frame`` is welded to the world; or a finalized MultibodyPlant
            (e.g. the user's own) whose positions are all the arm's joints.
        base_frame: the frame fixed to the world that poses are expressed in.
        tool_frame: the task frame F.

    Raises:
        ValueError: naming a frame the model lacks (and listing the frames it
            has), a plant that is not finalized, has positions besides the arm's,
            or an arm with fewer than 6 joints.
    """

    def __init__(
        self, model: str | Path | MultibodyPlant = "ur10e.urdf", base_frame: str = "base_link", tool_frame: str = "tool"
    ) -> None:
        if isinstance(model, MultibodyPlant):
            if not model.is_finalized():
                raise ValueError("robot_model: the MultibodyPlant must be finalized")
            if model.num_positions() != model.num_velocities():
                raise ValueError(
                    f"robot_model: the plant has {model.num_positions()} positions and {model.num_velocities()} "
                    "velocities; only an arm of 1-DOF joints (no floating bodies) is supported"
                )
            plant, source = model, "the plant"
        else:
            plant, source = _load_plant(model, base_frame), f"the model {Path(str(model)).name}"
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        self._base = _frame(plant, base_frame, "base_frame", source)
        self._tool = _frame(plant, tool_frame, "tool_frame", source)
        self.base_frame_name, self.tool_frame_name = base_frame, tool_frame
        arm_positions = plant.num_positions(self._tool.model_instance())
        if arm_positions != plant.num_positions():
            raise ValueError(
                f"robot_model: the plant has {plant.num_positions()} positions, the arm carrying {tool_frame!r} "
                f"{arm_positions}; pass a plant of the arm alone (or its model file)"
            )
        self.num_joints = plant.num_positions()
        if self.num_joints < TASK_DOF:
            raise ValueError(f"robot_model: the arm has {self.num_joints} joints; the servo needs at least {TASK_DOF}")
        if base_frame == tool_frame:
            raise ValueError(f"tool_frame {tool_frame!r}: must differ from the base_frame")
        if isinstance(model, MultibodyPlant) and self._base.body().index() not in {
            b.index() for b in plant.GetBodiesWeldedTo(plant.world_body())
        }:
            raise ValueError(f"base_frame {base_frame!r}: not fixed to the world in the plant")
        self.q_lower = plant.GetPositionLowerLimits()
        self.q_upper = plant.GetPositionUpperLimits()
        self.v_limit = plant.GetVelocityUpperLimits()
        self.reach_m = _chain_length_m(plant, self._context, self._base, self._tool)
        # The tool must be moved in all 6 directions by the joints between it and the base.
        q_mid = np.where(np.isfinite(self.q_lower + self.q_upper), (self.q_lower + self.q_upper) / 2.0, 0.0) + 0.1
        rank = int(np.linalg.matrix_rank(self.tool_jacobian(q_mid), tol=1e-6))
        if rank < TASK_DOF:
            raise ValueError(
                f"tool_frame {tool_frame!r}: the joints between base_frame {base_frame!r} and it move it in "
                f"{rank} of 6 directions; the servo needs an arm that can place it freely"
            )

    @property
    def redundancy(self) -> int:
        """Joints beyond the 6 a tool pose needs (0 for a 6-DOF arm)."""
        return self.num_joints - TASK_DOF

    def _set(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.num_joints,):
            raise ValueError(f"expected {self.num_joints} joint positions, got shape {q.shape}")
        self._plant.SetPositions(self._context, q)

    def tool_pose(self, q: np.ndarray) -> RigidTransform:
        """X_BF at joint positions q."""
        self._set(q)
        return self._plant.CalcRelativeTransform(self._context, self._base, self._tool)

    def tool_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, n) Jacobian of F's spatial velocity [w; v] w.r.t. qdot, expressed in F (body twist)."""
        self._set(q)
        return self._plant.CalcJacobianSpatialVelocity(
            self._context, JacobianWrtVariable.kQDot, self._tool, np.zeros(3), self._base, self._tool
        )

    def null_space_velocity(self, q: np.ndarray, gain: float, J_F: np.ndarray | None = None) -> np.ndarray:
        """Joint velocity that centres the joints within their limits without moving the tool.

        The gradient step -gain (q_i - mid_i) (h_min / h_i)^2 (h_i: half of joint i's
        range, h_min the smallest) projected onto the null space of the tool
        Jacobian, spanned by its n - 6 trailing right singular vectors. Zero for a
        6-DOF arm, and for joints without finite limits.

        Args:
            q: joint positions.
            gain: 1/s.
            J_F: the tool Jacobian at q, if already computed.
        """
        n = self.num_joints
        if self.redundancy <= 0 or gain <= 0.0:
            return np.zeros(n)
        J_F = self.tool_jacobian(q) if J_F is None else J_F
        _, _, Vt = np.linalg.svd(J_F)
        null = Vt[TASK_DOF:].T
        half = (self.q_upper - self.q_lower) / 2.0
        finite = np.isfinite(half) & (half > 0)
        if not finite.any():
            return np.zeros(n)
        mid = np.where(finite, (self.q_upper + self.q_lower) / 2.0, 0.0)
        weight = np.where(finite, (np.min(half[finite]) / np.where(finite, half, 1.0)) ** 2, 0.0)
        step = -float(gain) * weight * (np.asarray(q, dtype=float) - mid)
        return null @ (null.T @ step)

    def joint_velocity_for_tool_twist(
        self, q: np.ndarray, V_F: np.ndarray, damping: float = 1e-4, centring_gain: float = 0.0,
        J_F: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint velocities giving the body twist V_F = [w; v] (in F), damped near singularities.

        The least-norm solution, plus (redundant arms) ``centring_gain`` times the
        null-space centring of :meth:`null_space_velocity`. ``J_F``: the tool
        Jacobian at q when the caller has it already.
        """
        J = self.tool_jacobian(q) if J_F is None else J_F
        qdot = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(TASK_DOF), np.asarray(V_F, dtype=float))
        if centring_gain > 0.0:
            qdot = qdot + self.null_space_velocity(q, centring_gain, J)
        return qdot

    def rotate_tool(self, q: np.ndarray, axis_F: np.ndarray, angle_rad: float) -> RigidTransform:
        """The pose of F after a pure rotation about its own origin and an axis given in F."""
        axis = np.asarray(axis_F, dtype=float)
        axis = axis / np.linalg.norm(axis)
        return self.tool_pose(q) @ RigidTransform(RotationMatrix(AngleAxis(angle_rad, axis)), np.zeros(3))
