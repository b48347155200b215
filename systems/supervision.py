"""The servo task's state machine, as pure functions (no Drake).

Phases: teach -> probe -> calibrate (IBUVS-R only) -> plan -> track -> settle ->
refine -> done, or failed with a reason at any point. The Supervisor LeafSystem
calls :meth:`SupervisorLogic.step` at every control period and
:func:`motion_command` whenever its override velocity is evaluated. The
calibration (``calibration``) and the refinement (``refinement``) live in modules
of their own; the data the machine keeps in ``supervisor_state``.

Everything here reads only what the servo may know: image features, the taught
features, joint positions and velocities, the robot's kinematic model, and the
outputs of the other servo systems.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from pydrake.math import RigidTransform

from uvs.systems.calibration import CalibrationPhase
from uvs.systems.features import same_frame, servo_features
from uvs.systems.homography_estimator import estimate_homographies
from uvs.systems.immutable import replace
from uvs.systems.phase import Phase
from uvs.systems.refinement import RefinePhase
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.supervisor_motion import joint_move, motion_command, probe_amplitudes_in_view
from uvs.systems.supervisor_state import (
    METHODS,
    Motion,
    SupervisorConfig,
    SupervisorInputs,
    SupervisorState,
    SupervisorStatus,
    _border_margin,
)

__all__ = [
    "METHODS", "Motion", "SupervisorConfig", "SupervisorInputs", "SupervisorLogic", "SupervisorState",
    "SupervisorStatus", "motion_command", "probe_amplitudes_in_view", "settle_test",
]


def settle_test(
    window: tuple[tuple[np.ndarray, np.ndarray], ...], tolerance_px: float, rest_speed_rad_s: float
) -> tuple[bool, float]:
    """Whether the servo has settled over a window of (feature error, joint velocity) samples.

    Settled: the arm is at rest on average (|mean joint velocity| below
    ``rest_speed_rad_s``) and the RMS of the window-mean feature error is within
    ``tolerance_px`` plus three standard errors of that mean. The feature noise is
    estimated from the median successive difference (a slow convergence trend
    hardly enters, a step not at all), so noise-free features are held to the
    tolerance itself and noisy ones are not asked for what averaging n frames
    cannot give.

    Returns:
        (settled, RMS of the mean error in px).
    """
    errors = np.array([e for e, _ in window], dtype=float)
    speeds = np.array([v for _, v in window], dtype=float)
    n = errors.shape[0]
    if n < 2:
        return False, math.nan
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a mark not seen in the whole window (NaN column)
        mean = np.nanmean(errors, axis=0).reshape(-1, 2)
        rms = float(np.sqrt(np.nanmean(np.sum(mean**2, axis=1))))
        # Per coordinate, robust: a step in the window (a jump, the hold starting) does not count as noise.
        sigma = float(np.nanmedian(np.abs(np.diff(errors, axis=0)))) / (0.6745 * math.sqrt(2.0))
    if not math.isfinite(rms):
        return False, rms
    allowance = 3.0 * math.sqrt(2.0) * (sigma if math.isfinite(sigma) else 0.0) / math.sqrt(n)
    at_rest = bool(np.all(np.abs(speeds.mean(axis=0)) < rest_speed_rad_s))
    return at_rest and rms <= tolerance_px + allowance, rms


SETTLE_PROGRESS = 0.8
"""SETTLE's window error must fall below this fraction of its best so far to count as progress."""


def _names(indices) -> str:
    return ", ".join(f"P{i}" for i in indices)


def taught_marks_problem(point_valid: np.ndarray, min_visible_points: int) -> str:
    """Why the taught image's plane marks cannot set the task's goal ("" when they can).

    Every mark seen serves; a taught image that lacks marks (hidden or cut at
    the taught pose) serves when it keeps ``min_visible_points`` of them (and at
    least 4, for the homography): the task goes on without the others, as it
    does with a mark lost while tracking.
    """
    valid = np.asarray(point_valid, dtype=bool)
    need = max(4, int(min_visible_points))
    if valid.size < 4:
        return f"has {valid.size} plane marks; the servo needs at least 4"
    if not valid.all() and valid.sum() < need:
        return f"misses {_names(np.flatnonzero(~valid))} (only {int(valid.sum())} marks seen; the servo needs {need})"
    return ""


