"""The servo task's state machine, as pure functions (no Drake).

Phases: teach -> probe -> calibrate (IBUVS-R only) -> plan -> track -> settle ->
done, or failed with a reason at any point. The Supervisor LeafSystem calls
:meth:`SupervisorLogic.step` at every control period and
:func:`motion_command` whenever its override velocity is evaluated.

Everything here reads only what the servo may know: image features, the taught
features, joint positions and velocities, the robot's kinematic model, and the
outputs of the other servo systems.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pydrake.math import RigidTransform

from uvs.systems.camera_model import hand_eye_term, solve_tool_pose
from uvs.systems.dither import dither_offsets
from uvs.systems.features import ImageFeatures, servo_features
from uvs.systems.homography_estimator import estimate_homographies
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.vision_geometry import solve_hand_eye_term

METHODS = ("ibuvs", "ibuvs-c", "ibuvs-r")


@dataclass(frozen=True)
class SupervisorConfig:
    """Phase timing, motion and failure thresholds of a servo task.

    Attributes:
        time_limit_s: the task fails with "timeout" after this long.
        probe_step_deg: amplitude of each joint's out-and-back probe motion.
        probe_leg_s: duration of one joint's out-and-back motion.
        calibration_axes: tool-frame axes of the pure calibration rotations
            (IBUVS-R), at least two different ones: H_r_inf - I has rank 2, so one
            rotation loses x's component along its axis (20-55 px of plan error
            unless that axis happens to be the task's).
        calibration_angle_deg: the rotation aimed for about each axis.
        min_calibration_angle_deg: smaller achievable rotations fail the task.
        calibration_rate_deg_per_s: rotation speed cap during calibration.
        keep_in_view_px: calibration rotations keep every feature this far
            from the image border.
        motion_gain: 1/s, gain of the Supervisor's own point-to-point moves.
        max_motion_speed_rad_s: joint speed cap of those moves.
        rest_speed_rad_s: joints slower than this count as at rest.
        rest_joint_tol_rad, rest_pose_tol_m, rest_angle_tol_rad: how close a
            point-to-point move must end before it counts as arrived.
        move_timeout_s: a point-to-point move that takes longer fails the task.
        settle_enter_px: IBUVS switches from track to settle below this RMS error.
        converged_rms_px: settle ends (done) once the RMS feature error stays
            below this for ``settle_hold_s`` with the arm at rest.
        settle_hold_s: see above.
        settle_timeout_s: settle fails the task if it has not converged by then.
        lost_feature_steps: consecutive control steps a feature may be missing.
        left_image_px: a lost feature last seen this close to the border has
            left the image (else it is reported lost, e.g. occluded).
        diverge_factor, diverge_margin_px, diverge_s: the task fails as
            diverging when the feature error stays above
            factor * (best error so far) + margin for diverge_s.
        max_condition: condition number of the Jacobian above which it is
            taken as singular.
        replan_period_s: re-plan from the current image this often during
            track (receding horizon); 0 disables it.
        replan_min_remaining_s: do not re-plan when less than this is left.
        refine_cycles: after settling, at most this many dither cycles (REFINE)
            average the detector's pixel quantization away; 0 ends at settle.
        refine_samples: samples per dither cycle (one per control period).
        refine_amplitude_deg: amplitude of the joint dither (a pixel or two).
        refine_gain: fraction of each cycle's correction applied.
        refine_tolerance_px: REFINE ends (done) when the cycle-averaged RMS error
            is below this.
        hand_eye_source: IBUVS-R's hand-eye term x (eq. 20): "homography"
            (eq. 17-18 from the calibration rotations, the paper's way),
            "model" (from the JacobianEstimator's fitted camera model at the
            taught pose it implies; fails without one), or "auto" (the model
            when it is in use and reprojects the taught image within
            ``hand_eye_model_max_rms_px``, else the homographies).
        hand_eye_model_max_rms_px: see ``hand_eye_source``.
        plan_hold_s: hold still this long before each plan request (not a
            re-plan while tracking), so the plan's H and H_inf can average the
            frames seen at rest (FeatureAverager).
    """

    time_limit_s: float = 120.0
    probe_step_deg: float = 1.5
    probe_leg_s: float = 0.4
    calibration_axes: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    calibration_angle_deg: float = 25.0
    min_calibration_angle_deg: float = 8.0
    calibration_rate_deg_per_s: float = 30.0
    keep_in_view_px: float = 15.0
    motion_gain: float = 5.0
    max_motion_speed_rad_s: float = 0.6
    rest_speed_rad_s: float = 2e-3
    rest_joint_tol_rad: float = 5e-5
    rest_pose_tol_m: float = 2e-5
    rest_angle_tol_rad: float = 5e-5
    move_timeout_s: float = 10.0
    settle_enter_px: float = 2.0
    converged_rms_px: float = 0.15
    settle_hold_s: float = 0.5
    settle_timeout_s: float = 10.0
    lost_feature_steps: int = 3
    left_image_px: float = 15.0
    diverge_factor: float = 1.5
    diverge_margin_px: float = 10.0
    diverge_s: float = 1.5
    max_condition: float = 1e4
    replan_period_s: float = 0.0
    replan_min_remaining_s: float = 1.0
    refine_cycles: int = 5
    refine_samples: int = 16
    refine_amplitude_deg: float = 0.25
    refine_gain: float = 0.8
    refine_tolerance_px: float = 0.02
    hand_eye_source: str = "auto"
    hand_eye_model_max_rms_px: float = 3.0
    plan_hold_s: float = 0.5

    def validate(self, path: str = "SupervisorConfig") -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"{path}.{name}: {what}, got {getattr(self, name)!r}")

        need(self.time_limit_s > 0, "time_limit_s", "must be positive")
        need(0 < self.probe_step_deg <= 10, "probe_step_deg", "must be in (0, 10]")
        need(self.probe_leg_s > 0, "probe_leg_s", "must be positive")
        axes = np.array(self.calibration_axes, dtype=float).reshape(-1, 3)
        need(len(axes) >= 1 and np.all(np.linalg.norm(axes, axis=1) > 0), "calibration_axes", "need non-zero axes")
        need(0 < self.min_calibration_angle_deg <= self.calibration_angle_deg < 90, "calibration_angle_deg",
             "need 0 < min_calibration_angle_deg <= calibration_angle_deg < 90")
        need(self.calibration_rate_deg_per_s > 0, "calibration_rate_deg_per_s", "must be positive")
        need(self.motion_gain > 0, "motion_gain", "must be positive")
        need(self.max_motion_speed_rad_s > 0, "max_motion_speed_rad_s", "must be positive")
        need(self.converged_rms_px > 0, "converged_rms_px", "must be positive")
        need(self.settle_enter_px >= self.converged_rms_px, "settle_enter_px", "must be >= converged_rms_px")
        need(self.lost_feature_steps >= 1, "lost_feature_steps", "must be >= 1")
        need(self.max_condition > 1, "max_condition", "must be > 1")
        need(self.replan_period_s >= 0, "replan_period_s", "must be >= 0")
        need(self.refine_cycles >= 0, "refine_cycles", "must be >= 0")
        need(self.refine_samples >= 7, "refine_samples", "must be >= 7")
        need(0 < self.refine_amplitude_deg <= 2.0, "refine_amplitude_deg", "must be in (0, 2]")
        need(0 < self.refine_gain <= 1.0, "refine_gain", "must be in (0, 1]")
        need(self.refine_tolerance_px > 0, "refine_tolerance_px", "must be positive")
        need(self.hand_eye_source in ("auto", "model", "homography"), "hand_eye_source",
             "must be 'auto', 'model' or 'homography'")
        need(self.hand_eye_model_max_rms_px > 0, "hand_eye_model_max_rms_px", "must be positive")
        need(0 <= self.plan_hold_s <= 5.0, "plan_hold_s", "must be in [0, 5] s")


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
    with np.errstate(invalid="ignore"):
        mean = np.nanmean(errors, axis=0).reshape(-1, 2)
        rms = float(np.sqrt(np.nanmean(np.sum(mean**2, axis=1))))
        # Per coordinate, robust: a step in the window (a jump, the hold starting) does not count as noise.
        sigma = float(np.nanmedian(np.abs(np.diff(errors, axis=0)))) / (0.6745 * math.sqrt(2.0))
    if not math.isfinite(rms):
        return False, rms
    allowance = 3.0 * math.sqrt(2.0) * (sigma if math.isfinite(sigma) else 0.0) / math.sqrt(n)
    at_rest = bool(np.all(np.abs(speeds.mean(axis=0)) < rest_speed_rad_s))
    return at_rest and rms <= tolerance_px + allowance, rms


@dataclass(frozen=True)
class Motion:
    """A motion the Supervisor commands itself (probe, calibration, return).

    kind: "hold" (zero velocity), "probe" (joint ``joint`` goes out by
    ``amplitude`` and back over ``duration`` from ``t0``, around ``q_ref``),
    "joint" (move to ``q_ref``), "tool" (move the tool frame to ``X_target``,
    rotation speed capped at ``max_rate``), or "dither" (cycle of ``duration``
    around ``q_ref`` from ``t0``, see ``uvs.systems.dither``).
    """

    kind: str = "hold"
    q_ref: np.ndarray | None = None
    joint: int = -1
    t0: float = 0.0
    duration: float = 0.0
    amplitude: float = 0.0
    X_target: np.ndarray | None = None  # 4x4 homogeneous X_WF
    max_rate: float = 0.0


@dataclass(frozen=True)
class SupervisorState:
    """Everything the Supervisor remembers (kept in the Context)."""

    phase: Phase = Phase.TEACH
    phase_started: float = 0.0
    history: tuple[tuple[str, float], ...] = ()
    reason: str = ""
    step: str = ""
    step_started: float = 0.0
    index: int = 0
    q_start: np.ndarray | None = None
    y_start: ImageFeatures | None = None
    motion: Motion = field(default_factory=Motion)
    rotations: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    calibration_angles_deg: tuple[float, ...] = ()
    hand_eye_term: np.ndarray | None = None
    hand_eye_rank: int = 0
    hand_eye_source: str = ""
    plan_request: int = 0
    last_plan_time: float = math.nan
    invalid_steps: tuple[int, ...] = ()
    last_seen: np.ndarray | None = None
    best_error: float = math.inf
    diverge_since: float = math.nan
    settle_window: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    refine_cycle: int = 0
    refine_samples: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()
    refine_error_px: float = math.nan
    events: tuple[str, ...] = ()


@dataclass(frozen=True)
class SupervisorInputs:
    """One sample of everything the Supervisor reads."""

    t: float
    features: ImageFeatures
    desired: ImageFeatures
    q: np.ndarray
    v: np.ndarray
    jacobian: Any  # JacobianEstimate (J, initialized, condition_number, ...)
    error_rms_px: float  # feature error against the servo reference
    plan_status: Any = None  # PlanStatus, for the planned methods
    refined_reference: np.ndarray | None = None  # taught servo features averaged over the dither


@dataclass(frozen=True)
class SupervisorStatus:
    """Where a servo task stands: the Supervisor's (and the servo block's) ``status`` output.

    Attributes:
        phase: the phase name: "teach", "probe", "calibrate", "plan", "track",
            "settle", "refine", "done" or "failed".
        failure: why the task stopped (None unless ``phase`` is "failed").
        history: (phase name, start time in s) of every phase entered, in order.
        calibration_angles_deg: the IBUVS-R calibration rotations achieved.
        hand_eye_rank: rank of the hand-eye solution (0 before / otherwise).
        plan_requests: plans (and re-plans) requested so far.
        events: time-stamped lines of what happened ("12.30s ...").
        hand_eye_source: "model" or "homography" (IBUVS-R), "" before / otherwise.
        refine_cycles: REFINE dither cycles run.
        refine_error_px: the last cycle's dithered feature error (NaN: none).
    """

    phase: str
    failure: str | None
    history: tuple[tuple[str, float], ...]
    calibration_angles_deg: tuple[float, ...]
    hand_eye_rank: int
    plan_requests: int
    events: tuple[str, ...]
    hand_eye_source: str = ""
    refine_cycles: int = 0
    refine_error_px: float = math.nan

    @property
    def done(self) -> bool:
        """The task finished at the taught pose."""
        return self.phase == "done"

    @property
    def failed(self) -> bool:
        return self.phase == "failed"

    @property
    def stopped(self) -> bool:
        """Done or failed: the command stays zero from now on."""
        return self.phase in ("done", "failed")

    def phase_durations(self, end_time: float) -> dict[str, float]:
        """Seconds spent in each phase (a phase entered twice adds up)."""
        out: dict[str, float] = {}
        for (name, start), nxt in zip(self.history, list(self.history[1:]) + [("", end_time)]):
            out[name] = out.get(name, 0.0) + max(0.0, nxt[1] - start)
        return out


def _homogeneous(X: RigidTransform) -> np.ndarray:
    return X.GetAsMatrix4()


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
        qdot = kinematics.joint_velocity_for_tool_twist(q, twist)
        peak = np.max(np.abs(qdot))
        return qdot * min(1.0, config.max_motion_speed_rad_s / peak) if peak > 0 else qdot
    raise ValueError(f"unknown motion kind {motion.kind!r}")


def _border_margin(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    return np.min(np.stack([points[:, 0], w - points[:, 0], points[:, 1], h - points[:, 1]]), axis=0)


def _names(indices) -> str:
    return ", ".join(f"P{i}" for i in indices)


class SupervisorLogic:
    """The state machine of one servo task.

    Args:
        method: "ibuvs" (classical regulation), "ibuvs-c" (planned camera path,
            eq. 12) or "ibuvs-r" (planned tool path, eq. 20, with calibration).
        kinematics: the robot's own kinematic model.
        config: thresholds and timing.
        period_s: the control period (for step-count based checks).
    """

    def __init__(self, method: str, kinematics: RobotKinematics, config: SupervisorConfig, period_s: float) -> None:
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        config.validate()
        self.method = method
        self.kinematics = kinematics
        self.config = config
        self.period_s = float(period_s)

    # ---- helpers -------------------------------------------------------

    def _enter(self, state: SupervisorState, phase: Phase, t: float, **changes) -> SupervisorState:
        if phase == Phase.SETTLE:
            changes.setdefault("settle_window", ())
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
            state, Phase.FAILED, t, reason=reason, motion=Motion(), events=state.events + (f"{t:.2f}s failed: {reason}",)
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

    def _check_features(self, state: SupervisorState, inp: SupervisorInputs) -> tuple[SupervisorState, str]:
        """Counts missing features; returns a failure reason when one is gone for good."""
        f = inp.features
        valid = np.asarray(f.point_valid, dtype=bool)
        last = state.last_seen if state.last_seen is not None else np.full((f.num_points, 2), np.nan)
        last = np.where(valid[:, None], f.points, last)
        counts = np.array(state.invalid_steps or (0,) * f.num_points)
        counts = np.where(valid, 0, counts + 1)
        state = replace(state, invalid_steps=tuple(int(c) for c in counts), last_seen=last)
        gone = np.flatnonzero(counts >= self.config.lost_feature_steps)
        if gone.size == 0:
            return state, ""
        margin = _border_margin(last[gone], f.image_size)
        left = gone[np.nan_to_num(margin, nan=0.0) < self.config.left_image_px]
        if left.size:
            where = "; ".join(f"P{i} last at ({last[i, 0]:.0f}, {last[i, 1]:.0f})" for i in left)
            return state, f"feature left the image: {where}"
        return state, f"feature lost: {_names(gone)} (not found while inside the image: occluded or unrecognised)"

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
            state, reason = self._check_features(state, inp)
            if reason:
                return self._fail(state, t, reason)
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
        if not np.all(d.point_valid):
            return self._fail(state, inp.t, f"the taught image misses {_names(np.flatnonzero(~d.point_valid))}")
        if not np.all(f.point_valid):
            return self._fail(state, inp.t, f"the start image misses {_names(np.flatnonzero(~f.point_valid))}")
        if self.method != "ibuvs":
            est = estimate_homographies(f, d)
            if not est.quality.ok:
                return self._fail(state, inp.t, f"cannot relate the start and taught images: {est.quality.reason}")
        q0 = np.array(inp.q, dtype=float)
        state = replace(state, q_start=q0, y_start=f, last_seen=f.points.copy(),
                        invalid_steps=(0,) * f.num_points)
        return self._start_probe(self._enter(state, Phase.PROBE, inp.t), 0, inp.t)

    def _start_probe(self, state: SupervisorState, joint: int, t: float) -> SupervisorState:
        motion = Motion(
            kind="probe", q_ref=state.q_start, joint=joint, t0=t, duration=self.config.probe_leg_s,
            amplitude=np.radians(self.config.probe_step_deg),
        )
        return replace(state, index=joint, motion=motion, step="probe", step_started=t)

    def _probe(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        if state.step == "probe":
            if t - state.motion.t0 < state.motion.duration:
                return state
            if state.index + 1 < self.kinematics.num_joints:
                return self._start_probe(state, state.index + 1, t)
            return replace(state, step="return", step_started=t, motion=Motion(kind="joint", q_ref=state.q_start))
        if not self._arrived(state, inp):
            return state
        if self.method == "ibuvs-r":
            return self._enter(state, Phase.CALIBRATE, t, step="wait_jacobian", index=0, motion=Motion())
        if self.method == "ibuvs-c":
            return self._enter(state, Phase.PLAN, t, motion=Motion())
        return self._enter(state, Phase.TRACK, t, motion=Motion())

    def _rotation_plan(self, state: SupervisorState, inp: SupervisorInputs, axis: np.ndarray) -> tuple[float, float]:
        """(signed angle, predicted margin): the largest calibration rotation about ``axis``, up
        to the configured one, that keeps in view every plane mark and every rig edge seen
        at the start (an edge by its midpoint, with half its image length added to the
        margin), predicted linearly from the estimated Jacobian of the servo points."""
        cfg = self.config
        start = state.y_start
        servo = servo_features(start)
        half = np.concatenate([np.zeros(start.num_points),
                               np.linalg.norm(start.segments[:, 1] - start.segments[:, 0], axis=1) / 2.0])
        J = np.asarray(inp.jacobian.J)
        qdot = self.kinematics.joint_velocity_for_tool_twist(state.q_start, np.concatenate([axis, np.zeros(3)]))
        dy = (J @ qdot).reshape(-1, 2)[: servo.num_points]  # px per rad
        # A Jacobian of the plane marks alone predicts the marks alone.
        y0, valid, half = servo.points[: len(dy)], servo.point_valid[: len(dy)], half[: len(dy)]
        keep = valid & np.all(np.isfinite(dy), axis=1) & np.isfinite(half)
        y0, dy, half = y0[keep], dy[keep], half[keep]

        def margin(angle: float) -> float:
            return float(np.min(_border_margin(y0 + angle * dy, inp.features.image_size) - half))

        best = (0.0, -math.inf)
        for sign in (1.0, -1.0):
            reach = 0.0
            for angle in np.radians(np.linspace(0.0, cfg.calibration_angle_deg, 26))[1:]:
                if margin(sign * angle) < cfg.keep_in_view_px:
                    break
                reach = angle
            m = margin(sign * reach)
            if reach > abs(best[0]) + 1e-9 or (reach == abs(best[0]) and m > best[1]):
                best = (sign * reach, m)
        return best

    def _calibrate(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        cfg = self.config
        t = inp.t
        axes = np.array(cfg.calibration_axes, dtype=float).reshape(-1, 3)
        if state.step == "wait_jacobian":
            if not getattr(inp.jacobian, "initialized", False):
                return state
            state = replace(state, step="next", step_started=t)
        if state.step == "next":
            if state.index >= len(axes):
                return self._finish_calibration(state, inp)
            axis = axes[state.index] / np.linalg.norm(axes[state.index])
            angle, _ = self._rotation_plan(state, inp, axis)
            if abs(angle) < np.radians(cfg.min_calibration_angle_deg):
                # Even the prediction says the features would leave: try at least the minimum.
                angle = np.radians(cfg.min_calibration_angle_deg)
            X_target = self.kinematics.rotate_tool(state.q_start, axis, angle)
            motion = Motion(kind="tool", X_target=_homogeneous(X_target), max_rate=np.radians(cfg.calibration_rate_deg_per_s))
            smaller = (f" (smaller than the configured {cfg.calibration_angle_deg:g} deg: a larger one would take "
                       f"a mark or a rig edge out of view)"
                       if np.degrees(abs(angle)) < cfg.calibration_angle_deg - 1e-6 else "")
            state = self._event(state, t, f"calibration rotation {state.index}: {np.degrees(angle):+.1f} deg about "
                                          f"tool axis {np.round(axis, 3).tolist()}{smaller}")
            return replace(state, step="rotate", step_started=t, motion=motion)
        if state.step == "rotate":
            f = inp.features
            ends = f.segments[f.segment_valid].reshape(-1, 2)
            margin = float(np.min(_border_margin(np.vstack([f.points, ends]), f.image_size)))
            if margin < cfg.keep_in_view_px and state.motion.kind == "tool":
                # Stop where we are: the features must stay in view.
                here = self.kinematics.tool_pose(inp.q)
                state = self._event(state, t, f"calibration rotation {state.index} stopped early: a feature is "
                                              f"{margin:.0f} px from the border")
                state = replace(state, motion=replace(state.motion, X_target=_homogeneous(here)), step="hold_rotated")
                return state
            if not self._arrived(state, inp):
                return state
            state = replace(state, step="hold_rotated")
        if state.step == "hold_rotated":
            if not self._arrived(state, inp):
                return state
            X0 = self.kinematics.tool_pose(state.q_start)
            achieved = twist_between(X0, self.kinematics.tool_pose(inp.q))
            angle_deg = float(np.degrees(np.linalg.norm(achieved[:3])))
            if angle_deg < cfg.min_calibration_angle_deg:
                return self._fail(state, t, f"calibration rotation {state.index} reached only {angle_deg:.1f} deg "
                                            f"(< {cfg.min_calibration_angle_deg:g}) with the features in view")
            est = estimate_homographies(inp.features, state.y_start)
            if not est.quality.ok:
                return self._fail(state, t, f"calibration rotation {state.index}: {est.quality.reason}")
            state = replace(
                state,
                rotations=state.rotations + ((np.array(est.H), np.array(est.H_inf)),),
                calibration_angles_deg=state.calibration_angles_deg + (angle_deg,),
                step="return",
                step_started=t,
                motion=Motion(kind="joint", q_ref=state.q_start),
            )
            return self._event(state, t, f"calibration rotation {state.index} done: {angle_deg:.2f} deg")
        if state.step == "return":
            if not self._arrived(state, inp):
                return state
            return replace(state, step="next", index=state.index + 1, step_started=t, motion=Motion())
        raise AssertionError(f"unknown calibration step {state.step!r}")

    def _finish_calibration(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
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
        try:
            solution = solve_hand_eye_term(est0.H, state.rotations, inp.desired.points, H_inf=est0.H_inf)
        except ValueError as err:
            return self._fail(state, t, f"hand-eye term: {err}")
        state = replace(state, hand_eye_term=np.array(solution.x), hand_eye_rank=int(solution.rank),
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
        desired = servo_features(inp.desired)
        X_WF, rms, why = solve_tool_pose(model, desired.points, desired.point_valid)
        if X_WF is None:
            return None, f"taught pose: {why}"
        if not rms <= self.config.hand_eye_model_max_rms_px:
            return None, f"taught pose reprojects at {rms:.2f} px RMS (> {self.config.hand_eye_model_max_rms_px:g})"
        x = hand_eye_term(model, X_WF)[: inp.desired.num_points]
        if not np.all(np.isfinite(x)):
            return None, "a taught point is not modelled"
        return x, f"taught pose reprojects at {rms:.2f} px RMS"

    def _plan(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        status = inp.plan_status
        if state.step == "":
            return replace(state, step="hold", step_started=t, motion=Motion())
        if state.step == "hold":
            if t - state.step_started < self.config.plan_hold_s - 1e-9:
                return state
            return replace(state, step="requested", plan_request=state.plan_request + 1, step_started=t)
        if status is None:
            return self._fail(state, t, "no trajectory generator connected")
        if status.request >= state.plan_request:
            if not status.ok:
                return self._fail(state, t, f"planning failed: {status.reason}")
            if status.plan_id >= 1:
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
        state, reason = self._servo_checks(state, inp)
        if reason:
            return self._fail(state, t, reason)
        if self.method == "ibuvs":
            if inp.error_rms_px < self.config.settle_enter_px:
                return self._enter(state, Phase.SETTLE, t)
            return state
        status = inp.plan_status
        if status is not None and not status.ok and status.request >= state.plan_request:
            state = self._event(state, t, f"re-plan refused ({status.reason}); keeping the current plan")
        if status is not None and status.finished and status.request >= state.plan_request:
            return self._enter(state, Phase.SETTLE, t)
        cfg = self.config
        if (
            cfg.replan_period_s > 0
            and status is not None
            and status.active
            and t - state.last_plan_time >= cfg.replan_period_s
            and status.start_time + status.duration - t > cfg.replan_min_remaining_s
        ):
            state = self._event(state, t, f"re-plan {state.plan_request + 1} from the current image")
            return replace(state, plan_request=state.plan_request + 1, last_plan_time=t)
        return state

    def _settle(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        t = inp.t
        cfg = self.config
        state, reason = self._servo_checks(state, inp)
        if reason:
            return self._fail(state, t, reason)
        n = max(int(round(cfg.settle_hold_s / self.period_s)) + 1, 2)
        error = (servo_features(inp.features).points - servo_features(inp.desired).points).reshape(-1)
        window = (state.settle_window + ((error, np.array(inp.v, dtype=float)),))[-n:]
        state = replace(state, settle_window=window)
        rms = inp.error_rms_px
        if len(window) == n:
            settled, rms = settle_test(window, cfg.converged_rms_px, cfg.rest_speed_rad_s)
            if settled:
                if cfg.refine_cycles > 0 and inp.refined_reference is not None:
                    return self._enter(state, Phase.REFINE, t, motion=Motion(), refine_cycle=0, refine_samples=())
                return self._enter(state, Phase.DONE, t, motion=Motion())
        if t - state.phase_started > cfg.settle_timeout_s:
            return self._fail(
                state, t, f"did not settle in {cfg.settle_timeout_s:g} s: feature error {rms:.3f} px "
                          f"(tolerance {cfg.converged_rms_px:g} px)"
            )
        return state

    def _refine(self, state: SupervisorState, inp: SupervisorInputs) -> SupervisorState:
        """Dithered refinement: average the features over a known zero-mean joint motion
        (the taught reference was averaged over the same motion), correct the pose by
        J+ of the averaged error, repeat; end at rest on the last centre."""
        cfg = self.config
        t = inp.t
        period = cfg.refine_samples * self.period_s
        amplitude = np.radians(cfg.refine_amplitude_deg)
        if state.step == "":
            # One cycle to enter the orbit, then sample the next ones.
            motion = Motion(kind="dither", q_ref=np.array(inp.q, dtype=float), t0=t, duration=period,
                            amplitude=amplitude)
            return replace(state, step="enter", step_started=t, motion=motion, refine_samples=())
        m = state.motion
        if state.step == "enter":
            if t - m.t0 >= period - 1e-9:
                return replace(state, step="sample", refine_samples=())
            return state
        if state.step == "return":
            if self._arrived(state, inp):
                return self._enter(state, Phase.DONE, t, motion=Motion())
            return state
        f = servo_features(inp.features)
        sample = (np.array(inp.q, dtype=float), f.point_vector(), f.row_valid())
        samples = state.refine_samples + (sample,)
        if len(samples) < cfg.refine_samples:
            return replace(state, refine_samples=samples)
        Q = np.array([s_[0] for s_ in samples])
        Y = np.array([s_[1] for s_ in samples])
        rows = np.all([s_[2] for s_ in samples], axis=0)
        J = np.asarray(inp.jacobian.J, dtype=float)
        ref = np.asarray(inp.refined_reference, dtype=float)
        rows &= np.isfinite(ref) & np.all(np.isfinite(J), axis=1)
        # Intercept of y = y_c + J (q - centre) over the cycle: first-order exact even when
        # the arm's lag makes the executed dither differ from the commanded one.
        y_centre = Y.mean(axis=0) - J @ (Q.mean(axis=0) - m.q_ref)
        e = np.where(rows, y_centre - ref, 0.0)
        rms = float(np.sqrt(np.sum(e**2) / max(rows.sum() / 2, 1)))
        cycle = state.refine_cycle + 1
        state = self._event(state, t, f"refine cycle {cycle}: dithered feature error {rms:.4f} px")
        dq = -cfg.refine_gain * np.linalg.lstsq(J[rows], e[rows], rcond=None)[0] if rows.sum() >= 8 else 0.0 * Q[0]
        centre = m.q_ref + dq
        if rms < cfg.refine_tolerance_px or cycle >= cfg.refine_cycles:
            return replace(state, step="return", step_started=t, refine_cycle=cycle, refine_error_px=rms,
                           motion=Motion(kind="joint", q_ref=centre))
        return replace(state, refine_cycle=cycle, refine_error_px=rms, refine_samples=(),
                       motion=replace(m, q_ref=centre))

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
        )
