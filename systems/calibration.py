"""CALIBRATE (IBUVS-R; IBUVS-C too): the pure tool rotations for the hand-eye term of eq. 20, and that term.

IBUVS-C makes the same rotations (``SupervisorConfig.model_rotations``): not for a
hand-eye term, which it does not need, but as samples for the camera model that gives
its Jacobian and its H_inf; it then plans.

A mix-in of :class:`~uvs.systems.supervision.SupervisorLogic` (it uses the logic's
``_event``, ``_fail``, ``_enter``, ``_arrived``, ``_returned``, ``_probe_again`` and ``period_s``).
For each configured tool axis the largest rotation up to ``calibration_angle_deg`` (``noisy_calibration_angle_deg``
after a repeated probe: noisy features) that keeps every mark and rig
edge in view (predicted from the estimated Jacobian) and every joint inside its
limits (the rotation's joint path, from the arm's kinematics) is made, about another
tool axis when the configured one cannot turn ``min_calibration_angle_deg``; the
homographies of image 0 -> image r are kept, and the arm returns. When no axis can
turn that far safely and the hand-eye term may come from the camera model, the
remaining rotations are skipped (an event says so). The hand-eye term x then comes
from the fitted camera model's taught pose, or from the rotations' homographies
(eq. 17-18, least squares over >= 2 axes).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform

from uvs.systems.camera_model import hand_eye_term, solve_marks_pose
from uvs.systems.features import servo_features
from uvs.systems.homography_estimator import estimate_homographies
from uvs.systems.immutable import replace
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import twist_between
from uvs.systems.supervisor_motion import hold_joints, hold_tool, joint_move, tool_move
from uvs.systems.supervisor_state import Motion, SupervisorInputs, SupervisorState, _border_margin
from uvs.systems.vision_geometry import solve_hand_eye_term


#: Calibration rotations keep every joint this far inside its limits (rad, ~2 deg).
JOINT_LIMIT_MARGIN_RAD = math.radians(2.0)

#: Tool axes tried when a configured calibration axis cannot turn far enough.
_CANDIDATE_AXES = tuple(
    np.array(a, dtype=float) / np.linalg.norm(a)
    for a in ((0, 0, 1), (1, 0, 0), (0, 1, 0), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1))
)


class CalibrationPhase:
    """The CALIBRATE phase of the Supervisor's state machine."""

    def _rotation_plan(self, state: SupervisorState, inp: SupervisorInputs, axis: np.ndarray) -> tuple[float, float]:
        """(signed angle, predicted margin): the largest calibration rotation about ``axis``, up
        to the configured one, that keeps in view every plane mark and every rig edge seen
        at the start (an edge by its midpoint, with half its image length added to the
        margin), predicted linearly from the estimated Jacobian of the servo points, and
        keeps every joint ``JOINT_LIMIT_MARGIN_RAD`` inside its limits and the arm able to
        make it (the joint path of the pure rotation integrated with the arm's own
        kinematics; near a singularity it falls behind)."""
        cfg = self.config
        start = state.y_start
        servo = servo_features(start)
        half = np.concatenate([np.zeros(start.num_points),
                               np.linalg.norm(start.segments[:, 1] - start.segments[:, 0], axis=1) / 2.0])
        J = np.asarray(inp.jacobian.J)
        twist = np.concatenate([axis, np.zeros(3)])
        qdot = self.kinematics.joint_velocity_for_tool_twist(state.q_start, twist)
        dy = (J @ qdot).reshape(-1, 2)[: servo.num_points]  # px per rad
        # A Jacobian of the plane marks alone predicts the marks alone.
        y0, valid, half = servo.points[: len(dy)], servo.point_valid[: len(dy)], half[: len(dy)]
        keep = valid & np.all(np.isfinite(dy), axis=1) & np.isfinite(half)
        y0, dy, half = y0[keep], dy[keep], half[keep]
        k = self.kinematics
        lower, upper = k.q_lower + JOINT_LIMIT_MARGIN_RAD, k.q_upper - JOINT_LIMIT_MARGIN_RAD

        def margin(angle: float) -> float:
            return float(np.min(_border_margin(y0 + angle * dy, inp.features.image_size) - half))

        best = (0.0, -math.inf)
        angles = np.radians(np.linspace(0.0, self._aimed_angle_deg(state), 26))
        floor = self._view_floor(state)
        X0 = k.tool_pose(state.q_start)
        for sign in (1.0, -1.0):
            reach = 0.0
            q = np.array(state.q_start, dtype=float)
            for previous, angle in zip(angles[:-1], angles[1:]):
                if margin(sign * angle) < floor:
                    break
                q = q + k.joint_velocity_for_tool_twist(q, sign * twist) * (angle - previous)
                if np.any(q < lower) or np.any(q > upper):
                    break
                # Near a singularity (an arm stretched out) the joints cannot turn the tool:
                # the rotation the joint path actually makes falls behind the one asked for.
                achieved = twist_between(X0, k.tool_pose(q))
                if abs(float(achieved[:3] @ twist[:3]) - sign * angle) > 0.1 * angle + math.radians(0.5):
                    break
                reach = angle
            m = margin(sign * reach)
            if reach > abs(best[0]) + 1e-9 or (reach == abs(best[0]) and m > best[1]):
                best = (sign * reach, m)
        return best

    def _aimed_angle_deg(self, state: SupervisorState) -> float:
        """The rotation aimed for about each axis: ``noisy_calibration_angle_deg`` when the
        probe was repeated (the features are noisy, or the model could not be fitted to the
        first probe), else ``calibration_angle_deg``."""
        cfg = self.config
        return cfg.noisy_calibration_angle_deg if state.probe_repeated else cfg.calibration_angle_deg

    @property
    def _hand_eye_needed(self) -> bool:
        """IBUVS-R's rotations give its hand-eye term; IBUVS-C's (under noise) are only samples
        for its camera model: no homographies, no term, and a rotation it cannot make is skipped."""
        return self.method == "ibuvs-r"

    def _view_floor(self, state: SupervisorState) -> float:
        """How close to the border a feature may come while rotating: ``keep_in_view_px``,
        or 2 px less than the start view's own margin when that is already smaller
        (a start near the border may still turn its features inwards)."""
        start = state.y_start
        ends = start.segments[start.segment_valid].reshape(-1, 2)
        start_margin = float(np.min(_border_margin(np.vstack([start.points[start.point_valid], ends]),
                                                   start.image_size)))
        return max(min(self.config.keep_in_view_px, start_margin - 2.0), 1.0)

    def _calibration_axis(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[np.ndarray, float, str]:
        """(axis, signed angle, why) of the next calibration rotation.

        The configured axis when its largest safe rotation (view and joint limits,
        :meth:`_rotation_plan`) reaches ``min_calibration_angle_deg``; otherwise the
        candidate tool axis (x, y, z and their diagonals) with the largest safe
        rotation among those at least 30 deg away from the axes already used (any
        two distinct axes serve the hand-eye term), said in ``why``.
        """
        cfg = self.config
        axes = np.array(cfg.calibration_axes, dtype=float).reshape(-1, 3)
        axis = axes[state.index] / np.linalg.norm(axes[state.index])
        used = [np.asarray(a, dtype=float) for a in state.calibration_axes_used]

        def distinct(candidate: np.ndarray) -> bool:
            return all(abs(float(candidate @ u)) <= math.cos(math.radians(30.0)) for u in used)

        minimum = np.radians(cfg.min_calibration_angle_deg)
        angle = self._rotation_plan(state, inp, axis)[0] if distinct(axis) else 0.0
        if abs(angle) >= minimum - 1e-9:
            return axis, angle, ""
        best = (axis, angle)
        for candidate in _CANDIDATE_AXES:
            if not distinct(candidate):
                continue
            a, _ = self._rotation_plan(state, inp, candidate)
            if abs(a) > abs(best[1]) + 1e-9:
                best = (candidate, a)
        if best[0] is axis:
            return axis, angle, ""
        why = ("it is the axis of an earlier rotation" if not distinct(axis) else
               f"there at most {np.degrees(abs(angle)):.1f} deg keep every feature in view and every joint inside "
               "its limits")
        return best[0], best[1], f" instead of {np.round(axis, 3).tolist()} ({why})"

    def _calibrate(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        cfg = self.config
        t = inp.t
        axes = np.array(cfg.calibration_axes, dtype=float).reshape(-1, 3)
        if state.step == "wait_jacobian":
            # The estimate that reflects the probe shows two ticks after PROBE ends (the
            # estimator sees the phase change one tick late, and its fit one tick later
            # still): before the first probe's that is what `initialized` waits for; after a
            # repeated probe the estimator is still initialised from the first one.
            if not getattr(inp.jacobian, "initialized", False) or t - state.phase_started < 1.5 * self.period_s:
                return state
            again = self._probe_again(state, inp)
            if again is not None:
                return again
            state = replace(state, step="next", step_started=t)
        if state.step == "next":
            if state.index >= len(axes):
                return self._finish_calibration(state, inp)
            axis, angle, instead = self._calibration_axis(state, inp)
            if abs(angle) < np.radians(cfg.min_calibration_angle_deg) - 1e-9 and not self._hand_eye_needed:
                state = self._event(
                    state, t, f"calibration rotation {state.index} skipped: no tool axis turns "
                              f"{cfg.min_calibration_angle_deg:g} deg keeping every feature in view and every joint "
                              f"inside its limits")
                return self._finish_calibration(state, inp)
            if (abs(angle) < np.radians(cfg.min_calibration_angle_deg) - 1e-9 and cfg.hand_eye_source != "homography"
                    and getattr(inp.jacobian, "model", None) is not None):
                # No rotation is safe here; the camera model (fitted to the probe and the
                # rotations made so far) gives the hand-eye term without it.
                state = self._event(
                    state, t, f"calibration rotation {state.index} skipped: no tool axis turns "
                              f"{cfg.min_calibration_angle_deg:g} deg keeping every feature in view and every joint "
                              f"inside its limits; the hand-eye term comes from the camera model")
                return self._finish_calibration(state, inp)
            if abs(angle) < np.radians(cfg.min_calibration_angle_deg):
                # Even the prediction says the features would leave: try at least the minimum.
                angle = np.radians(cfg.min_calibration_angle_deg)
            X_target = self.kinematics.rotate_tool(state.q_start, axis, angle)
            motion = tool_move(inp.q, X_target, t, np.radians(cfg.calibration_rate_deg_per_s), self.kinematics, cfg)
            aimed = self._aimed_angle_deg(state)
            after = " after the repeated probe" if state.probe_repeated else ""
            smaller = ""
            if np.degrees(abs(angle)) < aimed - 1e-6:
                smaller = (f" (smaller than the {aimed:g} deg aimed for{after}: a larger one would take "
                           f"a mark or a rig edge out of view or a joint past its limit)")
            elif after:
                smaller = f" ({aimed:g} deg: the probe was repeated)"
            state = self._event(state, t, f"calibration rotation {state.index}: {np.degrees(angle):+.1f} deg about "
                                          f"tool axis {np.round(axis, 3).tolist()}{instead}{smaller}")
            return replace(state, step="rotate", step_started=t, motion=motion,
                           calibration_axes_used=state.calibration_axes_used + (tuple(float(v) for v in axis),))
        if state.step == "rotate":
            f = inp.features
            ends = f.segments[f.segment_valid].reshape(-1, 2)
            margin = float(np.min(_border_margin(np.vstack([f.points, ends]), f.image_size)))
            k = self.kinematics
            # At a limit and moved towards it (a start near a limit may turn away from it).
            pinned = np.flatnonzero(((inp.q <= k.q_lower + JOINT_LIMIT_MARGIN_RAD / 2) & (inp.q < state.q_start))
                                    | ((inp.q >= k.q_upper - JOINT_LIMIT_MARGIN_RAD / 2) & (inp.q > state.q_start)))
            floor = self._view_floor(state)
            # At rest within 1 % of the turn (and 1 mm) is the end of the move, as well as
            # the point-to-point tolerance: an arm that stops short of it (near a
            # singularity, where the damped command falls below the rest speed) still
            # ends the move; the angle reached is what counts (measured below).
            at_rest = self._at_rest(inp)
            X_here = k.tool_pose(inp.q)
            X_target = RigidTransform(state.motion.X_target)
            turn = np.linalg.norm(twist_between(k.tool_pose(state.q_start), X_target)[:3])
            left = twist_between(X_here, X_target)
            there = self._arrived(state, inp) or (
                at_rest and np.linalg.norm(left[:3]) <= 0.01 * turn and np.linalg.norm(left[3:]) <= 1e-3)  # 1 mm
            # At rest short of that for a second, or still not there at half the move timeout
            # (creeping near a stretched-out arm): the arm cannot go on (a singularity).
            stalled = t - state.step_started > 1.0 and at_rest and not there
            blocked = bool(margin < floor or pinned.size or stalled)
            creeping = not blocked and t - state.step_started > 0.5 * cfg.move_timeout_s and not there
            if state.motion.kind == "tool" and (blocked or creeping):
                # Stop where we are: the features stay in view, the joints inside their limits.
                why = (f"a feature is {margin:.0f} px from the border" if margin < floor
                       else f"joint {', '.join(str(j) for j in pinned)} at its limit" if pinned.size
                       else "the arm stopped short of it (near a singularity)" if stalled
                       else f"the arm is not there after {0.5 * cfg.move_timeout_s:g} s (near a singularity)")
                state = self._event(state, t, f"calibration rotation {state.index} stopped early: {why}")
                if creeping:
                    # Hold the joints where they are (a tool-space hold near a singularity creeps on),
                    # with a move timeout of its own.
                    return replace(state, motion=hold_joints(inp.q),
                                   step="hold_rotated", step_started=t)
                return replace(state, motion=hold_tool(X_here, state.motion.max_rate), step="hold_rotated")
            if not there:
                return state
            state = replace(state, motion=hold_tool(X_here, state.motion.max_rate), step="hold_rotated")
        if state.step == "hold_rotated":
            if not self._arrived(state, inp):
                return state
            X0 = self.kinematics.tool_pose(state.q_start)
            achieved = twist_between(X0, self.kinematics.tool_pose(inp.q))
            angle_deg = float(np.degrees(np.linalg.norm(achieved[:3])))
            rotations = state.rotations
            if self._hand_eye_needed:
                if angle_deg < cfg.min_calibration_angle_deg - 0.05:
                    if cfg.hand_eye_source != "homography" and getattr(inp.jacobian, "model", None) is not None:
                        state = self._event(
                            state, t, f"calibration rotation {state.index} reached only {angle_deg:.1f} deg "
                                      f"(< {cfg.min_calibration_angle_deg:g}); the hand-eye term comes from the camera model")
                        return self._finish_calibration(state, inp)
                    return self._fail(state, t, f"calibration rotation {state.index} reached only {angle_deg:.1f} deg "
                                                f"(< {cfg.min_calibration_angle_deg:g}) with the features in view")
                est = estimate_homographies(inp.features, state.y_start)
                if not est.quality.ok:
                    return self._fail(state, t, f"calibration rotation {state.index}: {est.quality.reason}")
                rotations = rotations + ((np.array(est.H), np.array(est.H_inf)),)
            state = replace(
                state,
                rotations=rotations,
                calibration_angles_deg=state.calibration_angles_deg + (angle_deg,),
                step="return",
                step_started=t,
                motion=joint_move(inp.q, state.q_start, t, cfg),
            )
            return self._event(state, t, f"calibration rotation {state.index} done: {angle_deg:.2f} deg")
        if state.step == "return":
            if not self._returned(state, inp):
                return state
            return replace(state, step="next", index=state.index + 1, step_started=t, motion=Motion())
        raise AssertionError(f"unknown calibration step {state.step!r}")

    def _finish_calibration(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        if not self._hand_eye_needed:
            state = self._event(state, t, f"calibration rotations done ({len(state.calibration_angles_deg)}): "
                                          f"samples for the camera model (IBUVS-C needs no hand-eye term)")
            return self._enter(state, Phase.PLAN, t, motion=Motion())
        est0 = estimate_homographies(inp.features, inp.desired)
        if not est0.quality.ok:
            return self._fail(state, t, f"after calibration: {est0.quality.reason}")
        source = self.config.hand_eye_source
        if source != "homography":
            x, why = self._model_hand_eye_term(inp)
            if x is not None:
                state = replace(state, hand_eye_term=x, hand_eye_rank=3, hand_eye_source="model")
                state = self._event(state, t, f"hand-eye term from the camera model ({why})")
                return self._enter(state, Phase.PLAN, t, motion=Motion())
            if source == "model":
                return self._fail(state, t, f"hand-eye term: {why}")
            state = self._event(state, t, f"camera model not used for the hand-eye term: {why}")
        # Per mark of the taught image; one it lacks (hidden there) has none and is not planned.
        seen = np.flatnonzero(inp.desired.point_valid & np.all(np.isfinite(inp.desired.points), axis=1))
        try:
            solution = solve_hand_eye_term(est0.H, state.rotations, inp.desired.points[seen], H_inf=est0.H_inf)
        except ValueError as err:
            return self._fail(state, t, f"hand-eye term: {err}")
        x = np.full((inp.desired.num_points, 3), np.nan)
        x[seen] = solution.x
        state = replace(state, hand_eye_term=x, hand_eye_rank=int(solution.rank),
                        hand_eye_source="homography")
        state = self._event(state, t, f"hand-eye term from {len(state.rotations)} rotations (rank {solution.rank})")
        return self._enter(state, Phase.PLAN, t, motion=Motion())

    def _model_hand_eye_term(self, inp: SupervisorInputs) -> tuple[np.ndarray | None, str]:
        """x of eq. 20 from the estimator's camera model, or (None, why not).

        The calibration homographies carry the detector's noise through a
        small rotation; the model is fitted to every sample of the probe and
        the calibration at once, and its taught pose follows from the taught
        image: x_i = K R_CF p_FCo / z_i, the hand-eye offset seen in pixels
        over point i's depth z_i at the taught pose.
        """
        model = getattr(inp.jacobian, "model", None)
        if model is None:
            status = getattr(inp.jacobian, "model_status", "")
            return None, status or "the Jacobian estimator has no camera model"
        X_WF, rms, why = solve_marks_pose(model, inp.desired, self.config.hand_eye_model_max_rms_px, "taught pose")
        if X_WF is None:
            return None, why
        x = hand_eye_term(model, X_WF)[: inp.desired.num_points]
        goal = np.asarray(inp.desired.point_valid, dtype=bool)
        if not np.all(np.isfinite(x[goal])):
            return None, "a taught point is not modelled"
        x[~goal] = np.nan  # a mark the taught image lacks has no goal, and no term
        return x, f"taught pose reprojects at {rms:.2f} px RMS"
