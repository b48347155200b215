"""ServoController: joint-velocity commands from the image error and the
estimated image Jacobian.

Classical regulation q̇ = -λ J⁺ (y - y*) for IBUVS and trajectory tracking
q̇ = J_ff⁺ ẏ* - λ J⁺ (y - y*(t)) for IBUVS-C/R (ẏ* the plan's feedforward, by
default its velocity at the middle of the coming control period, and J_ff the
estimate's J there: a command held over the period moves the image by
J(q(t + T/2)) q̇ T, the midpoint rule), with a damped least-squares
pseudoinverse near singularities, an optional image-speed cap and the joint
speed limits. The Supervisor's phase decides who commands the arm; in every
doubtful case the command is exactly zero (the arm stops).

The LeafSystem is a thin wrapper over the pure functions below (numpy only,
tested without a simulator). It reads pixels, the Jacobian estimate and the
reference only: never K, the camera mount or the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from uvs.systems.immutable import Immutable

from .features import ImageFeatures, empty_features, same_frame
from .jacobian_estimator import JacobianEstimate
from .phase import Phase
from .robot_kinematics import TASK_DOF, RobotKinematics
from uvs.systems.ports import TypedInputPort

__all__ = [
    "ServoController",
    "ServoControllerConfig",
    "damped_pseudoinverse",
    "feature_error_rms",
    "limit_joint_velocity",
    "servo_law",
    "filter_error",
]


# --------------------------------------------------------------------------
# Pure functions


def damped_pseudoinverse(
    J: np.ndarray, sigma_threshold: float, max_damping: float, rank: int | None = None
) -> np.ndarray:
    """Damped least-squares inverse V diag(s / (s^2 + lambda^2)) U^T of J = U S V^T.

    Variable damping (Nakamura & Hanafusa; Chiaverini): lambda = 0 while the
    smallest singular value s_min is at least ``sigma_threshold`` (J^+ is then
    the exact pseudoinverse), and lambda^2 = (1 - (s_min / threshold)^2)
    ``max_damping``^2 below it, which grows continuously from 0 to
    ``max_damping`` as J becomes singular. Each gain s / (s^2 + lambda^2) is at
    most 1 / (2 lambda), so the inverse stays bounded near a singularity.
    Without damping, singular values below the usual rank tolerance are
    treated as zero (as numpy.linalg.pinv does). A non-finite J gives zeros.

    With ``rank`` k, only the k largest singular values are inverted and s_min is
    the k-th: the image Jacobian of a redundant arm (n > 6) has rank 6 at most, its
    7th singular value is zero by construction and must neither damp the task
    directions nor be inverted.

    Args:
        J: (r, n) matrix.
        sigma_threshold: s_min below which damping starts (units of J).
        max_damping: lambda at s_min = 0 (units of J).
        rank: the task's rank (None: min(r, n)).

    Returns:
        (n, r) inverse, always finite.
    """
    J = np.asarray(J, dtype=float)
    out = np.zeros((J.shape[1], J.shape[0]))
    if J.size == 0 or not np.all(np.isfinite(J)):
        return out
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if rank is not None and 0 < rank < s.size:
        U, s, Vt = U[:, :rank], s[:rank], Vt[:rank]
    s_min = float(s[-1])  # smallest of the singular values kept
    damping2 = 0.0
    if s_min < sigma_threshold:
        damping2 = (1.0 - (s_min / sigma_threshold) ** 2) * float(max_damping) ** 2
    denom = s * s + damping2
    tol = max(J.shape) * np.finfo(float).eps * float(s[0])
    keep = (s > tol) & (denom > 0.0)
    gains = np.zeros_like(s)
    gains[keep] = s[keep] / denom[keep]
    out = (Vt.T * gains) @ U.T
    return out if np.all(np.isfinite(out)) else np.zeros_like(out)


def limit_joint_velocity(qdot: np.ndarray, v_limit: np.ndarray) -> np.ndarray:
    """qdot scaled down uniformly so that |qdot_i| <= v_limit_i for every i.

    The whole vector is scaled (not clipped per joint), so the direction, and
    with it the commanded image direction, is kept. Non-finite input gives
    zeros.

    Args:
        qdot: (n,) joint velocities.
        v_limit: (n,) positive speed limits (inf allowed).

    Returns:
        (n,) limited joint velocities (a new array).
    """
    qdot = np.asarray(qdot, dtype=float).reshape(-1)
    v_limit = np.asarray(v_limit, dtype=float).reshape(-1)
    if v_limit.shape != qdot.shape:
        raise ValueError(f"v_limit has shape {v_limit.shape}, qdot {qdot.shape}")
    if not np.all(np.isfinite(qdot)):
        return np.zeros_like(qdot)
    ratio = float(np.max(np.abs(qdot) / v_limit, initial=0.0))
    if ratio > 1.0:
        out = qdot / ratio
        # Rounding may leave a component a hair above its limit.
        return np.clip(out, -v_limit, v_limit)
    return qdot.copy()


def servo_law(
    y: np.ndarray,
    y_ref: np.ndarray,
    ydot_ref: np.ndarray,
    row_valid: np.ndarray,
    J: np.ndarray,
    gain: float,
    *,
    sigma_threshold: float = 0.0,
    max_damping: float = 0.0,
    max_feature_speed_px_per_s: float = math.inf,
    rank: int | None = TASK_DOF,
    J_feedforward: np.ndarray | None = None,
) -> np.ndarray:
    """Image-based servo law q̇ = J⁺ (ẏ* - gain (y - y*)) over the usable rows.

    With ydot_ref = 0 it is the classical regulation q̇ = -gain J⁺ (y - y*).
    With ``J_feedforward`` (e.g. J half a control period ahead) the feedforward
    is mapped through it instead: q̇ = J_ff⁺ ẏ* - gain J⁺ (y - y*), each
    pseudoinverse damped on its own; a row of J_ff that is not finite is J's.
    Only rows that are valid (``row_valid``) and finite in y, y_ref, ydot_ref
    and J take part; J⁺ is :func:`damped_pseudoinverse` of those rows. If the
    commanded image velocity J q̇ of some point (the norm of its two rows)
    exceeds ``max_feature_speed_px_per_s``, q̇ is scaled down uniformly.

    Args:
        y: (2N,) current features [u0, v0, u1, v1, ...] in px.
        y_ref: (2N,) reference y*(t).
        ydot_ref: (2N,) feedforward image velocity ẏ* in px/s (e.g. the plan's
            direction at the middle of the coming control period at the pace it
            keeps over the period).
        row_valid: (2N,) rows to use.
        J: (2N, n) joint-space image Jacobian.
        gain: lambda in 1/s.
        J_feedforward: (2N, n) the Jacobian the feedforward is mapped through
            (None: J).
        sigma_threshold, max_damping: see :func:`damped_pseudoinverse`.
        max_feature_speed_px_per_s: image-speed cap (inf: none).
        rank: the task's rank (6: the camera's pose), see :func:`damped_pseudoinverse`.

    Returns:
        (n,) joint velocities (zeros when no row is usable); for n > 6 the least-norm
        one (no null-space motion).
    """
    J = np.asarray(J, dtype=float)
    y, y_ref, ydot_ref = (np.asarray(a, dtype=float).reshape(-1) for a in (y, y_ref, ydot_ref))
    rows = np.asarray(row_valid, dtype=bool).reshape(-1).copy()
    if not (y.shape == y_ref.shape == ydot_ref.shape == rows.shape and J.shape[0] == y.shape[0]):
        raise ValueError(
            f"y {y.shape}, y_ref {y_ref.shape}, ydot_ref {ydot_ref.shape}, row_valid {rows.shape} "
            f"and J {J.shape} disagree"
        )
    rows &= np.isfinite(y) & np.isfinite(y_ref) & np.isfinite(ydot_ref) & np.all(np.isfinite(J), axis=1)
    if J_feedforward is not None:
        J_feedforward = np.asarray(J_feedforward, dtype=float)
        if J_feedforward.shape != J.shape:
            raise ValueError(f"J_feedforward {J_feedforward.shape} and J {J.shape} disagree")
        J_feedforward = np.where(np.all(np.isfinite(J_feedforward), axis=1)[:, None], J_feedforward, J)
    qdot = np.zeros(J.shape[1])
    if not rows.any():
        return qdot
    Jr = J[rows]
    feedback = -float(gain) * (y[rows] - y_ref[rows])
    if J_feedforward is None:
        qdot = damped_pseudoinverse(Jr, sigma_threshold, max_damping, rank) @ (ydot_ref[rows] + feedback)
    else:
        qdot = (damped_pseudoinverse(J_feedforward[rows], sigma_threshold, max_damping, rank) @ ydot_ref[rows]
                + damped_pseudoinverse(Jr, sigma_threshold, max_damping, rank) @ feedback)
    if math.isfinite(max_feature_speed_px_per_s):
        ydot = np.zeros(y.shape[0])
        ydot[rows] = Jr @ qdot
        speed = float(np.max(np.linalg.norm(ydot.reshape(-1, 2), axis=1)))
        if speed > max_feature_speed_px_per_s:
            qdot = qdot * (max_feature_speed_px_per_s / speed)
    return qdot if np.all(np.isfinite(qdot)) else np.zeros_like(qdot)


def feature_error_rms(points: np.ndarray, point_valid: np.ndarray, y_ref: np.ndarray) -> float:
    """sqrt(mean over valid points of |p_i - p*_i|^2) in px (NaN when none).

    Args:
        points: (N, 2) current points.
        point_valid: (N,) validity.
        y_ref: (2N,) reference [u0, v0, ...].
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    ref = np.asarray(y_ref, dtype=float).reshape(-1, 2)
    ok = np.asarray(point_valid, dtype=bool) & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(ref), axis=1)
    if not ok.any():
        return math.nan
    return float(np.sqrt(np.mean(np.sum((p[ok] - ref[ok]) ** 2, axis=1))))


