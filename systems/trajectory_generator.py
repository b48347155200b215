"""TrajectoryGenerator: freezes an image-space plan on request and plays it
back as reference features y*(t) and their velocity ydot*(t).

A thin LeafSystem over ``make_trajectory_plan`` (eq. 12 / eq. 20) and the
pure time-scaling functions below (tested without a simulator).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from uvs.systems.immutable import Immutable, replace

from .camera_model import intrinsic_matrix
from .features import ImageFeatures, empty_features
from .vision_geometry import (
    _value_errors,
    DEFAULT_MAX_ROTATION_DEG,
    ImageTrajectoryPlan,
    VISIBILITY_LAGS,
    VISIBILITY_RETREATS,
    VISIBILITY_TURNS_DEG,
    make_visible_trajectory_plan,
    refined_grid_max,
)
from uvs.systems.ports import TypedInputPort

__all__ = [
    "PlanStatus",
    "TimeScaling",
    "TrajectoryGenerator",
    "TrajectoryGeneratorConfig",
    "blended_reference",
    "image_speed_bound",
    "peak_image_rate",
    "plan_duration",
    "reference_velocity",
    "start_offset",
    "time_scaling",
    "time_scaling_peak_rate",
]

TimeScaling = Literal["quintic", "cubic"]

#: What ``reference_velocity`` can give (see :class:`TrajectoryGeneratorConfig`).
VELOCITY_KINDS = ("period", "start", "instant")


def time_scaling(kind: TimeScaling, tau: float) -> tuple[float, float]:
    """Path parameter s(tau) and ds/dtau on normalized time tau in [0, 1]
    (clamped outside), both with zero velocity at tau = 0 and tau = 1.

    "quintic": s = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero acceleration at the
    ends too); "cubic": s = 3 tau^2 - 2 tau^3.
    """
    t = min(max(float(tau), 0.0), 1.0)
    if kind == "quintic":
        return t**3 * (10.0 - 15.0 * t + 6.0 * t * t), 30.0 * t * t * (1.0 - t) ** 2
    if kind == "cubic":
        return t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t)
    raise ValueError(f"unknown time scaling {kind!r} (use 'quintic' or 'cubic')")


def time_scaling_peak_rate(kind: TimeScaling) -> float:
    """max ds/dtau of ``time_scaling`` (at tau = 1/2)."""
    if kind == "quintic":
        return 15.0 / 8.0
    if kind == "cubic":
        return 1.5
    raise ValueError(f"unknown time scaling {kind!r} (use 'quintic' or 'cubic')")


@dataclass(frozen=True)
class TrajectoryGeneratorConfig:
    """How a frozen plan is played back.

    Attributes:
        max_image_speed_px_per_s: bound on every feature's image speed when the
            features are measured clean (input ``feature_noise_px`` at most
            ``noisy_above_px``); the duration is the shortest that respects it
            (see ``plan_duration``). 90 px/s (4.5 px per 20 Hz period) against 60
            px/s, measured side by side, makes TRACK a third shorter and keeps
            exact-feature paths straight (100 random admissible starts: all
            converged, planned path p95 1.0020 / 1.0023 for IBUVS-C / -R against
            1.0015 / 1.0011, max 1.0048 / 1.0077 against 1.0034 / 1.0034).
        noisy_image_speed_px_per_s: the bound otherwise: features measured
            noisier, or not measured (``feature_noise_px`` unconnected or NaN);
            never above ``max_image_speed_px_per_s`` (a lower clean bound holds for
            noisy features too).
            At 90 px/s detector noise bows the paths: rendered Case I / II at 0.5
            px, planned-frame paths 1.028 / 1.096 / 1.033 / 1.088 (C, R, C, R)
            against 1.011 / 1.043 / 1.012 / 1.056 at 60 (the feedforward through a
            J that is off along its weak directions moves the frame sideways at a
            rate that grows with the pace; the feedback's does not).
        noisy_above_px: features whose measured noise (``feature_noise_px``, e.g.
            the JacobianEstimator's camera-model reprojection RMS) is above this
            are noisy.
        min_duration_s: the duration is never shorter than this.
        time_scaling: "quintic" or "cubic" s(t), zero velocity at both ends.
        max_rotation_deg: refuse plans whose rotation is closer to 180 deg.
        keep_in_view_px: every planned point keeps this far inside the image;
            when the shortest path (the paper's) does not, the plan keeps its
            straight line and geodesic but times the rotation against the
            translation otherwise (the frame turns later or earlier on its way),
            and only when no such timing keeps the view, the least detour that
            does (the planned frame backs away along its optical axis while it
            turns; ``make_visible_trajectory_plan``).
        visibility: False plans the shortest path always (the paper's method).
        velocity: what ``reference_velocity`` gives, for a command held over
            the control period T (a zero-order hold). "period" (default): the
            plan's direction at the middle of the period, dy*/ds at s(t + T/2),
            at the pace it keeps over the period, (s(t + T) - s(t)) / T. Mapped
            through the image Jacobian at the middle of the period
            (``JacobianEstimate.J_ahead``, which ServoController uses), the held
            command lands on y*(t + T) up to third order in T: the midpoint rule.
            "start": the direction at s(t) at that pace, for a controller that
            maps through J at the start of the period. The first-order errors of
            the two halves nearly cancel there (the plan's image curves much as a
            held joint velocity bends it), but not entirely: exact features, 20 Hz,
            a 51 deg turn over an 18 mm line, IBUVS-R fell 0.57 px behind and its
            tool path was 1.021 x the line ("period": 0.05 px, 1.0004); either
            half alone is far worse (1.19 and 1.58). "instant": dy*/dt at t, for a
            continuous-time controller; held over a period it falls behind while
            the plan accelerates (half a period of lag), which the feedback then
            turned into an overshoot past the end of the line (4.6 mm, 1.5 %, on a
            0.29 m IBUVS-C move at 20 Hz with exact features).
        start_at_current_image: with ``current_features`` connected, play each plan
            as y*(s) + (1 - s) r, r the current features less the plan's start H P1
            (:func:`start_offset`): the reference starts on the features the plan
            was made from and ends on the taught image. Under 0.5 px of noise the
            residual r is 0.18-0.24 px RMS (Case I, seeds 0-3), which along the
            image Jacobian's weak directions (a planar target's tilt against a
            shift) is millimetres of the arm, and a feedback that closes it at
            the start moves the arm that way. Its share is small next to the
            controller's (``still_features``): on 40 random starts at 0.5 px,
            against the same version with False, planned-frame paths shorter on
            19 / 22 (IBUVS-C / -R), longer on 14, median -0.001 / -0.002.
            False: the plan starts at H P1.
    """

    max_image_speed_px_per_s: float = 90.0
    noisy_image_speed_px_per_s: float = 60.0
    noisy_above_px: float = 0.15
    min_duration_s: float = 3.0
    time_scaling: TimeScaling = "quintic"
    max_rotation_deg: float = DEFAULT_MAX_ROTATION_DEG
    keep_in_view_px: float = 10.0
    visibility: bool = True
    velocity: Literal["period", "start", "instant"] = "period"
    start_at_current_image: bool = True

    def __post_init__(self) -> None:
        if not self.max_image_speed_px_per_s > 0:
            raise ValueError(f"max_image_speed_px_per_s: must be positive, got {self.max_image_speed_px_per_s}")
        if not self.noisy_image_speed_px_per_s > 0:
            raise ValueError(f"noisy_image_speed_px_per_s: must be positive, got {self.noisy_image_speed_px_per_s}")
        if not (self.noisy_above_px >= 0 and math.isfinite(self.noisy_above_px)):
            raise ValueError(f"noisy_above_px: must be finite and >= 0, got {self.noisy_above_px}")
        if not (self.min_duration_s > 0 and math.isfinite(self.min_duration_s)):
            raise ValueError(f"min_duration_s: must be positive and finite, got {self.min_duration_s}")
        if self.time_scaling not in ("quintic", "cubic"):
            raise ValueError(f"time_scaling: must be 'quintic' or 'cubic', got {self.time_scaling!r}")
        if not 0 < self.max_rotation_deg < 180:
            raise ValueError(f"max_rotation_deg: must lie in (0, 180), got {self.max_rotation_deg}")
        if not (0 <= self.keep_in_view_px < 100):
            raise ValueError(f"keep_in_view_px: must lie in [0, 100), got {self.keep_in_view_px}")
        if not isinstance(self.visibility, bool):
            raise ValueError(f"visibility: must be true or false, got {self.visibility!r}")
        if self.velocity not in VELOCITY_KINDS:
            raise ValueError(f"velocity: must be one of {', '.join(VELOCITY_KINDS)}, got {self.velocity!r}")
        if not isinstance(self.start_at_current_image, bool):
            raise ValueError(f"start_at_current_image: must be true or false, got {self.start_at_current_image!r}")


def reference_velocity(
    plan: ImageTrajectoryPlan,
    s_of_t: Callable[[float], tuple[float, float]],
    t: float,
    period_s: float,
    kind: Literal["period", "start", "instant"] = "period",
    offset: np.ndarray | None = None,
) -> np.ndarray:
    """The feedforward image velocity (N, 2) of a plan at time t, in px/s.

    Args:
        plan: the frozen plan, y*(s).
        s_of_t: t -> (s, ds/dt) of its playback (s held at 0 before and at 1 after it).
        t: now.
        period_s: T, the control period.
        kind: "period": dy*/ds at s(t + T/2) times (s(t + T) - s(t)) / T, the
            plan's direction at the middle of the coming period at the pace it
            keeps over the period; "start": the same at s(t); "instant": dy*/ds
            ds/dt at t (see :class:`TrajectoryGeneratorConfig`).
        offset: (N, 2) r of a reference played as y*(s) + (1 - s) r
            (:func:`blended_reference`, r from :func:`start_offset`): its
            velocity is dy*/ds - r at the same pace. None: zero.
    """
    if kind not in VELOCITY_KINDS:
        raise ValueError(f"kind: must be one of {', '.join(VELOCITY_KINDS)}, got {kind!r}")
    if not (period_s > 0 and math.isfinite(period_s)):
        raise ValueError(f"period_s: must be positive and finite, got {period_s}")
    r = 0.0 if offset is None else np.asarray(offset, dtype=float)
    s0, ds_dt = s_of_t(t)
    if kind == "instant":
        return (plan.derivative_at(s0) - r) * ds_dt
    s1, _ = s_of_t(t + period_s)
    direction_at = s0 if kind == "start" else s_of_t(t + 0.5 * period_s)[0]
    return (plan.derivative_at(direction_at) - r) * ((s1 - s0) / period_s)


def start_offset(plan: ImageTrajectoryPlan, current: np.ndarray) -> np.ndarray:
    """r = current - y*(0) per planned point, zero where ``current`` is not finite.

    A plan starts at H P1, the current image up to the homography's residual. Under
    detector noise that residual is noise (of the current and the taught frames)
    spread over the points, and along the image Jacobian's weak directions (a planar
    target's tilt against a shift) a few tenths of a pixel are millimetres of the
    arm, which a feedback closing it at the start moves. Played as
    y*(s) + (1 - s) r (:func:`blended_reference`), the reference starts where the
    features are and still ends on the taught image.

    Args:
        plan: the frozen plan, P points (the plane marks, then any off-plane points).
        current: (P, 2) the same points in the features the plan was made from
            (NaN: not seen).
    """
    current = np.asarray(current, dtype=float).reshape(-1, 2)
    r = current - plan.evaluate_at(0.0)
    return np.where(np.isfinite(r), r, 0.0)


def blended_reference(plan: ImageTrajectoryPlan, s: float, offset: np.ndarray | None) -> np.ndarray:
    """(N, 2) y*(s) + (1 - s) r: the plan with its start offset r faded out by s = 1."""
    y = plan.evaluate_at(s)
    return y if offset is None else y + (1.0 - s) * np.asarray(offset, dtype=float)


@_value_errors
def peak_image_rate(plan: ImageTrajectoryPlan, kind: TimeScaling, num_samples: int = 257) -> float:
    """The fastest feature's image speed over the playback, in px per unit of
    normalized time: max over tau of max_i |dP_i/ds| at s(tau), times ds/dtau.

    A playback of duration T moves no feature faster than this / T px/s. The
    feature speed |dP/ds| and the time scaling's rate ds/dtau peak at different
    places in general (a turn's outer marks are fastest where the plan starts
    or ends, ds/dtau at tau = 1/2), so this is up to ``time_scaling_peak_rate``
    times ``max_image_speed`` and often less. A grid of ``num_samples`` values
    of tau, then a bounded scalar refinement around the best sample.
    """
    if num_samples < 3:
        raise ValueError("num_samples must be at least 3")
    tau = np.linspace(0.0, 1.0, int(num_samples))
    s, rate = np.array([time_scaling(kind, ti) for ti in tau]).T
    speed = np.linalg.norm(plan.derivative(s), axis=2).max(axis=1) * rate

    def rate_at(ti: float) -> float:
        si, ri = time_scaling(kind, ti)
        return float(np.linalg.norm(plan.derivative_at(si), axis=1).max()) * ri

    return refined_grid_max(tau, speed, rate_at)


def image_speed_bound(config: TrajectoryGeneratorConfig, feature_noise_px: float = math.nan) -> float:
    """The image speed bound for features of this measured noise (px RMS; NaN: not
    measured): ``max_image_speed_px_per_s`` when it is at most ``noisy_above_px``,
    else ``noisy_image_speed_px_per_s`` (at most the former)."""
    if math.isfinite(feature_noise_px) and feature_noise_px <= config.noisy_above_px:
        return config.max_image_speed_px_per_s
    return min(config.noisy_image_speed_px_per_s, config.max_image_speed_px_per_s)


def plan_duration(
    plan: ImageTrajectoryPlan, config: TrajectoryGeneratorConfig, image_speed_px_per_s: float | None = None
) -> float:
    """max(min_duration, ``peak_image_rate`` / image speed bound): the shortest
    duration for which no planned feature y*(t) exceeds the speed bound at any time.
    The bound is ``image_speed_px_per_s``, or None: ``max_image_speed_px_per_s``.

    The bound is on y*(t). The "period" feedforward (``reference_velocity``) is the
    plan's direction at the pace over the coming control period, which near a peak
    that the pace is still climbing to can exceed it by a percent or two."""
    bound = config.max_image_speed_px_per_s if image_speed_px_per_s is None else float(image_speed_px_per_s)
    if not bound > 0:
        raise ValueError(f"image_speed_px_per_s: must be positive, got {image_speed_px_per_s}")
    return max(config.min_duration_s, peak_image_rate(plan, config.time_scaling) / bound)


@dataclass(frozen=True)
class PlanStatus:
    """What the generator is doing at the context's time.

    Attributes:
        plan_id: number of plans frozen so far (0: none yet; the reference is
            then the desired features with zero velocity).
        request: last plan_request value seen.
        frame: "camera" or "tool".
        start_time: when the current plan started (NaN before the first).
        duration: its duration in s (NaN before the first).
        s: path parameter now (0 before the first plan, 1 after the end).
        active: a plan is being played (start <= t < start + duration).
        finished: the current plan has ended (the reference holds P1).
        ok: the last request produced a plan.
        reason: why the last request did not produce a plan ("" if it did).
        failures: requests that did not produce a plan so far.
        rotation_angle_deg: rotation of the current plan (NaN before).
        kind: "shortest" (the paper's path) or "visibility" (the detour that
            keeps the features in view); "" before the first plan.
        retreat: the visibility plan's retreat (fraction of the depth; 0 shortest).
        rotation_lag: the visibility plan's timing of the rotation against the
            translation along the same line and geodesic (0: in step; > 0 the
            rotation lags, < 0 the translation; ``plan_timing``).
        turn_deg: the visibility plan's turn off the geodesic, its peak angle in
            deg (0: along the geodesic; ``make_trajectory_plan``'s ``turn``).
        view_margin_px: the current plan's predicted smallest distance of a
            point from the border (NaN before).
        shortest_margin_px: the shortest path's (negative: it left the view).
        image_speed_px_per_s: the image speed bound the current plan is timed
            at (``image_speed_bound``; NaN before the first plan).
        feature_noise_px: the ``feature_noise_px`` input when it was frozen (NaN:
            unconnected or not measured).
    """

    plan_id: int
    request: float
    frame: str
    start_time: float
    duration: float
    s: float
    active: bool
    finished: bool
    ok: bool
    reason: str
    failures: int
    rotation_angle_deg: float
    kind: str = ""
    retreat: float = 0.0
    rotation_lag: float = 0.0
    turn_deg: float = 0.0
    view_margin_px: float = math.nan
    shortest_margin_px: float = math.nan
    image_speed_px_per_s: float = math.nan
    feature_noise_px: float = math.nan

    @classmethod
    def none(cls, frame: str = "camera") -> "PlanStatus":
        """No request seen and no plan yet (also a port's model value)."""
        return cls(plan_id=0, request=0.0, frame=frame, start_time=math.nan, duration=math.nan, s=0.0,
                   active=False, finished=False, ok=True, reason="", failures=0, rotation_angle_deg=math.nan)


@dataclass(frozen=True)
class _GeneratorState(Immutable):
    """The frozen plan, kept in the Context's abstract state."""

    last_request: float = 0.0
    plan: ImageTrajectoryPlan | None = None
    rows: np.ndarray | None = None  # output point index of each planned point
    plan_id: int = 0
    start_time: float = math.nan
    duration: float = math.nan
    ok: bool = True
    reason: str = "waiting for a plan request"
    failures: int = 0
    kind: str = ""
    view_margin_px: float = math.nan
    shortest_margin_px: float = math.nan
    image_speed_px_per_s: float = math.nan
    feature_noise_px: float = math.nan
    offset: np.ndarray | None = None  # (len(rows), 2) start offset r (start_at_current_image)


class TrajectoryGenerator(LeafSystem):
    """Plays back an image-space plan of the shortest camera or tool motion.

    .. pydrake_system::

        name: TrajectoryGenerator
        input_ports:
        - homography
        - infinite_homography
        - desired_features
        - hand_eye_term
        - plan_request
        - current_features (optional; needed to plan off-plane points)
        - feature_noise_px (optional)
        - camera_intrinsics (optional)
        output_ports:
        - reference_features
        - reference_velocity
        - plan_status

    Inputs: ``homography`` and ``infinite_homography`` (3x3 ndarrays,
    desired -> current, e.g. from HomographyEstimator), ``desired_features``
    (ImageFeatures: the taught image; its valid plane marks, at least 4, are
    planned, and an invalid one has a NaN reference), ``hand_eye_term`` ((N, 3) ndarray x,
    only read when frame="tool"; may stay unconnected for "camera"),
    ``current_features`` (ImageFeatures with the N plane marks, optional: the
    features the plan is made from, e.g. FeatureAverager's still frames; read
    for the start offset, and needed when off-plane points are planned:
    ``num_off_plane`` > 0 and ``plan_off_plane``),
    ``plan_request`` (vector of size 1) and ``feature_noise_px`` (vector of size
    1, optional): the features' measured noise in px RMS, which picks the image
    speed bound of each new plan (``image_speed_bound``: the clean bound at or
    below ``config.noisy_above_px``, the noisy one above it, unconnected or NaN),
    ``camera_intrinsics`` (vector of size 5, optional): an estimate of (fx, fy, cx,
    cy, skew), e.g. the JacobianEstimator's ``model_intrinsics``, used only by visibility
    plans: to draw a turn off the geodesic, and as a retreat's principal point (unconnected,
    not finite or fx, fy <= 0: the principal point at the image centre and
    fx = fy = (width + height) / 4; see ``make_visible_trajectory_plan``).

    Planning: every ``period_s`` (and at initialization) an
    unrestricted update reads ``plan_request``; when its value *increases*
    (a rising 0 -> 1 edge, or a new, larger request id) it freezes a new plan
    from the present H, H_inf (eq. 12 for frame="camera", eq. 20 for
    frame="tool") and starts it at that time. That is how re-planning from the
    current image works: request again and the new plan starts from the image
    seen now. A request that cannot be planned (non-finite H, rotation near
    180 deg, point behind the camera, missing hand-eye term...) does not raise:
    the previous plan (if any) keeps playing and ``plan_status`` says why.

    Outputs: ``reference_features`` y*(t) = [u0, v0, u1, v1, ...] (2N), from
    s(t) = time_scaling((t - start) / duration), and ``reference_velocity``
    in px/s, the feedforward: by default the plan's direction at the middle of
    the coming control period at the pace it keeps over the period, for a
    command held over the period and mapped through J there (at its start with
    ``config.velocity = "start"``, dy*/dt with ``"instant"``; see
    :func:`reference_velocity`); ``plan_status`` (PlanStatus). Before the first plan
    both hold the desired features with zero velocity; after a plan ends they
    hold its end point (the desired features) with zero velocity. A plan starts
    at H P1, which equals the current image up to H's residual; with
    ``current_features`` connected (and ``config.start_at_current_image``) that
    residual is faded out over the plan (:func:`blended_reference`), so that the
    reference starts on the current features.

    The frozen plan lives in the Context (abstract state), so contexts are
    independent; the system holds no mutable Python state. The outputs depend
    on time, state and desired_features only (no direct feedthrough from
    homography, infinite_homography, hand_eye_term or plan_request).
    """

    def __init__(
        self,
        num_points: int,
        frame: Literal["camera", "tool"] = "camera",
        config: TrajectoryGeneratorConfig | None = None,
        num_off_plane: int = 0,
        plan_off_plane: bool = True,
        period_s: float = 0.05,
    ) -> None:
        """
        Args:
            num_points: N, plane marks (planned by eq. 12 / eq. 20).
            frame: "camera" (IBUVS-C) or "tool" (IBUVS-R).
            config: playback settings.
            num_off_plane: M > 0 also plans the M rig-edge midpoints (plane +
                parallax; they need the ``current_features`` input), and the
                references then cover the servo features (``servo_features``):
                the N marks followed by the M midpoints. An edge invalid in the
                desired or current image at plan time gets a NaN reference.
            plan_off_plane: False leaves the off-plane references NaN while a plan
                plays (the servo then tracks the plane marks only) and holds them at
                the desired midpoints once it has ended (for settling).
            period_s: the control period: how often the plan request input is
                checked (the plan starts at the first check after the request),
                and the period T over which the feedforward keeps the plan's pace
                (``config.velocity`` "period", whose direction is taken at T / 2, or
                "start"): it must be the period of the controller's held command,
                and the JacobianEstimator's ``period_s`` (its ``J_ahead`` looks
                T / 2 ahead).
        """
        super().__init__()
        if frame not in ("camera", "tool"):
            raise ValueError(f"frame must be 'camera' (IBUVS-C, eq. 12) or 'tool' (IBUVS-R, eq. 20), got {frame!r}")
        if int(num_points) < 1:
            raise ValueError("num_points must be at least 1")
        self._n_plane = int(num_points)
        self._m = int(num_off_plane)
        if self._m < 0:
            raise ValueError("num_off_plane must be >= 0")
        self._n = self._n_plane + self._m
        self._plan_off_plane = bool(plan_off_plane)
        self._frame = frame
        self._config = config or TrajectoryGeneratorConfig()
        nan33 = np.full((3, 3), np.nan)
        self._H = TypedInputPort(self, "homography", nan33)
        self._H_inf = TypedInputPort(self, "infinite_homography", nan33.copy())
        self._desired = TypedInputPort(self, "desired_features", empty_features(0))
        self._hand_eye = TypedInputPort(self, "hand_eye_term", np.zeros((self._n_plane, 3))
        )
        self._current = TypedInputPort(self, "current_features", empty_features(0))
        self._request = self.DeclareVectorInputPort("plan_request", 1)
        self._noise = self.DeclareVectorInputPort("feature_noise_px", 1)
        self._intrinsics = self.DeclareVectorInputPort("camera_intrinsics", 5)
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(_GeneratorState()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive and finite, got {period_s}")
        self._period_s = float(period_s)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period_s, 0.0, self._update)
        deps = {self.time_ticket(), self.abstract_state_ticket(self._state_index), self._desired.ticket()}
        self.DeclareVectorOutputPort(
            "reference_features", BasicVector(2 * self._n), self._calc_reference, prerequisites_of_calc=deps
        )
        self.DeclareVectorOutputPort(
            "reference_velocity", BasicVector(2 * self._n), self._calc_velocity, prerequisites_of_calc=deps
        )
        self.DeclareAbstractOutputPort(
            "plan_status",
            lambda: AbstractValue.Make(self._status(_GeneratorState(), 0.0)),
            self._calc_status,
            prerequisites_of_calc={self.time_ticket(), self.abstract_state_ticket(self._state_index)},
        )

    @property
    def frame(self) -> str:
        return self._frame

    @property
    def config(self) -> TrajectoryGeneratorConfig:
        return self._config

    @property
    def num_points(self) -> int:
        return self._n

    # ---- planning (unrestricted update) -------------------------------

    def _request_value(self, context) -> float:
        if not self._request.HasValue(context):
            return 0.0
        value = float(self._request.Eval(context)[0])
        return value if math.isfinite(value) else 0.0

    def _feature_noise(self, context) -> float:
        """The measured feature noise (px RMS), NaN when the port is unconnected."""
        if not self._noise.HasValue(context):
            return math.nan
        return float(self._noise.Eval(context)[0])

    def _intrinsics_guess(self, context) -> np.ndarray | None:
        """K from the ``camera_intrinsics`` input, None when unconnected or not finite."""
        if not self._intrinsics.HasValue(context):
            return None
        k = np.asarray(self._intrinsics.Eval(context), dtype=float)
        if not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
            return None
        return intrinsic_matrix(k)

    def _desired_features(self, context) -> ImageFeatures:
        desired = self._desired.Eval(context)
        if desired.num_points != self._n_plane or (self._m and desired.num_segments != self._m):
            raise ValueError(
                f"desired_features has {desired.num_points} points and {desired.num_segments} edges, the "
                f"generator was built for {self._n_plane} points and {self._m} off-plane points"
            )
        return desired

    def _freeze(self, context):
        """A new plan from the present inputs, and the output point of each planned point
        (raises ValueError if impossible)."""
        for port in (self._H, self._H_inf, self._desired):
            if not port.HasValue(context):
                raise ValueError(f"input port {port.get_name()} is not connected")
        desired = self._desired_features(context)
        # The plane marks of the taught image are planned; one it lacks (hidden there) is not.
        plane = np.flatnonzero(np.asarray(desired.point_valid, dtype=bool) & np.all(np.isfinite(desired.points), axis=1))
        if plane.size < 4:
            raise ValueError(f"desired features: {plane.size} of {self._n_plane} plane marks valid, the plan needs 4")
        x = None
        if self._frame == "tool":
            if not self._hand_eye.HasValue(context):
                raise ValueError("input port hand_eye_term is not connected (needed for frame='tool')")
            x = np.asarray(self._hand_eye.Eval(context), dtype=float)[plane]
            if not np.all(np.isfinite(x)):
                bad = plane[~np.all(np.isfinite(x), axis=1)]
                raise ValueError(f"hand_eye_term: not finite for the taught marks {bad.tolist()}")
        rows = plane
        off = {}
        current = self._current.Eval(context) if self._current.HasValue(context) else None
        if current is not None and current.num_points != self._n_plane:
            raise ValueError(f"current_features: {current.num_points} points, the generator was built for "
                             f"{self._n_plane}")
        current_rows = None if current is None else current.point_vector().reshape(-1, 2)[plane]
        if self._m and self._plan_off_plane:
            if current is None:
                raise ValueError("input port current_features is not connected (needed for off-plane points)")
            use = np.flatnonzero(np.asarray(desired.segment_valid) & np.asarray(current.segment_valid))
            if use.size:
                off = dict(
                    p_desired_off_plane=desired.segments[use].mean(axis=1),
                    p_current_off_plane=current.segments[use].mean(axis=1),
                )
                rows = np.concatenate([rows, self._n_plane + use])
                current_rows = np.vstack([current_rows, off["p_current_off_plane"]])
        c = self._config
        chosen = make_visible_trajectory_plan(
            np.asarray(self._H.Eval(context), dtype=float),
            np.asarray(self._H_inf.Eval(context), dtype=float),
            desired.points[plane],
            x,
            image_size=desired.image_size,
            margin_px=c.keep_in_view_px,
            retreats=() if not c.visibility else VISIBILITY_RETREATS,
            lags=() if not c.visibility else VISIBILITY_LAGS,
            turns_deg=() if not c.visibility else VISIBILITY_TURNS_DEG,
            intrinsics_guess=self._intrinsics_guess(context),
            max_rotation_deg=c.max_rotation_deg,
            **off,
        )
        rows.setflags(write=False)
        offset = None
        if c.start_at_current_image and current_rows is not None:
            offset = start_offset(chosen.plan, current_rows)
            offset.setflags(write=False)
        return chosen, rows, offset

    def _update(self, context, state) -> None:
        old: _GeneratorState = context.get_abstract_state(self._state_index).get_value()
        request = self._request_value(context)
        if request == old.last_request:
            return
        if request < old.last_request:
            new = replace(old, last_request=request)
        else:
            try:
                chosen, rows, offset = self._freeze(context)
                plan = chosen.plan
                noise = self._feature_noise(context)
                speed = image_speed_bound(self._config, noise)
                duration = plan_duration(plan, self._config, speed)
            except ValueError as e:
                new = replace(
                    old, last_request=request, ok=False, reason=f"plan request {request:g}: {e}", failures=old.failures + 1
                )
            else:
                new = _GeneratorState(
                    last_request=request,
                    plan=plan,
                    rows=rows,
                    plan_id=old.plan_id + 1,
                    start_time=float(context.get_time()),
                    duration=float(duration),
                    ok=True,
                    reason="",
                    failures=old.failures,
                    kind=chosen.kind,
                    view_margin_px=chosen.margin_px,
                    shortest_margin_px=chosen.shortest_margin_px,
                    image_speed_px_per_s=speed,
                    feature_noise_px=noise,
                    offset=offset,
                )
        state.get_mutable_abstract_state(self._state_index).set_value(new)

    # ---- playback (outputs) -------------------------------------------

    def _s(self, st: _GeneratorState, t: float) -> tuple[float, float]:
        """s and ds/dt of the frozen plan at time t."""
        if st.plan is None:
            return 0.0, 0.0
        s, ds_dtau = time_scaling(self._config.time_scaling, (t - st.start_time) / st.duration)
        if not st.start_time <= t <= st.start_time + st.duration:
            ds_dtau = 0.0
        return s, ds_dtau / st.duration

    def _state(self, context) -> _GeneratorState:
        return context.get_abstract_state(self._state_index).get_value()

    def _desired_servo_points(self, context) -> np.ndarray:
        desired = self._desired_features(context)
        points = np.where(np.asarray(desired.point_valid, dtype=bool)[:, None], desired.points, np.nan)
        if self._m:
            points = np.vstack([points, np.where(desired.segment_valid[:, None], desired.segments.mean(axis=1), np.nan)])
        return points

    def _calc_reference(self, context, output) -> None:
        st = self._state(context)
        if st.plan is None:
            y = self._desired_servo_points(context)
        else:
            s, _ = self._s(st, context.get_time())
            y = np.full((self._n, 2), np.nan)
            if s >= 1.0 and not self._plan_off_plane:
                y = self._desired_servo_points(context)
            y[st.rows] = blended_reference(st.plan, s, st.offset)
        output.SetFromVector(np.asarray(y, dtype=float).reshape(-1))

    def _calc_velocity(self, context, output) -> None:
        st = self._state(context)
        ydot = np.zeros((self._n, 2))
        if st.plan is not None:
            ydot = np.full((self._n, 2), np.nan)
            ydot[st.rows] = reference_velocity(st.plan, lambda t: self._s(st, t), context.get_time(),
                                               self._period_s, self._config.velocity, st.offset)
        output.SetFromVector(ydot.reshape(-1))

    def _status(self, st: _GeneratorState, t: float) -> PlanStatus:
        s, _ = self._s(st, t)
        has = st.plan is not None
        return PlanStatus(
            plan_id=st.plan_id,
            request=st.last_request,
            frame=self._frame,
            start_time=st.start_time,
            duration=st.duration,
            s=s if has else 0.0,
            active=bool(has and st.start_time <= t < st.start_time + st.duration),
            finished=bool(has and t >= st.start_time + st.duration),
            ok=st.ok,
            reason=st.reason,
            failures=st.failures,
            rotation_angle_deg=st.plan.rotation_angle_deg if has else math.nan,
            kind=st.kind,
            retreat=st.plan.retreat if has else 0.0,
            rotation_lag=st.plan.rotation_lag if has else 0.0,
            turn_deg=st.plan.turn_deg if has else 0.0,
            view_margin_px=st.view_margin_px,
            shortest_margin_px=st.shortest_margin_px,
            image_speed_px_per_s=st.image_speed_px_per_s,
            feature_noise_px=st.feature_noise_px,
        )

    def _calc_status(self, context, output) -> None:
        output.set_value(self._status(self._state(context), float(context.get_time())))
