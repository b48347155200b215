"""FeatureGate: rejects plane marks that the plane's homography says are outliers."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from uvs.systems.features import ImageFeatures
from uvs.systems.immutable import Immutable, replace
from uvs.systems.ports import TypedInputPort


@dataclass(frozen=True)
class FeatureGateConfig:
    """When a detected plane mark is an outlier.

    Attributes:
        enabled: False rejects no outlier (a mark the taught image lacks is
            still reported not seen: it has no goal).
        outlier_px: a mark farther than this from where the homography of the
            other marks (taught -> current image) puts it is an outlier (coplanar
            marks under a pinhole camera obey one homography exactly; detection
            noise is a fraction of a pixel).
        max_outliers: at most this many marks are rejected in one image (at least
            5 marks stay, so that the homography of the others is over-determined).
    """

    enabled: bool = True
    outlier_px: float = 4.0
    max_outliers: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled: must be true or false, got {self.enabled!r}")
        if not (self.outlier_px > 0 and math.isfinite(self.outlier_px)):
            raise ValueError(f"outlier_px: must be positive and finite, got {self.outlier_px}")
        if not (isinstance(self.max_outliers, int) and 0 <= self.max_outliers <= 10):
            raise ValueError(f"max_outliers: must be an integer in [0, 10], got {self.max_outliers!r}")


def _residuals(H: np.ndarray, taught: np.ndarray, points: np.ndarray) -> np.ndarray:
    projected = np.column_stack([taught, np.ones(len(taught))]) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.norm(projected[:, :2] / projected[:, 2:3] - points, axis=1)


def _fit(taught: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """OpenCV's least-squares homography taught -> current (None if degenerate)."""
    H, _ = cv2.findHomography(taught.astype(np.float64), points.astype(np.float64), 0)
    return H if H is not None and np.all(np.isfinite(H)) else None


#: The chance that detection noise alone puts a mark beyond :func:`chance_residual`.
FALSE_REJECTION = 1e-3