#: Phases that go on with a mark missing (as long as min_visible_points are seen).
_GO_ON_PHASES = (Phase.TRACK, Phase.SETTLE, Phase.REFINE)
#: Phases where the servo law drives the arm, which may hold still (too few marks, stale frames).
_HOLD_PHASES = (Phase.TRACK, Phase.SETTLE)
#: The hold while a re-plan comes into effect (two control ticks: the request, then the plan).
_AWAIT_PLAN = "waiting for the new plan"


class SupervisorLogic(CalibrationPhase, RefinePhase):
    """The state machine of one servo task.

    Args:
        method: "ibuvs" (classical regulation), "ibuvs-c" (planned camera path,
            eq. 12) or "ibuvs-r" (planned tool path, eq. 20, with calibration).
        kinematics: the robot's own kinematic model.
        config: thresholds and timing.
        period_s: the control period (for step-count based checks).
        dithered_reference: the REFINE reference is the taught image averaged over
            the dither (True), or one taught image (False: REFINE holds still, see
            :class:`~uvs.systems.refinement.RefinePhase`).
    """

    def __init__(self, method: str, kinematics: RobotKinematics, config: SupervisorConfig, period_s: float,
                 dithered_reference: bool = True) -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        self.method = method
        self.kinematics = kinematics
        self.config = config
        self.period_s = float(period_s)
        self.dithered_reference = bool(dithered_reference)

    # ---- helpers -------------------------------------------------------

    def _enter(self, state: SupervisorState, phase: Phase, t: float, **changes) -> SupervisorState:
        if phase == Phase.SETTLE:
            changes.setdefault("settle_window", ())
            changes.setdefault("settle_best_px", math.inf)
            changes.setdefault("settle_progress_t", t)
        return replace(
            state,
            phase=phase,
            phase_started=t,
            history=state.history + ((phase.name.lower(), t),),
            step=changes.pop("step", ""),
            step_started=t,
            **changes,
        )

    def _fail(self, state: SupervisorState, t: float, reason: str) -> SupervisorState:
        return self._enter(
            state, Phase.FAILED, t, reason=reason, motion=Motion(), hold="", hold_since=math.nan,
            events=state.events + (f"{t:.2f}s failed: {reason}",),
        )

    def _event(self, state: SupervisorState, t: float, text: str) -> SupervisorState:
        return replace(state, events=state.events + (f"{t:.2f}s {text}",))

    def _at_rest(self, inp: SupervisorInputs) -> bool:
        return bool(np.all(np.abs(inp.v) < self.config.rest_speed_rad_s))

    def _arrived(self, state: SupervisorState, inp: SupervisorInputs) -> bool:
        m = state.motion
        if not self._at_rest(inp):
            return False
        if m.kind == "joint":
            return bool(np.all(np.abs(m.q_ref - inp.q) < self.config.rest_joint_tol_rad))
        if m.kind == "tool":
            twist = twist_between(self.kinematics.tool_pose(inp.q), RigidTransform(m.X_target))
            return bool(
                np.linalg.norm(twist[3:]) < self.config.rest_pose_tol_m
                and np.linalg.norm(twist[:3]) < self.config.rest_angle_tol_rad
            )
        return True

    def _returned(self, state: SupervisorState, inp: SupervisorInputs) -> bool:
        """A joint move back to the start pose is done: at rest within ``return_tol_rad``."""
        m = state.motion
        return bool(self._at_rest(inp) and np.all(np.abs(m.q_ref - inp.q) <= self.config.return_tol_rad))

    def _check_features(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[SupervisorState, str, str]:
        """Counts missing features: (state, failure reason when one is gone for good, why to hold still)."""
        f = inp.features
        # Only the marks with a goal count: one the taught image lacks plays no part.
        goal = np.asarray(inp.desired.point_valid, dtype=bool)
        valid = np.asarray(f.point_valid, dtype=bool) & goal
        last = state.last_seen if state.last_seen is not None else np.full((f.num_points, 2), np.nan)
        last = np.where(valid[:, None], f.points, last)
        counts = np.array(state.invalid_steps or (0,) * f.num_points)
        back = np.flatnonzero(valid & (counts >= self.config.lost_feature_steps))
        counts = np.where(valid | ~goal, 0, counts + 1)
        state = replace(state, invalid_steps=tuple(int(c) for c in counts), last_seen=last)
        if back.size and state.phase in _GO_ON_PHASES:
            state = self._event(state, inp.t, f"{_names(back)} seen again ({int(valid.sum())} marks seen)")
        # Rig edges: none is needed to go on (H_inf is estimated at rest), but losing one is said.
        seg_valid = np.asarray(f.segment_valid, dtype=bool)
        seg_counts = np.array(state.edge_invalid_steps or (0,) * f.num_segments)
        lost_before = seg_counts >= self.config.lost_feature_steps
        seg_counts = np.where(seg_valid, 0, seg_counts + 1)
        lost_now = seg_counts >= self.config.lost_feature_steps
        state = replace(state, edge_invalid_steps=tuple(int(c) for c in seg_counts))
        if np.any(lost_now & ~lost_before):
            state = self._event(state, inp.t, f"rig edge(s) {', '.join(f'E{i}' for i in np.flatnonzero(lost_now & ~lost_before))} "
                                              f"not seen ({int(seg_valid.sum())} of {f.num_segments} seen)")
        if np.any(lost_before & seg_valid):
            state = self._event(state, inp.t, f"rig edge(s) {', '.join(f'E{i}' for i in np.flatnonzero(lost_before & seg_valid))} "
                                              "seen again")
        gone = np.flatnonzero(counts >= self.config.lost_feature_steps)
        cfg = self.config
        if gone.size == 0:
            return replace(state, few_marks_since=math.nan), "", ""
        seen = int(valid.sum())
        if seen >= cfg.min_visible_points and state.phase in _GO_ON_PHASES:
            # Enough marks left: the servo goes on with them (each one's rows are masked).
            newly = gone[counts[gone] == cfg.lost_feature_steps]
            if newly.size:
                state = self._event(state, inp.t, f"{_names(newly)} not seen: going on with {seen} marks")
            return replace(state, few_marks_since=math.nan), "", ""
        margin = _border_margin(last[gone], f.image_size)
        left = gone[np.nan_to_num(margin, nan=0.0) < cfg.left_image_px]
        if left.size:
            where = "; ".join(f"P{i} last at ({last[i, 0]:.0f}, {last[i, 1]:.0f})" for i in left)
            return state, f"feature left the image: {where}", ""
        if state.phase in _HOLD_PHASES:
            # Too few to servo on, but they may come back (an occlusion): hold still and wait.
            since = state.few_marks_since if math.isfinite(state.few_marks_since) else inp.t
            state = replace(state, few_marks_since=since)
            if inp.t - since >= cfg.lost_hold_s - 1e-9:
                return state, (f"features lost: {_names(gone)} (only {seen} marks seen for {inp.t - since:.1f} s; "
                               f"the servo needs {cfg.min_visible_points})"), ""
            return state, "", f"only {seen} marks seen ({_names(gone)} not seen)"
        return state, f"feature lost: {_names(gone)} (not found while inside the image: occluded or unrecognised)", ""

    def _predicted_motion_px(self, inp: SupervisorInputs, q0: np.ndarray | None) -> float:
        """The largest image motion of a feature the Jacobian predicts for the joints' move from q0."""
        jac = inp.jacobian
        if q0 is None or not getattr(jac, "initialized", False):
            return 0.0
        with np.errstate(invalid="ignore"):
            d = (np.asarray(jac.J, dtype=float) @ (np.asarray(inp.q, dtype=float) - q0)).reshape(-1, 2)
        norm = np.hypot(d[:, 0], d[:, 1])
        norm = norm[np.isfinite(norm)]
        return float(norm.max()) if norm.size else 0.0

    def _check_frames(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[SupervisorState, str, str]:
        """Stale camera frames: (state, failure reason, why to hold still)."""
        cfg, t, f = self.config, inp.t, inp.features
        if not np.any(f.point_valid):
            return state, "", ""  # nothing seen (occluded): not a frozen camera; the marks' own rule acts
        if not same_frame(f, state.frame):
            if state.stale_said:
                state = self._event(state, t, f"a new camera frame after {t - state.frame_time:.2f} s")
            return replace(state, frame=f, frame_q=np.array(inp.q, dtype=float), frame_time=t, stale_said=False), "", ""
        moved = self._predicted_motion_px(inp, state.frame_q)
        if not moved > cfg.frozen_motion_px:
            return replace(state, frame_time=t), "", ""  # a still arm sees the same image
        age = t - state.frame_time
        if age >= cfg.max_frozen_s - 1e-9:
            return state, (f"camera frozen: no new frame for {age:.2f} s while the arm moved "
                           f"({moved:.1f} px of image motion predicted)"), ""
        if age >= cfg.frame_timeout_s - 1e-9:
            if not state.stale_said:
                state = replace(self._event(state, t, f"no new camera frame for {age:.2f} s while the arm moved "
                                                      f"({moved:.1f} px of image motion predicted)"), stale_said=True)
            return state, "", f"no new camera frame for {age:.2f} s"
        return state, "", ""

    def _replan(self, state: SupervisorState, t: float, why: str, hold: bool = False) -> SupervisorState:
        """Requests a plan from the current image; with ``hold``, the arm holds still until it is in
        effect (the old plan's reference, run on or left behind, must not drive the arm meanwhile)."""
        state = self._event(state, t, f"re-plan {state.plan_request + 1} from the current image ({why})")
        state = replace(state, plan_request=state.plan_request + 1, last_plan_time=t)
        return replace(state, hold=_AWAIT_PLAN, hold_since=t) if hold else state

    def _update_hold(self, state: SupervisorState, inp: SupervisorInputs, why: str) -> SupervisorState:
        """Starts or ends holding still (tracking, settling); a track resumes with a re-plan."""
        t = inp.t
        if state.phase not in _HOLD_PHASES:
            why = ""
        if not why and state.hold == _AWAIT_PLAN:
            return state  # _track ends it when the new plan is in effect
        if why and state.hold in ("", _AWAIT_PLAN):
            return replace(self._event(state, t, f"holding still: {why}"), hold=why, hold_since=t)
        if not why and state.hold:
            held = t - state.hold_since
            state = self._event(state, t, f"resuming after holding still for {held:.2f} s")
            state = replace(state, hold="", hold_since=math.nan, best_error=math.inf, diverge_since=math.nan,
                            settle_window=())
            if state.phase == Phase.SETTLE:  # the settle timeout does not count the hold
                state = replace(state, phase_started=state.phase_started + held,
                                settle_progress_t=state.settle_progress_t + held)
            if state.phase == Phase.TRACK and self.method != "ibuvs":
                state = self._replan(state, t, "the plan went on while the arm held still", hold=True)
        return state

    def _check_servo(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[SupervisorState, str]:
        """Jacobian conditioning and divergence while the servo law drives the arm."""
        cfg = self.config
        jac = inp.jacobian
        if getattr(jac, "initialized", False) and not (jac.condition_number < cfg.max_condition):
            return state, f"Jacobian singular (condition number {jac.condition_number:.3g} > {cfg.max_condition:g})"
        e = inp.error_rms_px
        if not math.isfinite(e):
            return state, ""
        best = min(state.best_error, e)
        if e > cfg.diverge_factor * best + cfg.diverge_margin_px:
            since = state.diverge_since if math.isfinite(state.diverge_since) else inp.t
            if inp.t - since >= cfg.diverge_s:
                return replace(state, best_error=best, diverge_since=since), (
                    f"diverging: feature error {e:.1f} px against a best of {best:.1f} px for {inp.t - since:.1f} s"
                )
            return replace(state, best_error=best, diverge_since=since), ""
        return replace(state, best_error=best, diverge_since=math.nan), ""

    def _check_joint_limits(self, inp: SupervisorInputs) -> str:
        k = self.kinematics
        at = np.flatnonzero((inp.q <= k.q_lower + 1e-4) | (inp.q >= k.q_upper - 1e-4))
        return f"joint limit reached: joint {', '.join(str(i) for i in at)}" if at.size else ""

    # ---- the machine ---------------------------------------------------

    def initial_state(self) -> SupervisorState:
        return SupervisorState(history=(("teach", 0.0),))

    def step(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        """The state after one control period."""
        t = inp.t
        if state.phase.stopped:
            return state
        if t - (state.history[0][1] if state.history else 0.0) > self.config.time_limit_s:
            return self._fail(state, t, f"timeout after {self.config.time_limit_s:g} s in {state.phase.name.lower()}")
        if state.phase != Phase.TEACH:
            state, reason, few = self._check_features(state, inp)
            if reason:
                return self._fail(state, t, reason)
            state, reason, stale = self._check_frames(state, inp)
            if reason:
                return self._fail(state, t, reason)
            state = self._update_hold(state, inp, few or stale)
            if state.motion.kind in ("joint", "tool") and t - state.step_started > self.config.move_timeout_s:
                return self._fail(state, t, f"{state.phase.name.lower()} move did not arrive in "
                                             f"{self.config.move_timeout_s:g} s")
        handler = {
            Phase.TEACH: self._teach,
            Phase.PROBE: self._probe,
            Phase.CALIBRATE: self._calibrate,
            Phase.PLAN: self._plan,
            Phase.TRACK: self._track,
            Phase.SETTLE: self._settle,
            Phase.REFINE: self._refine,
        }[state.phase]
        return handler(state, inp)

    def _teach(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        d, f = inp.desired, inp.features
        taught = np.asarray(d.point_valid, dtype=bool)
        problem = taught_marks_problem(taught, self.config.min_visible_points)
        if problem:
            return self._fail(state, inp.t, f"the taught image {problem}")
        missing = taught & ~np.asarray(f.point_valid, dtype=bool)
        if missing.any():
            return self._fail(state, inp.t, f"the start image misses {_names(np.flatnonzero(missing))}")
        if not taught.all():
            # A mark the taught image lacks (hidden or cut there) has no goal: the task goes on without it.
            state = self._event(state, inp.t, f"{_names(np.flatnonzero(~taught))} not seen in the taught image: "
                                              f"the task goes on with {int(taught.sum())} marks")
        if self.method != "ibuvs":
            est = estimate_homographies(f, d)
            if not est.quality.ok:
                return self._fail(state, inp.t, f"cannot relate the start and taught images: {est.quality.reason}")
        q0 = np.array(inp.q, dtype=float)
        state = replace(state, q_start=q0, y_start=f, last_seen=f.points.copy(),
                        invalid_steps=(0,) * f.num_points)
        return self._start_probe(self._enter(state, Phase.PROBE, inp.t), 0, inp.t)

    def _start_probe(self, state: SupervisorState, joint: int, t: float) -> SupervisorState:
        if state.probe_amplitudes:
            amplitude = state.probe_amplitudes[joint]  # a repeated probe: sized to keep the marks in view
        else:
            # Out and back towards the side with room: a joint near its upper limit probes downwards.
            amplitude = math.radians(self.config.probe_step_deg * state.probe_scale)
            k = self.kinematics
            room_up = k.q_upper[joint] - state.q_start[joint]
            room_down = state.q_start[joint] - k.q_lower[joint]
            if room_up < amplitude and room_down > room_up:
                amplitude = -amplitude
        # A repeated (larger) probe stretches its legs to keep the Supervisor's speed cap
        # (the sin^2 out-and-back peaks at pi a / leg); the first one keeps probe_leg_s.
        leg = self.config.probe_leg_s
        if state.probe_repeated:
            leg = max(leg, math.pi * abs(amplitude) / self.config.max_motion_speed_rad_s)
        motion = Motion(
            kind="probe", q_ref=state.q_start, joint=joint, t0=t, duration=leg, amplitude=amplitude,
        )
        return replace(state, index=joint, motion=motion, step="probe", step_started=t)

    def _probe_again(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState | None:
        """The probe repeated at the largest amplitude (PROBE again, the arm is back at its
        start), once, when its camera model reprojects the probe's samples worse than
        ``probe_noise_px`` (detector noise: the larger the probe, the smaller the error of
        the model's weak directions), or when the model could not be fitted to them at all
        (J then comes from the probe's samples alone: under noise a poor J, measured to
        leave a random start crawling from re-plan to re-plan until the time limit); None
        otherwise."""
        cfg = self.config
        if state.probe_repeated or cfg.probe_noise_px <= 0:
            return None
        jacobian = inp.jacobian
        rms = float(getattr(jacobian, "model_rms_px", math.nan))
        largest = cfg.probe_max_step_deg / cfg.probe_step_deg
        if getattr(jacobian, "method", "") == "model" and getattr(jacobian, "source", "") not in ("", "model"):
            # Not initialised, or fitted and refused: J is the fallback's, from the probe alone.
            what = "could not be initialised" if getattr(jacobian, "model_fits", 0) == 0 else "was refused"
            scale, why = largest, f"its camera model {what} ({jacobian.model_status})"
        elif rms > cfg.probe_noise_px:
            scale = largest
            why = f"its camera model reprojects at {rms:.2f} px, above probe_noise_px {cfg.probe_noise_px:g} (detector noise)"
        else:
            return None
        if scale <= 1.0:
            return None
        # Each joint's larger probe keeps the marks in view, as the first probe's J predicts
        # (the largest one turned a start's mark out of the image at 1.0 px of noise).
        k, f, q0 = self.kinematics, state.y_start, state.q_start
        J = np.asarray(jacobian.J, dtype=float)[: 2 * f.num_points].copy()
        known = np.asarray(getattr(jacobian, "row_valid", np.ones(len(J), dtype=bool)), dtype=bool)[: len(J)]
        J[~known] = np.nan  # rows the probe did not estimate: no prediction for those marks
        amplitudes = probe_amplitudes_in_view(
            f.points, f.point_valid, J, f.image_size,
            cfg.left_image_px, math.radians(cfg.probe_step_deg * scale), math.radians(cfg.probe_step_deg),
            k.q_upper - q0, q0 - k.q_lower,
        )
        degrees = np.degrees(np.abs(amplitudes))
        lo, hi = degrees.min(), degrees.max()
        size = f"{hi:.1f} deg" if hi - lo < 0.05 else f"{lo:.1f}-{hi:.1f} deg (in view; asked {cfg.probe_step_deg * scale:.1f})"
        state = self._event(state, inp.t, f"probe repeated at {size}: {why}")
        state = self._enter(state, Phase.PROBE, inp.t, probe_scale=scale, probe_amplitudes=tuple(float(a) for a in amplitudes))
        return self._start_probe(state, 0, inp.t)

    def _probe(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        if state.step == "probe":
            if t - state.motion.t0 < state.motion.duration:
                return state
            if state.index + 1 < self.kinematics.num_joints:
                return self._start_probe(state, state.index + 1, t)
            return replace(state, step="return", step_started=t, motion=joint_move(inp.q, state.q_start, t, self.config))
        if not self._returned(state, inp):
            return state
        if self.method == "ibuvs-r":
            return self._enter(state, Phase.CALIBRATE, t, step="wait_jacobian", index=0, motion=Motion())
        if self.method == "ibuvs-c":
            rotations = self.config.model_rotations
            if rotations == "always" or (rotations == "noisy" and state.probe_repeated):
                # IBUVS-C's camera model gets the calibration rotations too, as samples (see
                # SupervisorConfig.model_rotations).
                return self._enter(state, Phase.CALIBRATE, t, step="wait_jacobian", index=0, motion=Motion())
            return self._enter(state, Phase.PLAN, t, motion=Motion())
        return self._enter(state, Phase.TRACK, t, motion=Motion())

    def _plan(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        status = inp.plan_status
        if state.step == "":
            return replace(state, step="hold", step_started=t, motion=Motion())
        if state.step == "hold":
            if t - state.step_started < self.config.plan_hold_s - 1e-9:
                return state
            # IBUVS-C's first plan (IBUVS-R checked before its calibration rotations: its model
            # has the rotations' samples now, and a probe repeated here would discard them).
            again = self._probe_again(state, inp) if self.method == "ibuvs-c" and state.plan_request == 0 else None
            if again is not None:
                return again
            return replace(state, step="requested", plan_request=state.plan_request + 1, step_started=t)
        if status is None:
            return self._fail(state, t, "no trajectory generator connected")
        if status.request >= state.plan_request:
            if not status.ok:
                return self._fail(state, t, f"planning failed: {status.reason}")
            if status.plan_id >= 1:
                kind = getattr(status, "kind", "")
                if kind:
                    detail = (f"visibility (rotation lag {getattr(status, 'rotation_lag', 0.0):+.2f}, "
                              f"turn {getattr(status, 'turn_deg', 0.0):.1f} deg off the geodesic, "
                              f"retreat {status.retreat:.2f} of the depth; predicted margin "
                              f"{status.view_margin_px:.0f} px, the shortest path's {status.shortest_margin_px:.0f} px)"
                              if kind == "visibility" else f"shortest (predicted margin {status.view_margin_px:.0f} px)")
                    speed = float(getattr(status, "image_speed_px_per_s", math.nan))
                    if math.isfinite(speed):
                        noise = float(getattr(status, "feature_noise_px", math.nan))
                        measured = f"features measured {noise:.2f} px" if math.isfinite(noise) else "noise not measured"
                        detail += f", {status.duration:.2f} s at {speed:g} px/s ({measured})"
                    state = self._event(state, t, f"plan {status.plan_id}: {detail}")
                return self._enter(state, Phase.TRACK, t, last_plan_time=t, best_error=math.inf,
                                   diverge_since=math.nan)
        return state

    def _servo_checks(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[SupervisorState, str]:
        reason = self._check_joint_limits(inp)
        if reason:
            return state, reason
        return self._check_servo(state, inp)

    def _track(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        status = inp.plan_status
        if state.hold == _AWAIT_PLAN and (status is None or status.request >= state.plan_request):
            state = replace(state, hold="", hold_since=math.nan, best_error=math.inf, diverge_since=math.nan)
        if state.hold:
            return state  # the plan's time runs on; resuming re-plans
        state, reason = self._servo_checks(state, inp)
        if reason:
            return self._fail(state, t, reason)
        if self.method == "ibuvs":
            if inp.error_rms_px < self.config.settle_enter_px:
                return self._enter(state, Phase.SETTLE, t)
            return state
        answered = status is not None and status.request >= state.plan_request  # the last request is in
        if answered and not status.ok and state.refusal_said < state.plan_request:
            state = replace(self._event(state, t, f"re-plan refused ({status.reason}); keeping the current plan"),
                            refusal_said=state.plan_request)
        cfg = self.config
        if (
            cfg.replan_error_px > 0
            and answered
            and status.ok  # after a refusal the current plan goes on (no request every interval)
            and inp.error_rms_px > cfg.replan_error_px
            and not t - state.last_plan_time < cfg.replan_min_interval_s
        ):
            # Off the plan (a push, a slip): a new plan from where the arm is beats catching up.
            return self._replan(state, t, f"{inp.error_rms_px:.1f} px off the plan", hold=True)
        if (
            cfg.replan_border_px > 0
            and answered
            and status.active
            and not t - state.last_plan_time < cfg.replan_min_interval_s
        ):
            f, d = inp.features, inp.desired
            valid = np.flatnonzero(np.asarray(f.point_valid, dtype=bool) & np.asarray(d.point_valid, dtype=bool))
            margin = _border_margin(f.points[valid], f.image_size)
            taught = _border_margin(d.points[valid], d.image_size)
            predicted = status.view_margin_px if math.isfinite(status.view_margin_px) else math.inf
            # Near the border, and nearer than the plan predicted and than it is at the taught
            # pose (a taught mark at the border stays there; a plan that kept it there is kept).
            near = valid[(margin < cfg.replan_border_px) & (margin < taught - 1.0) & (margin < predicted - 1.0)]
            if near.size:
                # Predicted to stay in view, found near the border: a plan from here keeps it in.
                worst = int(valid[np.argmin(margin)])
                return self._replan(state, t, f"{_names(near)} nearer the image border than "
                                              f"{cfg.replan_border_px:g} px (P{worst} at {float(np.min(margin)):.1f} px)",
                                    hold=True)
        if answered and status.finished:
            return self._enter(state, Phase.SETTLE, t)
        if (
            cfg.replan_period_s > 0
            and status is not None
            and status.active
            and t - state.last_plan_time >= cfg.replan_period_s
            and status.start_time + status.duration - t > cfg.replan_min_remaining_s
        ):
            return self._replan(state, t, f"every {cfg.replan_period_s:g} s")
        return state

    def _settle(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        cfg = self.config
        if state.hold:
            return state  # the settle timeout waits too (resuming moves its start on)
        state, reason = self._servo_checks(state, inp)
        if reason:
            return self._fail(state, t, reason)
        n = max(int(round(cfg.settle_hold_s / self.period_s)) + 1, 2)
        error = servo_features(inp.features).point_vector() - servo_features(inp.desired).point_vector()
        window = (state.settle_window + ((error, np.array(inp.v, dtype=float)),))[-n:]
        state = replace(state, settle_window=window)
        rms = inp.error_rms_px
        if len(window) == n:
            settled, rms = settle_test(window, cfg.converged_rms_px, cfg.rest_speed_rad_s)
            if not math.isfinite(state.settle_best_px):  # the first window: the clock runs from SETTLE's start
                state = replace(state, settle_best_px=rms)
            elif rms < SETTLE_PROGRESS * state.settle_best_px:  # still converging (under noise, slowly)
                state = replace(state, settle_best_px=rms, settle_progress_t=t)
            if settled:
                if cfg.refine_cycles > 0 and inp.refined_reference is not None:
                    return self._enter(state, Phase.REFINE, t, motion=Motion(), refine_cycle=0, refine_samples=(),
                                       refine_goals=())
                why = ("refine_cycles is 0" if cfg.refine_cycles <= 0
                       else "no refined reference is connected")
                state = self._event(state, t, f"settled at {rms:.3f} px; REFINE skipped ({why})")
                return self._enter(state, Phase.DONE, t, motion=Motion())
        if t - state.settle_progress_t > cfg.settle_timeout_s:
            return self._fail(
                state, t, f"did not settle: no progress for {cfg.settle_timeout_s:g} s (feature error {rms:.3f} px, "
                          f"tolerance {cfg.converged_rms_px:g} px, {t - state.phase_started:.1f} s in settle)"
            )
        return state

    def status(self, state: SupervisorState) -> SupervisorStatus:
        return SupervisorStatus(
            phase=state.phase.name.lower(),
            failure=state.reason if state.phase == Phase.FAILED else None,
            history=state.history,
            calibration_angles_deg=state.calibration_angles_deg,
            hand_eye_rank=state.hand_eye_rank,
            hand_eye_source=state.hand_eye_source,
            plan_requests=state.plan_request,
            events=state.events,
            refine_cycles=state.refine_cycle,
            refine_error_px=state.refine_error_px,
            hold=state.hold,
        )
