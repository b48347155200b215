"""Supervisor: phases of a servo task, its own probe/calibration motions, and why it stopped."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from uvs.systems.ports import TypedInputPort
from uvs.systems.features import empty_features
from uvs.systems.jacobian_estimator import JacobianEstimate
from uvs.systems.robot_kinematics import RobotKinematics
from uvs.systems.trajectory_generator import PlanStatus
from uvs.systems.supervision import (
    SupervisorConfig,
    SupervisorInputs,
    SupervisorLogic,
    SupervisorState,
    SupervisorStatus,
    motion_command,
)


class Supervisor(LeafSystem):
    """Runs a servo task through teach, probe, calibrate, plan, track, settle, done/failed.

    .. pydrake_system::

        name: Supervisor
        input_ports:
        - features
        - desired_features
        - joint_state
        - jacobian
        - feature_error_rms_px
        - plan_status (ibuvs-c, ibuvs-r)
        - refined_reference (optional)
        output_ports:
        - phase
        - override_velocity
        - plan_request
        - hand_eye_term
        - hold
        - status

    Every ``period_s`` an unrestricted update advances the state machine of
    :class:`SupervisorLogic` (state kept in the Context). ``override_velocity``
    is the joint velocity of the Supervisor's own motions (probe, calibration
    rotations, returns), computed when evaluated from the current joint state,
    so it has no sampling delay. ``hand_eye_term`` is the (N, 3) x of eq. 18
    once calibrated (zeros before; NaN rows for marks the taught image lacks). ``hold`` is 1 while the arm must hold still
    in track or settle (fewer than ``min_visible_points`` marks seen, or stale
    camera frames: see :class:`SupervisorConfig`), else 0; the ServoController
    commands zero then. ``status`` is a SupervisorStatus with the phase
    history, the events and, when failed, the reason.

    Args:
        method: "ibuvs", "ibuvs-c" or "ibuvs-r".
        kinematics: the robot's own kinematic model.
        num_points: plane marks in the feature set.
        config: thresholds and timing.
        period_s: the control period.
        num_servo_points: points of the servo features (marks + rig midpoints), the
            size of the optional ``refined_reference`` input (the taught servo
            features averaged over the dither, or the taught servo features
            themselves; needed for the REFINE phase).
        dithered_reference: whether ``refined_reference`` was averaged over the
            dither (else REFINE holds still; see SupervisorLogic).
    """

    def __init__(
        self,
        method: str,
        kinematics: RobotKinematics,
        num_points: int,
        config: SupervisorConfig = SupervisorConfig(),
        period_s: float = 0.05,
        num_servo_points: int | None = None,
        dithered_reference: bool = True,
    ) -> None:
        super().__init__()
        self._logic = SupervisorLogic(method, kinematics, config, period_s, dithered_reference)
        self._kinematics = kinematics
        self._config = config
        n = kinematics.num_joints
        self._n = n
        self._num_points = num_points
        self._features = TypedInputPort(self, "features", empty_features(num_points))
        self._desired = TypedInputPort(self, "desired_features", empty_features(num_points)
        )
        self._joint_state = self.DeclareVectorInputPort("joint_state", 2 * n)
        self._jacobian = TypedInputPort(self, "jacobian", JacobianEstimate.uninitialized(num_servo_points or num_points, n)
        )
        self._error = self.DeclareVectorInputPort("feature_error_rms_px", 1)
        self._plan_status = (
            TypedInputPort(self, "plan_status", PlanStatus.none())
            if method != "ibuvs" else None
        )
        self._refined = (
            self.DeclareVectorInputPort("refined_reference", 2 * num_servo_points) if num_servo_points else None
        )
        self._state = self.DeclareAbstractState(AbstractValue.Make(self._logic.initial_state()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        state_ticket = self.abstract_state_ticket(self._state)
        self.DeclareVectorOutputPort(
            "phase", BasicVector(1), lambda c, o: o.SetFromVector([float(self._get(c).phase)]), {state_ticket}
        )
        self.DeclareVectorOutputPort(
            "override_velocity", BasicVector(n), self._calc_override,
            {state_ticket, self._joint_state.ticket(), self.time_ticket()},
        )
        self.DeclareVectorOutputPort(
            "plan_request", BasicVector(1), lambda c, o: o.SetFromVector([float(self._get(c).plan_request)]),
            {state_ticket},
        )
        self.DeclareAbstractOutputPort(
            "hand_eye_term", lambda: AbstractValue.Make(np.zeros((num_points, 3))), self._calc_hand_eye, {state_ticket}
        )
        self.DeclareVectorOutputPort(
            "hold", BasicVector(1), lambda c, o: o.SetFromVector([1.0 if self._get(c).hold else 0.0]),
            {state_ticket},
        )
        self.DeclareAbstractOutputPort(
            "status", lambda: AbstractValue.Make(self._logic.status(self._logic.initial_state())),
            lambda c, o: o.set_value(self._logic.status(self._get(c))), {state_ticket},
        )

    @property
    def logic(self) -> SupervisorLogic:
        return self._logic

    def _get(self, context) -> SupervisorState:
        return context.get_abstract_state(self._state).get_value()

    def get_status(self, context) -> SupervisorStatus:
        """The status in this system's context."""
        return self._logic.status(self._get(context))

    def _inputs(self, context) -> SupervisorInputs:
        x = np.asarray(self._joint_state.Eval(context), dtype=float)
        error = float(self._error.Eval(context)[0])
        return SupervisorInputs(
            t=float(context.get_time()),
            features=self._features.Eval(context),
            desired=self._desired.Eval(context),
            q=x[: self._n],
            v=x[self._n :],
            jacobian=self._jacobian.Eval(context),
            error_rms_px=error if math.isfinite(error) else math.inf,
            plan_status=self._plan_status.Eval(context) if self._plan_status is not None else None,
            refined_reference=(
                np.asarray(self._refined.Eval(context), dtype=float)
                if self._refined is not None and self._refined.HasValue(context)
                else None
            ),
        )

    def _update(self, context, state) -> None:
        new = self._logic.step(self._get(context), self._inputs(context))
        state.get_mutable_abstract_state(self._state).set_value(new)

    def _calc_override(self, context, output) -> None:
        st = self._get(context)
        x = np.asarray(self._joint_state.Eval(context), dtype=float)
        qdot = motion_command(st.motion, x[: self._n], float(context.get_time()), self._kinematics, self._config,
                              self._logic.period_s)
        output.SetFromVector(qdot)

    def _calc_hand_eye(self, context, output) -> None:
        x = self._get(context).hand_eye_term
        output.set_value(np.zeros((self._num_points, 3)) if x is None else x)
