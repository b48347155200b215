"""HomographyEstimator: current and desired features -> H, H_inf, quality.

A thin LeafSystem over ``estimate_homographies`` (pure, tested without a
simulator), itself over ``uvs.systems.vision_geometry``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from uvs.systems.ports import TypedInputPort
from .features import ImageFeatures, empty_features
from .vision_geometry import (
    fit_homography,
    fit_infinite_homography,
    rotation_angle_deg,
    scale_homography,
    vanishing_point,
)

__all__ = ["HomographyEstimate", "HomographyEstimator", "HomographyQuality", "estimate_homographies"]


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


def estimate_homographies(
    current: ImageFeatures, desired: ImageFeatures, min_segments_per_direction: int = 2
) -> HomographyEstimate:
    """H and H_inf mapping the desired image to the current one, from the
    features valid in both; never raises for lack or degeneracy of features
    (it reports in ``quality``).

    Args:
        current, desired: features of the same target, row by row.
        min_segments_per_direction: valid edges needed per direction in each
            image for its vanishing point (>= 2).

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
        output_ports:
        - homography
        - infinite_homography
        - quality

    Input ports carry ``ImageFeatures``; only features valid in both images
    are used. Outputs: ``homography`` (3x3 ndarray, scaled so H - H_inf has
    rank 1), ``infinite_homography`` (3x3 ndarray, det 1), ``quality``
    (``HomographyQuality``). When the features do not allow an estimate the
    system does not raise: ``quality.ok`` is False with a ``reason`` and both
    matrices are NaN.

    The estimate is computed once per change of the inputs in a cache entry
    (``DeclareCacheEntry``, prerequisites: the two input ports) and the three
    outputs only copy their part of it. This is the Drake-idiomatic way to
    share one computation among several outputs: the cache tracks the
    dependency, so evaluating all three outputs of one context costs one
    estimate, and nothing is recomputed while the inputs are unchanged. The
    system is stateless; the estimate is pulled (computed only when some
    downstream system evaluates an output, e.g. the TrajectoryGenerator at a
    plan request).
    """

    def __init__(self, min_segments_per_direction: int = 2) -> None:
        super().__init__()
        if min_segments_per_direction < 2:
            raise ValueError("min_segments_per_direction must be at least 2")
        self._min_segments = int(min_segments_per_direction)
        model = empty_features(0)
        self._current = TypedInputPort(self, "current_features", model)
        self._desired = TypedInputPort(self, "desired_features", model)
        empty = _failed("not computed", 0, 0)
        self._estimate = self.DeclareCacheEntry(
            "homography estimate",
            ValueProducer(allocate=lambda: AbstractValue.Make(empty), calc=self._calc_estimate),
            prerequisites_of_calc={self._current.ticket(), self._desired.ticket()},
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
        value.set_value(estimate_homographies(current, desired, self._min_segments))

    def estimate(self, context) -> HomographyEstimate:
        """The cached estimate of this context (H, H_inf and quality)."""
        return self._estimate.Eval(context)

    def _calc_homography(self, context, output) -> None:
        output.set_value(self.estimate(context).H)

    def _calc_infinite_homography(self, context, output) -> None:
        output.set_value(self.estimate(context).H_inf)

    def _calc_quality(self, context, output) -> None:
        output.set_value(self.estimate(context).quality)
