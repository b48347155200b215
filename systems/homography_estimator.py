"""HomographyEstimator: current and desired features -> H, H_inf, quality.

A thin LeafSystem over ``estimate_homographies`` (pure, tested without a
simulator), itself over ``uvs.systems.vision_geometry`` (H_inf from vanishing
points) and, where given, an estimated camera model (H_inf from the two views'
poses, see ``model_infinite_homography``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from uvs.systems.ports import TypedInputPort
from .camera_model import CameraModel, solve_marks_pose
from .features import ImageFeatures, empty_features
from .jacobian_estimator import JacobianEstimate
from .vision_geometry import (
    fit_homography,
    fit_infinite_homography,
    normalize_infinite_homography,
    rotation_angle_deg,
    scale_homography,
    vanishing_point,
)

__all__ = ["HomographyEstimate", "HomographyEstimator", "HomographyQuality", "estimate_homographies",
           "model_infinite_homography"]

# A camera model whose poses reproject the marks above this (px RMS) is not used for
# H_inf (the rule the Supervisor applies to the model's hand-eye term).
MODEL_MAX_RMS_PX = 3.0


@dataclass(frozen=True)
class HomographyQuality:
    """How (and whether) H and H_inf were estimated.

    Fields that were not computed (because an earlier step failed) are NaN.

    Attributes:
        ok: True when both H and H_inf were estimated.
        reason: empty when ok, else what went wrong, for a human.
        num_points: plane marks valid in both images (used for H).
        num_directions: rig directions with >= 2 valid edges in both images
            whose vanishing points could be computed (used for H_inf).
        homography_condition: sigma_1 / sigma_8 of H's conditioned DLT.
        infinite_homography_condition: same for H_inf.
        residual_rms_px, residual_max_px: |P0 - H P1| over the used marks.
        vanishing_residual_rms: RMS sine of the angle between the current
            vanishing points and H_inf times the desired ones (conditioned).
        rotation_angle_deg: rotation angle H_inf is conjugate to.
        infinite_homography_source: "vanishing points" or "camera model" (the
            model's poses of both views; see ``model_infinite_homography``).
        model_reason: why a camera model given was not used (empty otherwise).
    """

    ok: bool
    reason: str
    num_points: int
    num_directions: int
    homography_condition: float = math.nan
    infinite_homography_condition: float = math.nan
    residual_rms_px: float = math.nan
    residual_max_px: float = math.nan
    vanishing_residual_rms: float = math.nan
    rotation_angle_deg: float = math.nan
    infinite_homography_source: str = "vanishing points"
    model_reason: str = ""


@dataclass(frozen=True)
class HomographyEstimate:
    """H (desired -> current, scaled so H - H_inf has rank 1), H_inf
    (desired -> current, det 1) and their quality. When ``quality.ok`` is
    False both matrices are NaN-filled: consumers must check ``quality.ok``
    (the TrajectoryGenerator refuses to plan from non-finite matrices and
    says so in its status)."""

    H: np.ndarray
    H_inf: np.ndarray
    quality: HomographyQuality


_NAN33 = np.full((3, 3), np.nan)
_NAN33.setflags(write=False)


def _failed(reason: str, num_points: int, num_directions: int, **kw) -> HomographyEstimate:
    return HomographyEstimate(_NAN33, _NAN33, HomographyQuality(False, reason, num_points, num_directions, **kw))


def model_infinite_homography(
    model: CameraModel, current: ImageFeatures, desired: ImageFeatures, max_rms_px: float = MODEL_MAX_RMS_PX
) -> tuple[np.ndarray | None, str]:
    """H_inf (desired -> current, det 1) from an estimated camera model, or (None, why not).

    The model (K, the hand-eye transform and the marks, fitted by the
    JacobianEstimator to every probe and calibration sample) gives the tool
    pose at which it sees each view's marks (``solve_tool_pose``); the camera
    turned by ``R = R_WC0^T R_WC1`` between them, and ``H_inf = K R K^-1``. Its
    error is that of two poses from all the marks at once, not that of
    vanishing points of short bars (measured at 1.0 px of noise on 16 random
    starts after IBUVS-R's calibration: the plan's largest error at a quarter,
    half and three quarters of the way 0.10-2.96 px, median ~0.3, against
    0.22-9.90, median ~1.9, from vanishing points; better on 15 of 16). Only the
    marks are used (``solve_marks_pose``).

    Args:
        model: a fitted camera model.
        current, desired: the two views' features (marks first, as the model's points).
        max_rms_px: a pose reprojecting its marks above this is not trusted.
    """
    poses = []
    for name, f in (("current", current), ("desired", desired)):
        X_WF, _, why = solve_marks_pose(model, f, max_rms_px, f"{name} pose")
        if X_WF is None:
            return None, why
        poses.append(X_WF @ model.X_FC)
    R = poses[0][:3, :3].T @ poses[1][:3, :3]
    try:
        return normalize_infinite_homography(model.K @ R @ np.linalg.inv(model.K)), ""
    except (ValueError, np.linalg.LinAlgError) as e:
        return None, f"the model's K: {e}"


def estimate_homographies(
    current: ImageFeatures, desired: ImageFeatures, min_segments_per_direction: int = 2,
    camera_model: CameraModel | None = None, model_max_rms_px: float = MODEL_MAX_RMS_PX,
) -> HomographyEstimate:
    """H and H_inf mapping the desired image to the current one, from the
    features valid in both; never raises for lack or degeneracy of features
    (it reports in ``quality``).

    H_inf comes from ``camera_model`` when one is given and its poses of both
    views reproject within ``model_max_rms_px`` (``model_infinite_homography``),
    else from the vanishing points of the rig's edges (``quality`` says which,
    and why not the model).

    Args:
        current, desired: features of the same target, row by row.
        min_segments_per_direction: valid edges needed per direction in each
            image for its vanishing point (>= 2).
        camera_model: an estimated camera model of these features, or None.
        model_max_rms_px: see ``model_infinite_homography``.

    Raises:
        ValueError: only for inconsistent inputs (different feature counts),
            which is a wiring error, not a vision failure.
    """
    if current.num_points != desired.num_points or current.num_segments != desired.num_segments:
        raise ValueError(
            f"current and desired features differ in size: {current.num_points} / {desired.num_points} "
            f"points, {current.num_segments} / {desired.num_segments} segments"
        )
    if not np.array_equal(current.segment_direction, desired.segment_direction):
        raise ValueError("current and desired features disagree on segment_direction")
    use = current.point_valid & desired.point_valid
    use &= np.all(np.isfinite(current.points), axis=1) & np.all(np.isfinite(desired.points), axis=1)
    num_points = int(use.sum())

    # Vanishing points: one per direction with enough valid edges in both.
    v_cur, v_des, ends_cur, ends_des = [], [], [], []
    seg_ok_cur = current.segment_valid & np.all(np.isfinite(current.segments), axis=(1, 2))
    seg_ok_des = desired.segment_valid & np.all(np.isfinite(desired.segments), axis=(1, 2))
    for d in np.unique(current.segment_direction):
        in_d = current.segment_direction == d
        sc = current.segments[in_d & seg_ok_cur]
        sd = desired.segments[in_d & seg_ok_des]
        if min(len(sc), len(sd)) < max(2, min_segments_per_direction):
            continue
        try:
            vc, vd = vanishing_point(sc), vanishing_point(sd)
        except ValueError:
            continue  # e.g. all edges of the direction on one image line
        v_cur.append(vc)
        v_des.append(vd)
        ends_cur.append(sc.reshape(-1, 2))
        ends_des.append(sd.reshape(-1, 2))
    num_directions = len(v_cur)

    if num_points < 4:
        return _failed(f"too few valid plane marks for H: {num_points} (need 4)", num_points, num_directions)
    try:
        fit = fit_homography(desired.points[use], current.points[use])
    except ValueError as e:
        return _failed(f"H: {e}", num_points, num_directions)
    h_kw = dict(
        homography_condition=fit.condition,
        residual_rms_px=fit.residual_rms_px,
        residual_max_px=fit.residual_max_px,
    )
    if camera_model is not None:
        H_inf, why = model_infinite_homography(camera_model, current, desired, model_max_rms_px)
        if H_inf is not None:
            try:
                H = scale_homography(fit.H, H_inf, desired.points[use])
            except ValueError as e:
                why = f"H scaled to the model's H_inf: {e}"
            else:
                H.setflags(write=False)
                H_inf.setflags(write=False)
                quality = HomographyQuality(
                    ok=True, reason="", num_points=num_points, num_directions=num_directions,
                    rotation_angle_deg=rotation_angle_deg(H_inf), infinite_homography_source="camera model", **h_kw,
                )
                return HomographyEstimate(H, H_inf, quality)
        h_kw["model_reason"] = why
    if num_directions < 4:
        return _failed(
            f"too few vanishing directions for H_inf: {num_directions} (need 4 with >= 2 valid edges each)",
            num_points,
            num_directions,
            **h_kw,
        )
    try:
        fit_inf = fit_infinite_homography(
            np.array(v_des),
            np.array(v_cur),
            image_points_from=np.vstack(ends_des),
            image_points_to=np.vstack(ends_cur),
        )
        H = scale_homography(fit.H, fit_inf.H_inf, desired.points[use])
        angle = rotation_angle_deg(fit_inf.H_inf)
    except ValueError as e:
        return _failed(f"H_inf: {e}", num_points, num_directions, **h_kw)
    quality = HomographyQuality(
        ok=True,
        reason="",
        num_points=num_points,
        num_directions=num_directions,
        infinite_homography_condition=fit_inf.condition,
        vanishing_residual_rms=fit_inf.residual_rms,
        rotation_angle_deg=angle,
        **h_kw,
    )
    H.setflags(write=False)
    H_inf = fit_inf.H_inf
    H_inf.setflags(write=False)
    return HomographyEstimate(H, H_inf, quality)


class HomographyEstimator(LeafSystem):
    """Estimates H and H_inf (desired -> current) from two feature sets.

    .. pydrake_system::

        name: HomographyEstimator
        input_ports:
        - current_features
        - desired_features
        - jacobian (with jacobian_model)
        output_ports:
        - homography
        - infinite_homography
        - quality

    Input ports carry ``ImageFeatures``; only features valid in both images
    are used. Built with ``jacobian_model`` (a JacobianEstimate of the right
    sizes), it also has an input ``jacobian`` (the JacobianEstimator's output):
    while that carries a fitted camera model, H_inf comes from the model's poses
    of the two views (``model_infinite_homography``), else from vanishing points. Outputs: ``homography`` (3x3 ndarray, scaled so H - H_inf has
    rank 1), ``infinite_homography`` (3x3 ndarray, det 1), ``quality``
    (``HomographyQuality``). When the features do not allow an estimate the
    system does not raise: ``quality.ok`` is False with a ``reason`` and both
    matrices are NaN.

    The estimate is computed once per change of the inputs in a cache entry
    (``DeclareCacheEntry``, prerequisites: the input ports) and the three
    outputs only copy their part of it. This is the Drake-idiomatic way to
    share one computation among several outputs: the cache tracks the
    dependency, so evaluating all three outputs of one context costs one
    estimate, and nothing is recomputed while the inputs are unchanged. The
    system is stateless; the estimate is pulled (computed only when some
    downstream system evaluates an output, e.g. the TrajectoryGenerator at a
    plan request).
    """

    def __init__(self, min_segments_per_direction: int = 2, jacobian_model: JacobianEstimate | None = None,
                 model_max_rms_px: float = MODEL_MAX_RMS_PX) -> None:
        """
        Args:
            min_segments_per_direction: valid edges per direction for its vanishing point.
            jacobian_model: a model value of the ``jacobian`` input (e.g.
                ``JacobianEstimate.uninitialized(num_points, num_joints)``); None:
                no such input, H_inf from vanishing points only.
            model_max_rms_px: see ``model_infinite_homography``.
        """
        super().__init__()
        if min_segments_per_direction < 2:
            raise ValueError("min_segments_per_direction must be at least 2")
        if not model_max_rms_px > 0:
            raise ValueError(f"model_max_rms_px must be positive, got {model_max_rms_px!r}")
        self._min_segments = int(min_segments_per_direction)
        self._model_max_rms_px = float(model_max_rms_px)
        model = empty_features(0)
        self._current = TypedInputPort(self, "current_features", model)
        self._desired = TypedInputPort(self, "desired_features", model)
        self._jacobian = TypedInputPort(self, "jacobian", jacobian_model) if jacobian_model is not None else None
        empty = _failed("not computed", 0, 0)
        tickets = {self._current.ticket(), self._desired.ticket()}
        if self._jacobian is not None:
            tickets.add(self._jacobian.ticket())
        self._estimate = self.DeclareCacheEntry(
            "homography estimate",
            ValueProducer(allocate=lambda: AbstractValue.Make(empty), calc=self._calc_estimate),
            prerequisites_of_calc=tickets,
        )
        deps = {self._estimate.ticket()}
        self.DeclareAbstractOutputPort(
            "homography", lambda: AbstractValue.Make(_NAN33.copy()), self._calc_homography, deps
        )
        self.DeclareAbstractOutputPort(
            "infinite_homography", lambda: AbstractValue.Make(_NAN33.copy()), self._calc_infinite_homography, deps
        )
        self.DeclareAbstractOutputPort(
            "quality", lambda: AbstractValue.Make(empty.quality), self._calc_quality, deps
        )

    def _calc_estimate(self, context, value) -> None:
        current = self._current.Eval(context) if self._current.HasValue(context) else None
        desired = self._desired.Eval(context) if self._desired.HasValue(context) else None
        if current is None or desired is None:
            missing = "current_features" if current is None else "desired_features"
            value.set_value(_failed(f"input port {missing} is not connected", 0, 0))
            return
        camera_model = None
        if self._jacobian is not None and self._jacobian.HasValue(context):
            camera_model = getattr(self._jacobian.Eval(context), "model", None)
        value.set_value(estimate_homographies(current, desired, self._min_segments, camera_model,
                                              self._model_max_rms_px))

    def estimate(self, context) -> HomographyEstimate:
        """The cached estimate of this context (H, H_inf and quality)."""
        return self._estimate.Eval(context)

    def _calc_homography(self, context, output) -> None:
        output.set_value(self.estimate(context).H)

    def _calc_infinite_homography(self, context, output) -> None:
        output.set_value(self.estimate(context).H_inf)

    def _calc_quality(self, context, output) -> None:
        output.set_value(self.estimate(context).quality)
