"""What the Supervisor is configured with, remembers, reads and reports (plain data, no Drake)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uvs.systems.immutable import Immutable

from uvs.systems.features import ImageFeatures
from uvs.systems.phase import Phase

METHODS = ("ibuvs", "ibuvs-c", "ibuvs-r")

#: ``SupervisorConfig.model_rotations``: when IBUVS-C makes the calibration rotations.
MODEL_ROTATIONS = ("always", "noisy", "never")


@dataclass(frozen=True)
class SupervisorConfig:
    """Phase timing, motion and failure thresholds of a servo task.

    Attributes:
        time_limit_s: the task fails with "timeout" after this long.
        probe_step_deg: amplitude of each joint's out-and-back probe motion.
        probe_leg_s: duration of one joint's out-and-back motion.
        probe_noise_px: the probe's camera model (method "model") reprojects
            its own samples at about the detector's noise; above this RMS the
            probe is repeated once (before calibrating or planning) at
            ``probe_max_step_deg``: the model's weak directions (a tilt against a
            sideways shift, which the image barely sees) are what bow the planned
            frame off its line under noise, and a larger probe reduces their
            error. Measured at 0.5 px (ideal camera): the model J's error along
            the two weakest directions of the true J, 56-62 % after a 3.7 deg
            probe, 33-35 % after a 6 deg one (Case I IBUVS-C); planned-frame paths
            <= 1.05 x their line on 13 -> 21 of 24 (Case I/II, both methods, 6
            noise seeds; median 1.044 -> 1.028) against the earlier amplitude
            RMS / ``probe_noise_px`` (3.7 deg at 0.61 px). Any RMS above it repeats
            the probe at the largest amplitude (a lower ``probe_max_step_deg``
            limits it, e.g. for a camera whose lens distortion the pinhole model
            leaves above it without noise). A model that could not be initialised
            from the probe, or whose fit to it was refused (J then comes from the
            probe's samples alone), repeats it at ``probe_max_step_deg``, with or
            without noise.
            Each joint's repeated probe turns to the side, and at most by the
            amount, that the first probe's J predicts keeps every plane mark
            ``left_image_px`` inside the image (never less than the first
            probe). Noise-free probes whose model fits reproject far below it
            (exact features: 0.000 px) and are not repeated. 0 disables both.
        probe_max_step_deg: the repeated probe's largest amplitude.
        calibration_axes: tool-frame axes of the pure calibration rotations
            (IBUVS-R), at least two different ones: H_r_inf - I has rank 2, so one
            rotation loses x's component along its axis (20-55 px of plan error
            unless that axis happens to be the task's).
        calibration_angle_deg: the rotation aimed for about each axis.
        noisy_calibration_angle_deg: ... instead, when the probe was repeated (its
            camera model reprojected above ``probe_noise_px``, or could not be
            fitted): under detector noise the model that gives IBUVS-R's Jacobian
            and hand-eye term is fitted to these rotations, and 25 deg leave its
            camera offset and focal length poorly apart (at 0.5 px its camera
            offset was 10-60 mm off at the plan on Case I / II). 40 deg: on Case I /
            II at 0.5 px (8 noise seeds each, ideal camera, dynamic arm) the tool's
            largest distance from its line fell from 15.4 to 8.3 mm (median) and
            its path from 1.038 / 1.092 to 1.026 / 1.073 x the line (median / max).
            Clean features keep ``calibration_angle_deg`` (and its time).
        model_rotations: when IBUVS-C makes the calibration rotations too, as
            samples for the camera model behind its Jacobian and its H_inf (it needs no
            hand-eye term); without them that model has the probe's small joint motions
            alone. "always" (the default): after every probe, at
            ``calibration_angle_deg`` (``noisy_calibration_angle_deg`` after a repeated
            probe). Rendered, noise-free, on six random starts of the README's domain
            the camera's path went 1.0027 -> 1.0004, 1.0103 -> 1.0034, 1.0423 -> 1.0136,
            1.0008 -> 0.9987 and 1.0058 -> 1.0054 x its line, and on the sixth no axis
            could turn with the marks in view (1.0247 both ways): the probe alone left
            the model's H_inf 2-5 px off there. It costs ~5 simulated s; exact features
            (fast mode) have an exact model either way. "noisy": only after a repeated
            probe (noisy features: on Case I / II at 0.5 px, 8 noise seeds each, ideal
            camera, dynamic arm, the camera's largest distance from its line fell from
            18.8 to 12.2 mm, median, and its path from 1.035 / 1.073 to 1.030 / 1.053 x
            the line, median / max). "never": IBUVS-C never calibrates.
        min_calibration_angle_deg: smaller achievable rotations fail the task.
        calibration_rate_deg_per_s: rotation speed cap during calibration.
        keep_in_view_px: calibration rotations keep every feature this far
            from the image border.
        motion_gain: 1/s, gain of the Supervisor's own point-to-point moves: each
            follows a planned rest-to-rest profile (``motion_ramp_s``) with its
            velocity fed forward, and this gain pulls the arm onto it.
        max_motion_speed_rad_s: joint speed cap of those moves.
        motion_ramp_s: the Supervisor's point-to-point moves (calibration
            rotations, returns to the start pose, REFINE's last move) reach their
            cruise speed (``max_motion_speed_rad_s``, ``calibration_rate_deg_per_s``)
            in this time at constant acceleration and stop the same way, so that
            they end at rest on time. The proportional move they replace
            (``motion_gain`` times the error, capped) ended in an exponential tail:
            ~1 s of each calibration rotation and return, and of REFINE's last move,
            was the last 2 % of the way at a crawl below ``rest_speed_rad_s``.
        rest_speed_rad_s: joints slower than this count as at rest.
        rest_joint_tol_rad, rest_pose_tol_m, rest_angle_tol_rad: how close a
            point-to-point move must end before it counts as arrived.
        return_tol_rad: a return to the start pose (after the probe, after each
            calibration rotation) is done at rest with every joint within this of
            it. Nothing after it needs the start pose more closely: each
            calibration rotation's angle and image are measured against the start
            pose and image recorded together before the probe, and the plan starts
            from the image seen then. At rest the pull onto the pose is within
            rest_speed_rad_s / motion_gain (4e-4 rad at the defaults) already, so in
            practice this ends the return at rest instead of waiting longer for
            rest_joint_tol_rad; the bound only keeps a return that is at rest far
            from the pose (a stall) from counting.
        move_timeout_s: a point-to-point move that takes longer fails the task.
        min_visible_points: while tracking, settling and refining, a plane mark not
            seen (occluded, rejected as an outlier, out of view) does not stop
            the servo as long as this many are seen: it goes on with them (an
            event says which). Fewer while tracking or settling: the arm holds
            still (zero command) for up to ``lost_hold_s`` waiting for marks to
            return, then resumes (a re-plan from the image seen then) or fails
            with "features lost". Fewer while refining, or a mark that left the
            image (holding still cannot bring it back): fails at once. Only
            marks with a goal count; the taught image itself may lack marks
            (hidden at the taught pose) as long as this many are left.
        lost_hold_s: see ``min_visible_points``.
        frame_timeout_s: a camera frame repeated bit for bit (no new image)
            while the joints moved enough to move the image by
            ``frozen_motion_px`` (predicted by the Jacobian) is stale; stale for
            this long while tracking or settling, the arm holds still until a
            new frame comes (then a re-plan, while tracking). A camera slower
            than the control loop repeats frames too: keep this above two of
            its periods.
        max_frozen_s: stale frames for this long, in any phase, fail the task
            with "camera frozen".
        frozen_motion_px: see ``frame_timeout_s``. Before the first Jacobian
            estimate (teach, probe) a frozen camera cannot be told from a still
            one; the JacobianEstimator skips repeated frames in every phase.
        replan_error_px: while tracking a plan, an RMS feature error against the
            planned image above this means the arm is off its plan (pushed,
            slipped, held): re-plan from the current image (at most once per
            ``replan_min_interval_s``); 0 disables it.
        replan_border_px: while tracking a plan, a plane mark seen nearer the
            image border than this, and nearer than the plan predicted (its H,
            H_inf and hand-eye estimates are estimates) and than the mark is in
            the taught image, re-plans from the current image, which keeps it at
            least as far in (at most once per ``replan_min_interval_s``); 0
            disables it.
        replan_min_interval_s: see ``replan_error_px`` and ``replan_border_px``.
        settle_enter_px: IBUVS switches from track to settle below this RMS error.
        converged_rms_px: settle ends (done) once the RMS feature error stays
            below this for ``settle_hold_s`` with the arm at rest.
        settle_hold_s: see above.
        settle_timeout_s: settle fails the task if its window error has not fallen
            by a fifth for this long (a servo slowed by noise still converging
            goes on, within ``time_limit_s``).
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
            average the detector's pixel quantization and noise away; 0 ends at
            settle. Without noise 1-2 cycles reach ``refine_tolerance_px``; under
            noise the cycles' estimates are averaged until their standard error
            is within it or this many ran (60 cycles of 16 samples: 48 s).
        refine_samples: samples per dither cycle (one per control period).
        refine_amplitude_deg: amplitude of the joint dither (a pixel or two).
        refine_gain: fraction of each cycle's correction applied to the dither's
            centre.
        refine_tolerance_px: REFINE ends (done) when the cycle-averaged RMS error,
            or the standard error of the averaged estimate under noise, is below this.
        refine_noise_ratio: a cycle whose averaged error is within this many
            times the standard error of its mean (the noise per frame measured
            from its own samples, over sqrt(refine_samples)) is noise: from then
            on the cycles are averaged, and REFINE ends on the mean of the
            centres they reach, the first few left out (Polyak-Ruppert
            averaging: its noise falls as 1 / sqrt(k) whatever J's error).
        refine_probe_noise_px: REFINE's first cycle measures the detector's noise
            per frame (:func:`~uvs.systems.refinement.detector_noise`, which needs
            no J); above this it measures J at the dither's centre (the goal probe:
            each joint in turn ``refine_probe_deg`` to either side,
            ``refine_probe_frames`` frames averaged at rest at each, central
            differences) and checks the estimator's J against it: rows it
            contradicts are left out, and a J still blind along a direction is
            replaced (``refine_probe_min_gain``). Under noise the camera model
            fitted while servoing can misplace a rig edge's midpoint: on the three
            of 300 starts at 0.5 px that REFINE left 1.8-5.7 mm off, one edge's two
            rows were 340-720 px/rad off, which made J+_model J_true's lowest
            eigenvalue -0.005-0.09 (REFINE's correction along it ~zero); the 0.25
            deg dither moves such a row's prediction by 1-3 px, within the noise.
            With the goal probe they end 0.18-0.45 mm off (fast mode). The cost:
            ~14 simulated s. The noise is the marks' (the edges' rows alias more):
            noise-free features (exact: 0 px; rendered in Drake's default scene the
            dither leaves a few hundredths of a pixel) skip it; 0 disables it.
        refine_probe_min_gain: the cycles use the goal probe's J when J+ J_probe
            (J the estimator's, less the rows the probe contradicts) has an
            eigenvalue below this by two of its standard errors (J is blind along
            a direction: :func:`~uvs.systems.refinement.lowest_gain`); else they
            keep the estimator's J, the more precise where it sees: it is fitted
            to hundreds of samples, the probe's has ~2 px/rad of noise per entry
            at 0.5 px. Using the probe's J always, 34 instead of 38 of 40 starts at
            0.5 px ended within 0.5 mm.
        refine_probe_deg: the goal probe's amplitude per joint, on either side
            (less where a plane mark would come within ``left_image_px`` of the
            border or the joint would reach its limit; a joint that cannot turn
            by a third of it keeps the estimator's column of J).
        refine_probe_frames: frames averaged at rest at each side of each joint.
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
    probe_noise_px: float = 0.25
    probe_max_step_deg: float = 6.0
    calibration_axes: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
    calibration_angle_deg: float = 25.0
    noisy_calibration_angle_deg: float = 40.0
    model_rotations: str = "always"
    min_calibration_angle_deg: float = 8.0
    calibration_rate_deg_per_s: float = 30.0
    keep_in_view_px: float = 15.0
    motion_gain: float = 5.0
    max_motion_speed_rad_s: float = 0.6
    motion_ramp_s: float = 0.15
    rest_speed_rad_s: float = 2e-3
    rest_joint_tol_rad: float = 5e-5
    rest_pose_tol_m: float = 2e-5
    rest_angle_tol_rad: float = 5e-5
    return_tol_rad: float = 1e-3
    move_timeout_s: float = 10.0
    min_visible_points: int = 5
    lost_hold_s: float = 3.0
    frame_timeout_s: float = 0.2
    max_frozen_s: float = 1.0
    frozen_motion_px: float = 0.5
    replan_error_px: float = 5.0
    replan_border_px: float = 5.0
    replan_min_interval_s: float = 1.0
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
    refine_cycles: int = 60
    refine_samples: int = 16
    refine_amplitude_deg: float = 0.25
    refine_gain: float = 0.8
    refine_tolerance_px: float = 0.02
    refine_noise_ratio: float = 3.0
    refine_probe_noise_px: float = 0.15
    refine_probe_min_gain: float = 0.5
    refine_probe_deg: float = 3.0
    refine_probe_frames: int = 10
    hand_eye_source: str = "auto"
    hand_eye_model_max_rms_px: float = 3.0
    plan_hold_s: float = 0.5

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"{name}: {what}, got {getattr(self, name)!r}")

        need(self.time_limit_s > 0 and math.isfinite(self.time_limit_s), "time_limit_s", "must be positive and finite")
        need(0 < self.probe_step_deg <= 10, "probe_step_deg", "must be in (0, 10]")
        need(self.probe_leg_s > 0, "probe_leg_s", "must be positive")
        need(self.probe_noise_px >= 0 and math.isfinite(self.probe_noise_px), "probe_noise_px",
             "must be finite and >= 0 (0 disables it)")
        need(self.probe_step_deg <= self.probe_max_step_deg <= 10, "probe_max_step_deg",
             "must be in [probe_step_deg, 10]")
        axes = np.array(self.calibration_axes, dtype=float).reshape(-1, 3)
        need(len(axes) >= 1 and np.all(np.linalg.norm(axes, axis=1) > 0), "calibration_axes", "need non-zero axes")
        need(0 < self.min_calibration_angle_deg <= self.calibration_angle_deg < 90, "calibration_angle_deg",
             "need 0 < min_calibration_angle_deg <= calibration_angle_deg < 90")
        need(self.min_calibration_angle_deg <= self.noisy_calibration_angle_deg < 90, "noisy_calibration_angle_deg",
             "need min_calibration_angle_deg <= noisy_calibration_angle_deg < 90")
        need(self.model_rotations in MODEL_ROTATIONS, "model_rotations", f"must be one of {', '.join(MODEL_ROTATIONS)}")
        need(self.calibration_rate_deg_per_s > 0 and math.isfinite(self.calibration_rate_deg_per_s),
             "calibration_rate_deg_per_s", "must be positive and finite")
        need(self.rest_joint_tol_rad <= self.return_tol_rad < 0.1, "return_tol_rad",
             "must be in [rest_joint_tol_rad, 0.1) rad")
        need(self.motion_gain > 0, "motion_gain", "must be positive")
        need(self.max_motion_speed_rad_s > 0 and math.isfinite(self.max_motion_speed_rad_s), "max_motion_speed_rad_s",
             "must be positive and finite")
        need(0 <= self.motion_ramp_s <= 2.0, "motion_ramp_s", "must be in [0, 2] s")
        need(self.converged_rms_px > 0, "converged_rms_px", "must be positive")
        need(self.settle_enter_px >= self.converged_rms_px, "settle_enter_px", "must be >= converged_rms_px")
        need(self.lost_feature_steps >= 1, "lost_feature_steps", "must be >= 1")
        need(self.min_visible_points >= 4, "min_visible_points", "must be >= 4 (a homography needs 4 marks)")
        need(0 <= self.lost_hold_s < math.inf, "lost_hold_s", "must be >= 0 and finite")
        need(0 < self.frame_timeout_s <= self.max_frozen_s < math.inf, "frame_timeout_s",
             "need 0 < frame_timeout_s <= max_frozen_s < inf")
        need(self.frozen_motion_px > 0, "frozen_motion_px", "must be positive")
        need(self.replan_error_px >= 0, "replan_error_px", "must be >= 0 (0 disables it)")
        need(self.replan_min_interval_s >= 0, "replan_min_interval_s", "must be >= 0")
        need(0 <= self.replan_border_px < 100, "replan_border_px", "must be in [0, 100) (0 disables it)")
        need(self.max_condition > 1, "max_condition", "must be > 1")
        need(self.replan_period_s >= 0, "replan_period_s", "must be >= 0")
        need(self.refine_cycles >= 0, "refine_cycles", "must be >= 0")
        need(self.refine_samples >= 7, "refine_samples", "must be >= 7")
        need(0 < self.refine_amplitude_deg <= 2.0, "refine_amplitude_deg", "must be in (0, 2]")
        need(0 < self.refine_gain <= 1.0, "refine_gain", "must be in (0, 1]")
        need(self.refine_tolerance_px > 0, "refine_tolerance_px", "must be positive")
        need(self.refine_noise_ratio > 0 and math.isfinite(self.refine_noise_ratio), "refine_noise_ratio",
             "must be positive and finite")
        need(self.refine_probe_noise_px >= 0 and math.isfinite(self.refine_probe_noise_px), "refine_probe_noise_px",
             "must be finite and >= 0 (0 disables the goal probe)")
        need(0 < self.refine_probe_min_gain < 1, "refine_probe_min_gain", "must be in (0, 1)")
        need(0 < self.refine_probe_deg <= 10, "refine_probe_deg", "must be in (0, 10]")
        need(self.refine_probe_frames >= 1, "refine_probe_frames", "must be >= 1")
        need(self.hand_eye_source in ("auto", "model", "homography"), "hand_eye_source",
             "must be 'auto', 'model' or 'homography'")
        need(self.hand_eye_model_max_rms_px > 0, "hand_eye_model_max_rms_px", "must be positive")
        need(0 <= self.plan_hold_s <= 5.0, "plan_hold_s", "must be in [0, 5] s")


@dataclass(frozen=True)
class Motion(Immutable):
    """A motion the Supervisor commands itself (probe, calibration, return).

    kind: "hold" (zero velocity), "probe" (joint ``joint`` goes out by
    ``amplitude`` and back over ``duration`` from ``t0``, around ``q_ref``),
    "joint" (from ``q_from`` to ``q_ref`` over ``duration`` from ``t0``; no
    ``q_from``: hold at ``q_ref``), "tool" (the tool frame from ``X_from`` to
    ``X_target`` over ``duration`` from ``t0``, rotation speed capped at
    ``max_rate``; no ``X_from``: hold at ``X_target``), or "dither" (cycle of
    ``duration`` around ``q_ref`` from ``t0``, see ``uvs.systems.dither``). Make
    the moves with :func:`~uvs.systems.supervisor_motion.joint_move` and
    :func:`~uvs.systems.supervisor_motion.tool_move`.
    """

    kind: str = "hold"
    q_ref: np.ndarray | None = None
    joint: int = -1
    t0: float = 0.0
    duration: float = 0.0
    amplitude: float = 0.0
    X_target: np.ndarray | None = None  # 4x4 homogeneous X_WF
    max_rate: float = 0.0
    q_from: np.ndarray | None = None
    X_from: np.ndarray | None = None  # 4x4 homogeneous X_WF


@dataclass(frozen=True)
class SupervisorState(Immutable):
    """Everything the Supervisor remembers (kept in the Context)."""

    phase: Phase = Phase.TEACH
    phase_started: float = 0.0
    history: tuple[tuple[str, float], ...] = ()
    reason: str = ""
    step: str = ""
    step_started: float = 0.0
    index: int = 0
    q_start: np.ndarray | None = None
    probe_scale: float = 1.0  # the probe's amplitude over probe_step_deg (> 1: repeated, under noise or unfitted)
    probe_amplitudes: tuple[float, ...] = ()  # a repeated probe's signed amplitude per joint (rad)
    y_start: ImageFeatures | None = None
    motion: Motion = field(default_factory=Motion)
    rotations: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    calibration_angles_deg: tuple[float, ...] = ()
    calibration_axes_used: tuple[tuple[float, float, float], ...] = ()
    hand_eye_term: np.ndarray | None = None
    hand_eye_rank: int = 0
    hand_eye_source: str = ""
    plan_request: int = 0
    last_plan_time: float = math.nan
    invalid_steps: tuple[int, ...] = ()
    edge_invalid_steps: tuple[int, ...] = ()
    last_seen: np.ndarray | None = None
    best_error: float = math.inf
    diverge_since: float = math.nan
    settle_window: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    settle_best_px: float = math.inf  # the smallest window error of SETTLE so far ...
    settle_progress_t: float = math.nan  # ... and when it last fell by SETTLE_PROGRESS (or SETTLE began)
    refine_cycle: int = 0
    refine_samples: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()
    refine_goals: tuple[np.ndarray, ...] = ()  # the centres the averaged cycles reached (joints)
    refine_error_px: float = math.nan
    refine_probe_detector_noise: float = math.nan  # REFINE's first detector noise (px per frame; NaN: not yet)
    refine_probe_centre: np.ndarray | None = None  # the goal probe's centre (joints) ...
    refine_probe_estimate: np.ndarray | None = None  # ... the estimator's J there ...
    refine_probe_amplitudes: tuple[float, ...] = ()  # ... each joint's amplitude (rad, 0: not probed) ...
    refine_probe_means: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # ... (mean q, mean y) per side done
    refine_jacobian: np.ndarray | None = None  # J measured by the goal probe, when REFINE uses it
    events: tuple[str, ...] = ()
    hold: str = ""  # why the arm holds still while tracking / settling ("" = it does not)
    hold_since: float = math.nan
    few_marks_since: float = math.nan  # fewer than min_visible_points seen since then
    frame: ImageFeatures | None = None  # the last camera frame that was new (or consistent with a still arm)
    frame_q: np.ndarray | None = None  # the joints when the image was last seen to change
    frame_time: float = math.nan  # when the last frame was new (or consistent with a still arm)
    stale_said: bool = False  # the stale frames were said (an event)
    refusal_said: int = 0  # the last plan request whose refusal was said

    @property
    def probe_repeated(self) -> bool:
        """Whether the probe was repeated (its camera model found the features noisy, or could
        not be fitted): what the calibration's noisy settings key on."""
        return self.probe_scale != 1.0

    @property
    def refine_averaged(self) -> int:
        """REFINE cycles averaged so far (their error was noise), 0: none."""
        return len(self.refine_goals)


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
        calibration_angles_deg: the calibration rotations achieved (IBUVS-R; IBUVS-C under noise).
        hand_eye_rank: rank of the hand-eye solution (0 before / otherwise).
        plan_requests: plans (and re-plans) requested so far.
        events: time-stamped lines of what happened ("12.30s ...").
        hand_eye_source: "model" or "homography" (IBUVS-R), "" before / otherwise.
        refine_cycles: REFINE dither cycles run.
        refine_error_px: the last cycle's dithered feature error (NaN: none).
        hold: why the arm holds still now while tracking or settling (too few
            marks seen, stale camera frames), "" when it does not.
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
    hold: str = ""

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


def _border_margin(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    return np.min(np.stack([points[:, 0], w - points[:, 0], points[:, 1], h - points[:, 1]]), axis=0)

