"""FramePoseSensor: ground-truth world poses of named plant frames."""

from __future__ import annotations

from pydrake.common.value import Value
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem


class FramePoseSensor(LeafSystem):
    """Outputs X_W<frame> for each given frame of a plant, from its ``body_poses``.

    .. pydrake_system::

        name: FramePoseSensor
        input_ports:
        - body_poses
        output_ports:
        - X_W<suffix> (one per frame)

    Ground truth: for metrics, logging and tests only, never for the servo.

    Input ``body_poses`` (the plant's body_poses output); one abstract
    RigidTransform output per frame, named ``X_W<port_suffix>``.

    Args:
        plant: the finalized plant whose body_poses are connected.
        frames: {port_suffix: frame}, e.g. {"F": tool_frame, "C": camera_frame}.
    """

    def __init__(self, plant: MultibodyPlant, frames: dict) -> None:
        super().__init__()
        self._body_poses = self.DeclareAbstractInputPort(
            "body_poses", Value[list[RigidTransform]]([RigidTransform()] * plant.num_bodies())
        )
        for suffix, frame in frames.items():
            body_index = int(frame.body().index())
            X_BF = frame.GetFixedPoseInBodyFrame()
            self.DeclareAbstractOutputPort(
                f"X_W{suffix}",
                lambda: Value(RigidTransform()),
                lambda context, output, i=body_index, X_BF=X_BF: output.set_value(
                    self._body_poses.Eval(context)[i] @ X_BF
                ),
            )