# --------------------------------------------------------------------------
# The LeafSystem


@dataclass(frozen=True)
class ServoControllerConfig:
    """Servo law settings.

    Attributes:
        gain: lambda in TRACK (1/s).
        settle_gain: lambda in SETTLE (1/s); None (default): the same as
            ``gain`` (kept None, not filled in, so that
            ``dataclasses.replace(config, gain=...)`` moves both; read
            :attr:`effective_settle_gain`).
        sigma_threshold: smallest singular value of J (px/rad) below which
            damping starts.
        max_damping: damping at a singularity (px/rad).
        max_feature_speed_px_per_s: cap on any point's commanded image speed
            (inf: none).
        min_valid_points: fewer usable points than this (at least 4) give a
            zero command.
        error_filter_s: time constant of a first-order low-pass on the feature
            error of the feedback term (the feedforward ẏ* is not filtered); 0
            disables it. Detector noise reaches the joints through the weak
            directions of J; with gain λ, λτ = 0.25 is critically damped. Needs
            the controller's ``period_s``. The default 0.25 s: under 0.5 px of
            noise the planned frame's path drops from 1.24-1.34 to 1.08-1.11 x its
            straight line (Case II, ideal camera).
        noise_gain_px: the feedback gain (SETTLE; TRACK too with
            ``track_noise_gain_px`` 0) is divided by 1 + (noise / noise_gain_px)^2,
            the noise being the detector's, which the controller measures from the
            frames (what the arm's motion through J does not explain), and kept at
            least a third of the gain; 0 disables it (with ``track_noise_gain_px`` 0
            as well, in TRACK too). Without noise (measured ~0.003 px) the gain is
            unchanged; at 0.5 px it is a third, and the planned frame's path under that noise drops
            from 1.08-1.10 to 1.04-1.07 x its line (Case I/II), 1.24 to 1.17
            (median, 8 random starts and Case I/II, ideal camera).
        track_noise_gain_px: the same for TRACK while a feedforward carries the
            arm (a plan's ẏ*; classical IBUVS has none and keeps ``noise_gain_px``)
            and the feedback may fall further: 1 + (noise / this)^2, kept at
            least ``MIN_TRACK_NOISE_GAIN_FRACTION`` (a sixth) of the gain; 0 uses
            ``noise_gain_px`` and its floor. At 0.5 px TRACK's gain is then about a
            sixth (a third before): on 40 random admissible starts at 0.5 px the
            planned frame's path median / p95 fell from 1.056 / 1.28 to 1.036 /
            1.20 (IBUVS-C) and 1.074 / 1.95 to 1.053 / 1.61 (IBUVS-R), shorter on
            32 of 40 for each, longer on 7; counting what REFINE then walks,
            1.085 -> 1.052 and 1.086 -> 1.068. Without noise the gain is unchanged.
        null_space_gain: redundant arms (n > 6): gain (1/s) of the joint-centring
            motion added in the tool Jacobian's null space in TRACK (it moves no
            feature; SETTLE waits for the joints to rest); 0 leaves the null space alone.
    """

    gain: float = 1.0
    settle_gain: float | None = None
    sigma_threshold: float = 2.0
    max_damping: float = 2.0
    max_feature_speed_px_per_s: float = math.inf
    min_valid_points: int = 4
    error_filter_s: float = 0.25
    noise_gain_px: float = 0.3
    track_noise_gain_px: float = 0.2
    null_space_gain: float = 0.5

    def __post_init__(self) -> None:
        if not (self.gain > 0.0 and math.isfinite(self.gain)):
            raise ValueError(f"gain: must be positive and finite, got {self.gain}")
        if self.settle_gain is not None and not (self.settle_gain > 0.0 and math.isfinite(self.settle_gain)):
            raise ValueError(f"settle_gain: must be positive and finite, got {self.settle_gain}")
        if not (self.sigma_threshold >= 0.0 and math.isfinite(self.sigma_threshold)):
            raise ValueError(f"sigma_threshold: must be finite and >= 0, got {self.sigma_threshold}")
        if not (self.max_damping >= 0.0 and math.isfinite(self.max_damping)):
            raise ValueError(f"max_damping: must be finite and >= 0, got {self.max_damping}")
        if not self.max_feature_speed_px_per_s > 0.0:
            raise ValueError(f"max_feature_speed_px_per_s: must be positive, got {self.max_feature_speed_px_per_s}")
        if int(self.min_valid_points) != self.min_valid_points or self.min_valid_points < 4:
            raise ValueError(f"min_valid_points: must be an integer >= 4, got {self.min_valid_points}")
        if not (0.0 <= self.error_filter_s <= 5.0):
            raise ValueError(f"error_filter_s: must be in [0, 5] s, got {self.error_filter_s}")
        if not (self.noise_gain_px >= 0.0 and math.isfinite(self.noise_gain_px)):
            raise ValueError(f"noise_gain_px: must be finite and >= 0, got {self.noise_gain_px}")
        if not (self.track_noise_gain_px >= 0.0 and math.isfinite(self.track_noise_gain_px)):
            raise ValueError(f"track_noise_gain_px: must be finite and >= 0, got {self.track_noise_gain_px}")
        if not (0.0 <= self.null_space_gain <= 10.0):
            raise ValueError(f"null_space_gain: must be in [0, 10] 1/s, got {self.null_space_gain}")

    @property
    def effective_settle_gain(self) -> float:
        """The gain used in SETTLE: ``settle_gain``, or ``gain`` when it is None."""
        return self.gain if self.settle_gain is None else float(self.settle_gain)


