"""KinematicFramePoses: ground-truth frame poses of an arm from its joint state alone."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import LeafSystem, ValueProducer


class KinematicFramePoses(LeafSystem):
    """Outputs X_W<frame> for each given frame of an arm at the joint positions it is given.

    .. pydrake_system::

        name: KinematicFramePoses
        input_ports:
        - joint_state
        output_ports:
        - X_W<suffix> (one per frame)

    The kinematic stand-in's pose sensor: the plant is not simulated (it is not in
    the Diagram), only its forward kinematics is evaluated, at q = the first n
    entries of ``joint_state`` ([q; v], 2n). Ground truth: for the ideal camera,
    metrics, logging and tests, never for the servo.

    The kinematics is evaluated once per new joint state (a cache entry holding a
    context of the plant of its own); every output reads it.

    Args:
        plant: a finalized plant holding the arm and the frames.
        arm: the arm's model instance (its positions are q).
        frames: {port_suffix: frame}, e.g. {"F": tool_frame, "C": camera_frame}.
    """

    def __init__(self, plant: MultibodyPlant, arm: ModelInstanceIndex, frames: dict) -> None:
        super().__init__()
        self._plant = plant
        self._arm = arm
        self._frames = dict(frames)
        n = plant.num_positions(arm)
        self._n = n
        self._joint_state = self.DeclareVectorInputPort("joint_state", 2 * n)
        suffixes = list(self._frames)

        def allocate() -> AbstractValue:
            return AbstractValue.Make({s: RigidTransform() for s in suffixes})

        self._poses = self.DeclareCacheEntry(
            "frame_poses", ValueProducer(allocate=allocate, calc=self._calc_poses),
            prerequisites_of_calc={self._joint_state.ticket()},
        )
        self._plant_context = plant.CreateDefaultContext()
        for suffix in suffixes:
            self.DeclareAbstractOutputPort(
                f"X_W{suffix}",
                lambda: Value(RigidTransform()),
                lambda context, output, s=suffix: output.set_value(self._poses.Eval(context)[s]),
                {self._poses.ticket()},
            )

    def poses_at(self, q: np.ndarray) -> dict[str, RigidTransform]:
        """{suffix: X_W<frame>} at joint positions q (a pure function of q)."""
        self._plant.SetPositions(self._plant_context, self._arm, np.asarray(q, dtype=float))
        return {s: frame.CalcPoseInWorld(self._plant_context) for s, frame in self._frames.items()}

    def _calc_poses(self, context, value) -> None:
        value.set_value(self.poses_at(self._joint_state.Eval(context)[: self._n]))