def _projection_jacobian(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(2k, 8) derivative of the projections of taught points ``p`` (k, 2) by H (H[2, 2] = 1)
    with respect to its other eight entries, row-major."""
    H = H / H[2, 2]
    x, y = p[:, 0], p[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + 1.0
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    zero, one = np.zeros_like(x), np.ones_like(x)
    du = np.column_stack([x, y, one, zero, zero, zero, -u * x, -u * y]) / w[:, None]
    dv = np.column_stack([zero, zero, zero, x, y, one, -v * x, -v * y]) / w[:, None]
    return np.stack([du, dv], axis=1).reshape(-1, 8)


def chance_residual(H: np.ndarray, taught_kept: np.ndarray, residual_kept: np.ndarray,
                    taught_dropped: np.ndarray) -> np.ndarray:
    """How far from the kept marks' homography detection noise alone puts a dropped mark.

    The noise is estimated from the kept marks themselves (their residual sum of squares
    over its 2k - 8 degrees of freedom), and a dropped mark's distance to the fit, which
    adds the fit's own error at that mark (its leverage, from the projection's
    derivative), is then F(2, 2k - 8)-distributed: the distance exceeded with
    probability :data:`FALSE_REJECTION`. With exact features it is 0; with few marks the
    noise estimate is poor and the bound wide (6 marks, 0.5 px: ~6 px).

    Returns:
        (m,) distances in px (inf when the kept marks leave no degree of freedom).
    """
    k = len(taught_kept)
    dof = 2 * k - 8
    if dof <= 0:
        return np.full(len(taught_dropped), np.inf)
    sigma2 = float(np.sum(np.asarray(residual_kept, dtype=float) ** 2)) / dof
    A = _projection_jacobian(H, taught_kept)
    B = _projection_jacobian(H, taught_dropped)
    cov = np.linalg.pinv(A.T @ A)
    leverage = np.einsum("ij,jk,ik->i", B, cov, B).reshape(-1, 2).mean(axis=1)
    # F(2, dof) exceeded with probability p: f = dof / 2 (p^(-2 / dof) - 1); |r|^2 = 2 f s^2.
    f = dof / 2.0 * (FALSE_REJECTION ** (-2.0 / dof) - 1.0)
    return np.sqrt(2.0 * f * sigma2 * (1.0 + leverage))


def homography_outliers(
    points: np.ndarray, valid: np.ndarray, taught: np.ndarray, outlier_px: float, max_outliers: int
) -> tuple[np.ndarray, np.ndarray]:
    """(outlier mask (N,), residual px (N,)) of the valid plane marks.

    Coplanar marks obey one homography taught -> current exactly (up to detection
    noise). When the least-squares homography of all valid marks reprojects every
    one within ``outlier_px`` and their RMS within a quarter of it, none is an
    outlier (the common case, one fit). Otherwise the outliers are marks (at most
    ``max_outliers``) whose removal leaves the others within ``outlier_px`` of
    their least-squares homography (OpenCV's ``findHomography``) and each of which
    that homography puts farther than ``outlier_px`` from where it was seen, and
    farther than the kept marks' own scatter would by chance
    (:func:`chance_residual`: under detection noise a fit of six marks bends
    enough to put an innocent one 5-8 px off at 1 px of noise): of the sets of
    one size, the tightest fit; a set is taken only when its fit is at least
    twice as tight (RMS) as the best with fewer marks dropped (none dropped
    included), and no more are dropped once the rest fit within a quarter of
    ``outlier_px`` RMS (as clean marks do: more would only fit the noise). Two
    marks displaced alike bend the fit of all eight (18 px shifts can leave every
    residual under 3 px) and can let dropping one innocent mark pass; dropping the two displaced ones leaves an exact fit, which wins. At
    least 5 marks must remain (else nothing is rejected: no consensus to judge
    by). Residuals (NaN for marks not valid) are against the final fit.
    """
    points = np.asarray(points, dtype=float)
    taught = np.asarray(taught, dtype=float)
    valid = np.asarray(valid, dtype=bool) & np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(taught), axis=1)
    outlier = np.zeros(len(points), dtype=bool)
    nan = np.full(len(points), np.nan)
    idx = np.flatnonzero(valid)
    if idx.size < 5 or max_outliers == 0:
        return outlier, nan
    H = _fit(taught[idx], points[idx])
    if H is None:
        return outlier, nan
    r = _residuals(H, taught, points)
    rms_all = float(np.sqrt(np.mean(r[idx] ** 2)))
    all_within = bool(np.all(r[idx] <= outlier_px))
    if all_within and rms_all <= 0.25 * outlier_px:
        return outlier, np.where(valid, r, np.nan)
    # Exhaustive, k = 1 .. max_outliers (<= 36 small fits for 8 marks): per k the tightest
    # fit that keeps the rest within outlier_px; taken only if it halves the RMS of the
    # best with fewer dropped (all kept: only when every mark is within outlier_px).
    chosen, chosen_rms = None, (rms_all if all_within else math.inf)
    for k in range(1, min(max_outliers, idx.size - 5) + 1):
        best, best_rms = None, math.inf
        for drop in itertools.combinations(range(idx.size), k):
            keep = np.delete(idx, drop)
            Hk = _fit(taught[keep], points[keep])
            if Hk is None:
                continue
            rk = _residuals(Hk, taught, points)
            # The kept marks fit, and each dropped one is off where the kept ones put it, by more
            # than outlier_px and than their own scatter would put it by chance.
            dropped = idx[list(drop)]
            if np.all(rk[keep] <= outlier_px) and np.all(
                rk[dropped] > np.maximum(outlier_px, chance_residual(Hk, taught[keep], rk[keep], taught[dropped]))
            ):
                rms = float(np.sqrt(np.mean(rk[keep] ** 2)))
                if rms < best_rms:
                    best, best_rms = (idx[list(drop)], rk), rms
        if best is not None and best_rms < 0.5 * chosen_rms:
            chosen, chosen_rms = best, best_rms
        if chosen_rms <= 0.25 * outlier_px:
            break  # the rest fit as well as clean marks do: dropping more would only fit the noise
    if chosen is not None:
        outlier[chosen[0]] = True
        return outlier, np.where(valid, chosen[1], np.nan)
    return outlier, np.where(valid, r, np.nan)


@dataclass(frozen=True)
class _GateState(Immutable):
    rejected: tuple[bool, ...] = ()
    events: tuple[str, ...] = ()


class FeatureGate(LeafSystem):
    """Marks the plane marks that do not fit the plane's homography as not seen.

    .. pydrake_system::

        name: FeatureGate
        input_ports:
        - features
        output_ports:
        - features

    Input ``features`` (ImageFeatures, as detected); output ``features``, the same
    with each outlier's mark invalid (NaN, ``point_valid`` False): every system of the
    servo then treats it as a mark not seen this frame (the servo goes on with the
    others). Outliers are found with :func:`homography_outliers` against the taught
    image, frame by frame, so a mark is accepted again as soon as it fits. The
    rejections and returns are kept as events (with times) in the state, read with
    :meth:`events`. A plane mark the taught image lacks (hidden there) cannot be checked
    against it, and has no goal: it is reported not seen too, without events. Rig
    edges pass unchanged.

    Args:
        taught: the taught features (their plane marks).
        config: when a mark is an outlier.
        period_s: the control period (events are recorded on its ticks).
    """

    def __init__(self, taught: ImageFeatures, config: FeatureGateConfig, period_s: float) -> None:
        super().__init__()
        self._taught = np.array(taught.points, dtype=float)
        self._goal = np.asarray(taught.point_valid, dtype=bool) & np.all(np.isfinite(self._taught), axis=1)
        self._taught[~self._goal] = np.nan
        self._config = config
        model = taught
        self._input = TypedInputPort(self, "features", model)
        n = taught.num_points
        self._state = self.DeclareAbstractState(AbstractValue.Make(_GateState((False,) * n)))
        self._gated = self.DeclareCacheEntry(
            "gated",
            ValueProducer(allocate=lambda: AbstractValue.Make((model, np.zeros(n, dtype=bool), np.full(n, np.nan))),
                          calc=self._calc_gated),
            prerequisites_of_calc={self._input.ticket()},
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareAbstractOutputPort(
            "features", lambda: AbstractValue.Make(model),
            lambda context, output: output.set_value(self._gated.Eval(context)[0]), {self._gated.ticket()},
        )

    def events(self, context) -> tuple[str, ...]:
        """'<t>s outlier rejected: P<i> (<r> px off ...)' and '... accepted again' lines."""
        return context.get_abstract_state(self._state).get_value().events

    def _calc_gated(self, context, value) -> None:
        f: ImageFeatures = self._input.Eval(context)
        c = self._config
        if f.num_points != len(self._taught):
            value.set_value((f, np.zeros(f.num_points, dtype=bool), np.full(f.num_points, np.nan)))
            return
        if c.enabled:
            outlier, residual = homography_outliers(f.points, f.point_valid, self._taught, c.outlier_px,
                                                    c.max_outliers)
        else:
            outlier, residual = np.zeros(f.num_points, dtype=bool), np.full(f.num_points, np.nan)
        unseen = outlier | (np.asarray(f.point_valid, dtype=bool) & ~self._goal)
        if unseen.any():
            points = np.where(unseen[:, None], np.nan, f.points)
            f = ImageFeatures(points, f.point_valid & ~unseen, f.segments, f.segment_valid, f.segment_direction,
                              f.image_size)
        value.set_value((f, outlier, residual))

    def _update(self, context, state) -> None:
        st: _GateState = context.get_abstract_state(self._state).get_value()
        _, outlier, residual = self._gated.Eval(context)
        t = context.get_time()
        events = list(st.events)
        for i, (was, now) in enumerate(zip(st.rejected, outlier)):
            if now and not was:
                events.append(f"{t:.2f}s outlier rejected: P{i} ({residual[i]:.1f} px off the homography of the "
                              "other marks)")
            elif was and not now:
                events.append(f"{t:.2f}s P{i} accepted again")
        if events != list(st.events) or tuple(bool(o) for o in outlier) != st.rejected:
            state.get_mutable_abstract_state(self._state).set_value(
                replace(st, rejected=tuple(bool(o) for o in outlier), events=tuple(events)))