def filter_error(previous: np.ndarray | None, error: np.ndarray, alpha: float) -> np.ndarray:
    """One step of the first-order low-pass e_f <- e_f + alpha (e - e_f), per coordinate.

    A coordinate without a previous value (None, NaN: just became valid) starts
    at the current error; a non-finite error gives NaN (the point is left out).
    """
    error = np.asarray(error, dtype=float)
    if previous is None:
        return error.copy()
    previous = np.asarray(previous, dtype=float)
    out = np.where(np.isfinite(previous), previous + alpha * (error - previous), error)
    return np.where(np.isfinite(error), out, np.nan)


#: Time constant (s) of the controller's running measurement of the detector's noise.
NOISE_WINDOW_S = 2.0


def measured_noise2(previous: float, feature_change: np.ndarray, predicted_change: np.ndarray, beta: float) -> float:
    """The detector's noise variance per coordinate (px^2), updated with one control period.

    Over a period the features change by what the arm's measured joint motion through
    the estimated Jacobian predicts (``predicted_change``, J dq), plus the difference of
    two frames' noise: the mean square
    of what is left, halved, is the noise variance (a running mean, weight ``beta``;
    the first value, previous NaN, starts it). Jacobian error adds its share while
    the arm moves (1 % of a 1.5 px step: 1e-4 px^2). The caller leaves out a
    repeated frame (:func:`~uvs.systems.features.same_frame`): it is no measurement.
    """
    d = np.asarray(feature_change, dtype=float) - np.asarray(predicted_change, dtype=float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return previous
    value = 0.5 * float(np.mean(d**2))
    return value if not math.isfinite(previous) else float(previous + beta * (value - previous))


#: Joint motion (rad) over a control period below which the arm is at rest for the noise
#: measurement: it moves no feature by more than ~0.015 px (J's largest singular values are
#: ~1400 px/rad), against noise of tenths of a pixel. A dynamic arm holding still moves
#: ~5e-7 rad per period (median, Case I).
AT_REST_RAD = 1e-5

#: The noise is measured at rest from the second period at rest on (a camera a frame late
#: still shows the last motion in the first).
NOISE_REST_PERIODS = 2

#: TRACK's filter starts from the still features only after this many periods at rest
#: (0.25 s at 20 Hz): after a short hold (a re-plan on the way) the averaged window still
#: holds frames of the motion and lags.
SEED_REST_PERIODS = 5


#: The noise-scheduled gain never falls below this fraction of the gain (SETTLE must still
#: converge within its timeout: at a tenth of the gain it did not, under 0.5 px).
MIN_NOISE_GAIN_FRACTION = 1.0 / 3.0

#: TRACK's floor (``ServoControllerConfig.track_noise_gain_px``): the feedforward carries
#: the arm there, and SETTLE's floor still applies after it.
MIN_TRACK_NOISE_GAIN_FRACTION = 1.0 / 6.0


def noise_scheduled_gain(gain: float, noise2: float, noise_gain_px: float,
                         min_fraction: float = MIN_NOISE_GAIN_FRACTION) -> float:
    """gain / (1 + noise^2 / noise_gain_px^2), at least ``min_fraction`` x gain.

    The feedback's bandwidth falls as the detector's noise grows: what it would chase
    is more and more noise (the feedforward keeps the arm on its plan). Unchanged
    without a measurement (NaN) or with ``noise_gain_px`` 0.
    """
    if noise_gain_px <= 0.0 or not math.isfinite(noise2):
        return gain
    return gain * max(1.0 / (1.0 + noise2 / noise_gain_px**2), min_fraction)


@dataclass(frozen=True)
class _FilterState(Immutable):
    """The low-pass feature error of the last control period and the phase it belongs to."""

    phase: int = -1
    error: np.ndarray | None = None
    frame: ImageFeatures | None = None  # the last new frame (a repeated one does not replace it)
    q: np.ndarray | None = None  # the joints when it was taken
    noise2: float = math.nan  # the detector's noise measured so far (px^2 per coordinate)
    noise_samples: int = 0  # measurements in noise2
    rest_periods: int = 0  # consecutive control periods the joints have rested


class ServoController(LeafSystem):
    """Joint-velocity command of the servo, by phase.

    .. pydrake_system::

        name: ServoController
        input_ports:
        - features
        - jacobian
        - reference_features
        - reference_velocity
        - phase
        - override_velocity
        - joint_state
        - hold (optional)
        - still_features (optional)
        output_ports:
        - joint_velocity_command
        - feature_error_rms_px

    Inputs: ``features`` (ImageFeatures), ``jacobian`` (JacobianEstimate: the
    feedback is mapped through its J, J at the current q, the feedforward through
    its ``J_ahead``, J half a control period ahead where the estimator gives it,
    J itself elsewhere), ``reference_features`` y*(t) and
    ``reference_velocity`` ẏ*, the feedforward in px/s (2N each; an unconnected
    velocity reads as zero; for a command held over the control period, the
    plan's image velocity at the middle of that period, as TrajectoryGenerator
    gives it), ``phase`` (1) and
    ``override_velocity`` (n, the Supervisor's own motion command) and
    ``joint_state`` ([q; v], 2n; read for the noise measurement and, for a
    redundant arm whose ``kinematics`` is given, in TRACK the joint-centring motion of
    :meth:`RobotKinematics.null_space_velocity` is added, which moves no feature).

    ``joint_velocity_command`` (n), direct feedthrough, by phase:

    - PROBE, CALIBRATE: the override velocity.
    - TRACK: :func:`servo_law` with the reference, its velocity and ``gain``.
    - SETTLE: :func:`servo_law` regulating onto ``reference_features`` with
      zero reference velocity and ``settle_gain``.
    - TEACH, PLAN, DONE, FAILED, an unknown phase: zero.
    - any phase while ``hold`` (1, optional: unconnected reads as 0) is above
      0.5: zero (the Supervisor holds the arm still: too few marks, stale frames).

    In TRACK/SETTLE the command is zero as well when the Jacobian is not
    initialised, fewer than ``min_valid_points`` points are usable (valid,
    finite, both rows initialised in the Jacobian), or the reference or the
    used rows of J are not finite. Every command is scaled down uniformly to
    the joint speed limits; a non-finite result is replaced by zero.

    ``feature_error_rms_px`` (1): RMS over valid points of |p_i - p*_i| against
    ``reference_features`` (NaN when no point is valid), in every phase.

    With ``error_filter_s`` = 0 the system is stateless. Otherwise a periodic
    update (every ``period_s``) low-passes the feature error y - y* in TRACK and
    SETTLE (restarted at each phase change and after a hold) and the feedback
    term uses it; the same update measures the detector's noise (what the features'
    change over the period leaves once the arm's measured motion through J is taken
    out: :func:`measured_noise2`, reading
    ``joint_state``; in any phase while the arm rests, where no J is needed, so
    that the first TRACK command already knows it), and the feedback gain falls
    with it (``noise_gain_px``).

    TRACK's filter starts from the error of ``still_features`` (ImageFeatures of
    the N points, optional: the features averaged over the frames they stood
    still in, e.g. FeatureAverager's, from which the plan starts) where they are
    valid. At the start of TRACK the arm is still, and one noisy frame's error,
    fed back at the full gain (the noise not yet measured), moved IBUVS-R's tool
    6 mm off its line within 0.35 s under 0.5 px of noise (Case I, seed 1); with the
    noise measured at rest and the filter started from the still frames, 1.1 mm.
    Elsewhere a restarted filter starts from the raw error: in SETTLE, which begins
    while the arm still moves, where a window of frames that looked still lags
    (noise-free, Case I ended SETTLE 0.17 mm from the goal instead of 0.03 mm when
    SETTLE started from it too); after fewer than ``SEED_REST_PERIODS`` periods at
    rest (a re-plan's short hold); with the input unconnected. With
    ``error_filter_s`` = 0 neither ``still_features`` nor ``joint_state`` is read
    for this.

    Args:
        num_joints: n.
        num_points: N.
        config: servo settings.
        v_limit: (n,) joint speed limits in rad/s.
        period_s: the control period (needed by ``error_filter_s``).
        kinematics: the arm's own model (needed for the null-space motion of a
            redundant arm; None: no null-space motion).
    """

    def __init__(
        self,
        num_joints: int,
        num_points: int,
        config: ServoControllerConfig | None = None,
        v_limit: np.ndarray | None = None,
        period_s: float | None = None,
        kinematics: RobotKinematics | None = None,
    ) -> None:
        super().__init__()
        if int(num_joints) < 1 or int(num_points) < 1:
            raise ValueError("num_joints and num_points must be at least 1")
        self._n = int(num_joints)
        self._num_points = int(num_points)
        self._config = config or ServoControllerConfig()
        v_limit = np.full(self._n, np.inf) if v_limit is None else np.asarray(v_limit, dtype=float).reshape(-1)
        if v_limit.shape != (self._n,) or not np.all(v_limit > 0):
            raise ValueError(f"v_limit: must hold {self._n} positive speeds, got {v_limit}")
        self._v_limit = v_limit
        R = 2 * self._num_points
        self._features = TypedInputPort(self, "features", empty_features(self._num_points)
        )
        self._jacobian = TypedInputPort(self, "jacobian", JacobianEstimate.uninitialized(self._num_points, self._n)
        )
        self._reference = self.DeclareVectorInputPort("reference_features", R)
        self._reference_velocity = self.DeclareVectorInputPort("reference_velocity", R)
        self._phase = self.DeclareVectorInputPort("phase", 1)
        self._override = self.DeclareVectorInputPort("override_velocity", self._n)
        self._joint_state = self.DeclareVectorInputPort("joint_state", 2 * self._n)
        self._hold = self.DeclareVectorInputPort("hold", 1)
        self._still = TypedInputPort(self, "still_features", empty_features(self._num_points))
        if kinematics is not None and kinematics.num_joints != self._n:
            raise ValueError(f"kinematics has {kinematics.num_joints} joints, the controller {self._n}")
        # Only a redundant arm has a null space to use (and reads joint_state for it).
        self._null_space = kinematics if kinematics is not None and kinematics.redundancy > 0 else None
        self._filter_alpha = 0.0
        self._filter_state = None
        if self._config.error_filter_s > 0.0:
            if period_s is None or not (math.isfinite(period_s) and period_s > 0):
                raise ValueError(f"error_filter_s > 0 needs the control period_s, got {period_s!r}")
            self._filter_alpha = float(period_s) / (self._config.error_filter_s + float(period_s))
            self._noise_beta = float(period_s) / (NOISE_WINDOW_S + float(period_s))
            self._filter_state = self.DeclareAbstractState(AbstractValue.Make(_FilterState()))
            self.DeclarePeriodicUnrestrictedUpdateEvent(float(period_s), 0.0, self._update_filter)
        self.DeclareVectorOutputPort("joint_velocity_command", BasicVector(self._n), self._calc_command)
        self.DeclareVectorOutputPort(
            "feature_error_rms_px",
            BasicVector(1),
            self._calc_error,
            prerequisites_of_calc={self._features.ticket(), self._reference.ticket()},
        )

    @property
    def config(self) -> ServoControllerConfig:
        return self._config

    @property
    def v_limit(self) -> np.ndarray:
        return self._v_limit.copy()

    def _read_phase(self, context) -> Phase | None:
        return Phase.read(self._phase.Eval(context)[0])

    def _features_now(self, context) -> ImageFeatures:
        features = self._features.Eval(context)
        if features.num_points != self._num_points:
            raise ValueError(
                f"features have {features.num_points} points, the controller was built for {self._num_points}"
            )
        return features

    def _servo(self, context, phase: Phase) -> np.ndarray:
        """The servo law's command in TRACK / SETTLE (zero when it cannot run safely)."""
        c = self._config
        zero = np.zeros(self._n)
        estimate: JacobianEstimate = self._jacobian.Eval(context)
        if not estimate.initialized:
            return zero
        J = np.asarray(estimate.J, dtype=float)
        if J.shape != (2 * self._num_points, self._n):
            raise ValueError(f"jacobian J has shape {J.shape}, expected {(2 * self._num_points, self._n)}")
        features = self._features_now(context)
        y = features.point_vector()
        y_ref = np.asarray(self._reference.Eval(context), dtype=float)
        if phase is Phase.TRACK and self._reference_velocity.HasValue(context):
            ydot_ref = np.asarray(self._reference_velocity.Eval(context), dtype=float)
        else:
            ydot_ref = np.zeros_like(y_ref)
        if y_ref.shape != y.shape or ydot_ref.shape != y.shape:
            return zero
        # A NaN reference means "no reference for this point" (e.g. a rig point not
        # planned): the point is left out, as an invalid feature is.
        rows = (
            np.repeat(np.asarray(features.point_valid, dtype=bool), 2)
            & np.asarray(estimate.row_valid, dtype=bool)
            & np.isfinite(y)
            & np.isfinite(y_ref)
            & np.isfinite(ydot_ref)
        )
        point_ok = rows.reshape(-1, 2).all(axis=1)
        rows = np.repeat(point_ok, 2)  # a point is used with both rows or not at all
        if int(point_ok.sum()) < c.min_valid_points or not np.all(np.isfinite(J[rows])):
            return zero
        gain = c.gain if phase is Phase.TRACK else c.effective_settle_gain
        fed_forward = bool(np.any(ydot_ref[rows] != 0.0))  # a plan carries the arm (not classical IBUVS)
        if self._filter_state is not None:
            held = context.get_abstract_state(self._filter_state).get_value()
            # TRACK's own schedule needs a feedforward to carry the arm.
            if phase is Phase.TRACK and c.track_noise_gain_px > 0.0 and fed_forward:
                gain = noise_scheduled_gain(gain, held.noise2, c.track_noise_gain_px, MIN_TRACK_NOISE_GAIN_FRACTION)
            else:
                gain = noise_scheduled_gain(gain, held.noise2, c.noise_gain_px)
            # The feedback acts on the filtered error (before the filter's first update in this
            # phase, on the still features' error); rows it has no value for keep the raw one.
            filtered = (held.error if held.phase == int(phase)
                        else self._seed_error(context, phase, y_ref, held.rest_periods))
            if filtered is not None:
                y = np.where(np.isfinite(filtered), y_ref + filtered, y)
        qdot = servo_law(
            y,
            y_ref,
            ydot_ref,
            rows,
            J,
            gain,
            sigma_threshold=c.sigma_threshold,
            max_damping=c.max_damping,
            max_feature_speed_px_per_s=c.max_feature_speed_px_per_s,
            # The feedforward is held over the period: J half a period ahead maps it to the
            # image's motion over the period (JacobianEstimate.J_ahead, the midpoint rule).
            # The feedback, and with it the classical law (no feedforward), keeps J now.
            J_feedforward=estimate.J_ahead if fed_forward else None,
        )
        # TRACK only: SETTLE waits for every joint to come to rest.
        if self._null_space is not None and c.null_space_gain > 0.0 and phase is Phase.TRACK:
            q = np.asarray(self._joint_state.Eval(context), dtype=float)[: self._n]
            if np.all(np.isfinite(q)):
                qdot = qdot + self._null_space.null_space_velocity(q, c.null_space_gain)
        return qdot

    def _holding(self, context) -> bool:
        return self._hold.HasValue(context) and float(self._hold.Eval(context)[0]) > 0.5

    def _update_filter(self, context, state) -> None:
        phase = self._read_phase(context)
        held: _FilterState = context.get_abstract_state(self._filter_state).get_value()
        frame = self._features_now(context)
        y = frame.point_vector()
        q = (np.asarray(self._joint_state.Eval(context), dtype=float)[: self._n]
             if self._joint_state.HasValue(context) else None)
        servoing = phase is not None and phase.servoing and not self._holding(context)
        same = servoing and held.phase == int(phase)
        noise2, samples, rest = held.noise2, held.noise_samples, 0
        anchor, anchor_q = frame, None if q is None else q.copy()
        if held.q is not None and q is not None:
            rest = held.rest_periods + 1 if np.all(np.abs(q - held.q) <= AT_REST_RAD) else 0
        if same_frame(frame, held.frame):
            # The same measurement again: nothing measured; the next new frame is compared
            # with the last one and with the joints then.
            anchor, anchor_q = held.frame, held.q
        elif held.frame is not None and held.q is not None and q is not None:
            predicted = None
            if rest >= NOISE_REST_PERIODS:
                predicted = np.zeros_like(y)
            elif rest == 0 and same:
                estimate: JacobianEstimate = self._jacobian.Eval(context)
                J = np.asarray(estimate.J, dtype=float)
                if estimate.initialized and J.shape == (y.size, self._n):
                    predicted = J @ (q - held.q)
            if predicted is not None:
                # A running mean over the first samples, then over NOISE_WINDOW_S.
                beta = max(self._noise_beta, 1.0 / (samples + 1))
                noise2, samples = measured_noise2(noise2, y - held.frame.point_vector(), predicted, beta), samples + 1
        kept = dict(frame=anchor, q=anchor_q, noise2=noise2, noise_samples=samples, rest_periods=rest)
        if not servoing:
            # The filter restarts; the noise measured so far is kept.
            state.get_mutable_abstract_state(self._filter_state).set_value(_FilterState(**kept))
            return
        y_ref = np.asarray(self._reference.Eval(context), dtype=float)
        previous = held.error if same else self._seed_error(context, phase, y_ref, held.rest_periods)
        state.get_mutable_abstract_state(self._filter_state).set_value(
            _FilterState(phase=int(phase), error=filter_error(previous, y - y_ref, self._filter_alpha), **kept)
        )

    def _seed_error(self, context, phase: Phase, y_ref: np.ndarray, rest_periods: int) -> np.ndarray | None:
        """Where TRACK's filter starts: the error of the still features (``still_features``), NaN
        where they are invalid; None (the raw error) in SETTLE, when that input is unconnected or
        when the arm has rested fewer than ``SEED_REST_PERIODS`` periods."""
        if phase is not Phase.TRACK or rest_periods < SEED_REST_PERIODS or not self._still.HasValue(context):
            return None
        still: ImageFeatures = self._still.Eval(context)
        if still.num_points != self._num_points:
            raise ValueError(f"still_features have {still.num_points} points, the controller was built for "
                             f"{self._num_points}")
        return still.point_vector() - y_ref

    def _calc_command(self, context, output) -> None:
        phase = self._read_phase(context)
        qdot = np.zeros(self._n)
        if self._holding(context):
            pass  # holding still
        elif phase is not None and phase.moves_by_supervisor:
            qdot = np.asarray(self._override.Eval(context), dtype=float)
        elif phase is not None and phase.servoing:
            qdot = self._servo(context, phase)
        qdot = limit_joint_velocity(qdot, self._v_limit)  # zeros if non-finite
        output.SetFromVector(qdot)

    def _calc_error(self, context, output) -> None:
        features = self._features_now(context)
        y_ref = np.asarray(self._reference.Eval(context), dtype=float)
        output.SetAtIndex(0, feature_error_rms(features.points, features.point_valid, y_ref))
