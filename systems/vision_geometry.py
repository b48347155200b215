"""Projective geometry of the homography trajectory planner (paper eq. 2-20).

Pure numpy/scipy, no Drake. The conventions and the math below were checked
against ground truth (noise-free plan error <= 1e-11 px against true trajectories):

- ``H`` and ``H_inf`` map the **desired** image to the **current** one,
  ``P0 ~ H P1``; calibration homographies map image 0 to image r.
- ``H_inf`` is used at det 1 (``H_inf / cbrt(det H_inf)``) and ``H`` is scaled
  by the double eigenvalue of ``H_inf^-1 H`` so that ``H - H_inf`` has rank 1
  (under noise: the least-squares rank-1 scale, see ``scale_homography``).
  Every function that needs these scales applies them itself (they are
  idempotent), so callers may pass either at any nonzero scale, except
  ``estimate_hand_eye_term`` whose ``H`` must already be scaled (or be given
  its ``H_inf``).
- ``H_inf(s)`` is the principal matrix power ``H_inf^s``.
- Pixel inputs are ``(N, 2)`` arrays or homogeneous ``(N, 3)`` arrays;
  trajectory outputs are ``(len(s), N, 2)`` pixel arrays.

Every degenerate input raises ``ValueError`` with a message naming the
problem; no function returns NaN or inf.

Writing ``q(s)`` for the homogeneous planned point (scaled so that
``q = (z_s / z1) P_s``), eq. 12 and eq. 20 both read

    q(s) = H_inf^-s (b + s c) - x,   b = H P1 + x,
                                     c = (H_inf - H) P1 + (H_inf - I) x,

with ``x = 0`` for the camera frame (eq. 12). This form gives the analytic
derivative ``q'(s) = H_inf^-s (c - L (b + s c))`` with ``L = log H_inf``, and
lets a plan precompute everything but a 3-vector of exponentials.
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike

__all__ = [
    "DEFAULT_MAX_ROTATION_DEG",
    "HandEyeEstimate",
    "HandEyeRankWarning",
    "HomographyFit",
    "ImageTrajectoryPlan",
    "InfiniteHomographyFit",
    "estimate_hand_eye_term",
    "estimate_homography",
    "estimate_infinite_homography",
    "fit_homography",
    "fit_infinite_homography",
    "infinite_homography_power",
    "make_trajectory_plan",
    "make_visible_trajectory_plan",
    "max_image_speed",
    "refined_grid_max",
    "normalize_infinite_homography",
    "off_plane_parallax",
    "plan_camera_trajectory",
    "plan_tool_trajectory",
    "plan_view_margin",
    "rotation_angle_deg",
    "scale_homography",
    "skew",
    "solve_hand_eye_term",
    "vanishing_point",
]

#: Default largest rotation the planner accepts. Near 180 deg the complex
#: eigenvalue pair of H_inf meets the negative real axis and noise can make the
#: principal power complex.
DEFAULT_MAX_ROTATION_DEG = 175.0

# Relative tolerance for exact degeneracy, in conditioned (unit-scale)
# coordinates: far above rounding (1e-16), far below any real configuration.
_DEGENERATE_TOL = 1e-9
# A planned point whose depth ratio z_s / z1 drops below this passes behind
# the camera.
_MIN_DEPTH_RATIO = 1e-6
# Samples of s used to check a plan for points behind the camera.
_FEASIBILITY_SAMPLES = 129
# Above this condition number of the eigenvector matrix, H_inf is treated as
# defective and its power goes through scipy's logm/expm instead.
_MAX_EIGENVECTOR_CONDITION = 1e8

_F = TypeVar("_F", bound=Callable)


def _value_errors(func: _F) -> _F:
    """Turn numerical failures inside ``func`` into ValueError, silence numpy
    floating-point warnings (non-finite results are checked explicitly)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            with np.errstate(all="ignore"):
                return func(*args, **kwargs)
        except np.linalg.LinAlgError as e:
            raise ValueError(f"{func.__name__}: numerically degenerate input ({e})") from e
        except (TypeError, OverflowError) as e:
            raise ValueError(f"{func.__name__}: invalid input ({e})") from e

    return wrapper  # type: ignore[return-value]


# --------------------------------------------------------------------------
# Input validation and conditioning.


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for (..., 3) vectors: the matrix with ``[v]x w = v x w``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _as_float_array(a: ArrayLike, name: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array ({e})") from e
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return arr


def _as_pixels(p: ArrayLike, name: str) -> np.ndarray:
    """(N, 2) finite pixel array from (N, 2) or homogeneous (N, 3) input."""
    arr = _as_float_array(p, name)
    if arr.ndim == 1 and arr.shape[0] in (2, 3):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or homogeneous (N, 3), got {arr.shape}")
    if arr.shape[1] == 3:
        w = arr[:, 2]
        scale = np.max(np.abs(arr), axis=1)
        bad = np.abs(w) <= 1e-12 * scale
        if np.any(bad) or np.any(scale == 0):
            i = int(np.flatnonzero(bad | (scale == 0))[0])
            raise ValueError(f"{name}[{i}] is a point at infinity (w = 0); pixel points must be finite")
        arr = arr[:, :2] / w[:, None]
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} overflows when divided by w")
    return arr


def _as_homogeneous_directions(v: ArrayLike, name: str) -> np.ndarray:
    """(N, 3) finite, nonzero homogeneous points (w may be 0)."""
    arr = _as_float_array(v, name)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) (homogeneous), got {arr.shape}")
    norms = np.linalg.norm(arr, axis=1)
    if np.any(~(norms > 0)) or not np.all(np.isfinite(norms)):
        i = int(np.flatnonzero(~(norms > 0) | ~np.isfinite(norms))[0])
        raise ValueError(f"{name}[{i}] is the zero vector (or overflows), not a homogeneous point")
    return arr


def _as_matrix(m: ArrayLike, name: str) -> np.ndarray:
    arr = _as_float_array(m, name)
    if arr.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {arr.shape}")
    if not np.any(arr):
        raise ValueError(f"{name} is the zero matrix")
    return arr


def _as_s(s: ArrayLike) -> np.ndarray:
    arr = _as_float_array(s, "s")
    arr = np.atleast_1d(arr)
    if arr.ndim != 1:
        raise ValueError(f"s must be a scalar or a 1-D array, got shape {arr.shape}")
    if arr.size and (arr.min() < -1e-12 or arr.max() > 1 + 1e-12):
        raise ValueError(f"s must lie in [0, 1], got values in [{arr.min()}, {arr.max()}]")
    return np.clip(arr, 0.0, 1.0)


def _similarity(centre: np.ndarray, mean_distance: float) -> np.ndarray:
    """Hartley conditioning: centre to the origin, mean distance sqrt(2)."""
    k = math.sqrt(2.0) / mean_distance
    return np.array([[k, 0.0, -k * centre[0]], [0.0, k, -k * centre[1]], [0.0, 0.0, 1.0]])


def _hartley_transform(p: np.ndarray, name: str) -> np.ndarray:
    centre = p.mean(axis=0)
    d = float(np.linalg.norm(p - centre, axis=1).mean())
    if not (d > 0 and np.isfinite(d)):
        raise ValueError(f"{name}: all points coincide")
    return _similarity(centre, d)


def _homogeneous(p: np.ndarray) -> np.ndarray:
    return np.hstack([p, np.ones((p.shape[0], 1))])


def _unit_rows(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def coincident_pairs(u: np.ndarray, tol: float = _DEGENERATE_TOL) -> np.ndarray:
    """(K, 2) index pairs i < j, in lexicographic order, of unit homogeneous rows that are
    the same projective point: |u_i x u_j| <= tol (u_j = +-u_i up to tol).

    Memory and time grow with N log N (a k-d tree over the rows and their antipodes),
    not with the N^2 pairs: two directions this close are within a chord of
    2 sin(asin(tol) / 2) of each other or of each other's antipode. The candidates
    are then judged by the exact cross-product rule.
    """
    n = u.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=int)
    from scipy.spatial import cKDTree

    chord = 2.0 * math.sin(math.asin(min(tol, 1.0)) / 2.0)
    both = np.vstack([u, -u])
    pairs = cKDTree(both).query_pairs(chord * (1.0 + 1e-6) + 1e-15, output_type="ndarray")
    pairs = np.sort(pairs % n, axis=1)
    pairs = np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)
    if pairs.size == 0:
        return np.zeros((0, 2), dtype=int)
    sep = np.linalg.norm(np.cross(u[pairs[:, 0]], u[pairs[:, 1]]), axis=1)
    return pairs[sep <= tol]


def _check_coincident(u: np.ndarray, name: str, what: str = "points") -> None:
    """u: (N, 3) unit homogeneous rows in conditioned coordinates."""
    bad = coincident_pairs(u)
    if bad.size:
        a, b = int(bad[0, 0]), int(bad[0, 1])
        raise ValueError(f"{name}: {what} {a} and {b} coincide")


def _collinear_triples(u: np.ndarray, limit: int = 60) -> list[tuple[int, int, int]]:
    if u.shape[0] > limit:
        return []
    out = []
    for a, b, c in itertools.combinations(range(u.shape[0]), 3):
        if abs(np.linalg.det(u[[a, b, c]])) <= _DEGENERATE_TOL:
            out.append((a, b, c))
    return out


def _check_minimal_set(u: np.ndarray, name: str, what: str) -> None:
    """With exactly four correspondences, no three may be collinear."""
    if u.shape[0] == 4:
        triples = _collinear_triples(u)
        if triples:
            raise ValueError(
                f"{name}: {what} {triples[0]} are collinear; a homography needs four {what} "
                "with no three collinear"
            )


def _dlt(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous DLT for b ~ M a from conditioned (N, 3) rows.

    Uses all three rows of ``b x (M a) = 0`` so that points with w = 0 (at
    infinity) constrain M as well as finite ones. Returns (M, singular values).
    """
    n = a.shape[0]
    z = np.zeros((n, 3))
    b0, b1, b2 = (b[:, k : k + 1] for k in range(3))
    rows = np.concatenate(
        [
            np.hstack([z, -b2 * a, b1 * a]),
            np.hstack([b2 * a, z, -b0 * a]),
            np.hstack([-b1 * a, b0 * a, z]),
        ],
        axis=0,
    )
    _, sv, vt = np.linalg.svd(rows, full_matrices=False)
    return vt[-1].reshape(3, 3), sv


def _raise_degenerate(a: np.ndarray, b: np.ndarray, what: str, sv: np.ndarray) -> None:
    for name, u in (("from", a), ("to", b)):
        triples = _collinear_triples(u)
        if triples:
            raise ValueError(
                f"degenerate {what} configuration: no four in general position "
                f"({what} {triples[0]} of the '{name}' set are collinear; "
                f"singular value ratio {sv[7] / sv[0]:.1e})"
            )
    raise ValueError(
        f"degenerate {what} configuration: no four in general position "
        f"(singular value ratio {sv[7] / sv[0]:.1e})"
    )


# --------------------------------------------------------------------------
# Homographies.


@dataclass(frozen=True)
class HomographyFit:
    """A plane homography and how well the data determined it.

    Attributes:
        H: (3, 3) with ``p_to ~ H p_from``, unit Frobenius norm, sign chosen so
            that the mapped points have positive w (positive depth ratio).
        condition: sigma_1 / sigma_8 of the conditioned DLT system (large means
            poorly determined; inf for an exact degeneracy).
        residual_rms_px, residual_max_px: transfer error |p_to - H p_from| in
            the 'to' image.
        num_points: correspondences used.
    """

    H: np.ndarray
    condition: float
    residual_rms_px: float
    residual_max_px: float
    num_points: int


@dataclass(frozen=True)
class InfiniteHomographyFit:
    """An infinite homography and how well the vanishing points determined it.

    Attributes:
        H_inf: (3, 3) with ``v_to ~ H_inf v_from`` and det(H_inf) = 1.
        condition: sigma_1 / sigma_8 of the conditioned DLT system.
        residual_rms: RMS sine of the angle between ``v_to`` and
            ``H_inf v_from`` in conditioned coordinates (dimensionless).
        num_directions: vanishing-point pairs used.
    """

    H_inf: np.ndarray
    condition: float
    residual_rms: float
    num_directions: int


@_value_errors
def fit_homography(p_from: ArrayLike, p_to: ArrayLike) -> HomographyFit:
    """Plane homography ``p_to ~ H p_from`` by normalized DLT (Hartley).

    Args:
        p_from, p_to: (N, 2) pixels or (N, 3) homogeneous, N >= 4, row i of
            each the same plane point.

    Raises:
        ValueError: fewer than 4 points, shape mismatch, non-finite input,
            coincident points, three of four points collinear, or no four
            points in general position.
    """
    a = _as_pixels(p_from, "p_from")
    b = _as_pixels(p_to, "p_to")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"p_from has {a.shape[0]} points but p_to has {b.shape[0]}")
    n = a.shape[0]
    if n < 4:
        raise ValueError(f"a homography needs at least 4 point pairs, got {n}")
    T_a = _hartley_transform(a, "p_from")
    T_b = _hartley_transform(b, "p_to")
    ah, bh = _homogeneous(a), _homogeneous(b)
    an = _unit_rows(ah @ T_a.T)
    bn = _unit_rows(bh @ T_b.T)
    _check_coincident(an, "p_from")
    _check_coincident(bn, "p_to")
    _check_minimal_set(an, "p_from", "points")
    _check_minimal_set(bn, "p_to", "points")
    M, sv = _dlt(an, bn)
    if not sv[7] > _DEGENERATE_TOL * sv[0]:
        _raise_degenerate(an, bn, "points", sv)
    H = np.linalg.solve(T_b, M @ T_a)
    H /= np.linalg.norm(H)
    mapped = ah @ H.T
    if np.median(mapped[:, 2]) < 0:
        H = -H
        mapped = -mapped
    if not np.all(np.isfinite(H)):
        raise ValueError("fit_homography: non-finite result")
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(mapped[:, :2] / mapped[:, 2:3] - b, axis=1)
    err = np.where(np.isfinite(err), err, np.inf)
    return HomographyFit(
        H=H,
        condition=float(sv[0] / sv[7]),
        residual_rms_px=float(np.sqrt(np.mean(err**2))),
        residual_max_px=float(np.max(err)),
        num_points=n,
    )


def estimate_homography(p_from: ArrayLike, p_to: ArrayLike) -> np.ndarray:
    """Plane homography ``p_to ~ H p_from`` by normalized DLT (Hartley).

    For the planner pass ``p_from`` = desired, ``p_to`` = current (H maps
    desired -> current; the other direction puts the plan off by ~1000 px). The scale is arbitrary (unit Frobenius
    norm); ``scale_homography`` gives the one eq. 12/20 need.

    Args:
        p_from, p_to: (N, 2) pixels or (N, 3) homogeneous, N >= 4 coplanar
            points, row i of each the same point.

    Returns:
        (3, 3) H.

    Raises:
        ValueError: see ``fit_homography``.
    """
    return fit_homography(p_from, p_to).H


def _vanishing_conditioner(v: np.ndarray, image_points: ArrayLike | None, name: str) -> np.ndarray:
    """Similarity that brings homogeneous points (some at infinity) to unit
    scale: Hartley on the image features if given, else centre and spread
    from the finite points, by medians so a far vanishing point does not
    dominate."""
    if image_points is not None:
        pts = _as_pixels(image_points, name)
        if pts.shape[0] < 2:
            raise ValueError(f"{name} needs at least 2 points")
        return _hartley_transform(pts, name)
    w = v[:, 2]
    finite = np.abs(w) > 1e-9 * np.linalg.norm(v, axis=1)
    if not np.any(finite):
        return np.eye(3)
    pts = v[finite, :2] / w[finite, None]
    centre = np.median(pts, axis=0)
    dist = np.linalg.norm(pts - centre, axis=1)
    d = float(np.median(dist))
    if not d > 0:
        d = float(dist.mean())
    if not (d > 0 and np.isfinite(d)):
        d = max(float(np.abs(centre).max()), 1.0)
    return _similarity(centre, d)


@_value_errors
def fit_infinite_homography(
    v_from: ArrayLike,
    v_to: ArrayLike,
    *,
    image_points_from: ArrayLike | None = None,
    image_points_to: ArrayLike | None = None,
) -> InfiniteHomographyFit:
    """Infinite homography ``v_to ~ H_inf v_from`` from vanishing points.

    The points stay homogeneous throughout (a vanishing point may lie at
    infinity, w = 0): each set is conditioned by a similarity, each row is
    then scaled to unit norm, and the DLT uses all three cross-product rows.
    The similarity comes from ``image_points_*`` when given (Hartley, from the
    image features the vanishing points were measured on: this is the better
    choice, about 30 % lower plan errors under noise than conditioning on the
    vanishing points themselves, which can lie far outside the image), else
    from the finite vanishing points (medians).

    Args:
        v_from, v_to: (N, 3) homogeneous vanishing points, N >= 4, row i of
            each the same 3-D direction.
        image_points_from, image_points_to: optional (K, 2) pixels of the
            features in each image (e.g. all segment end points).

    Raises:
        ValueError: fewer than 4 pairs, non-finite or zero input, coincident
            vanishing points (a direction repeated), three collinear vanishing
            points among four (three coplanar directions), no four in general
            position, or a singular result.
    """
    a = _as_homogeneous_directions(v_from, "v_from")
    b = _as_homogeneous_directions(v_to, "v_to")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"v_from has {a.shape[0]} vanishing points but v_to has {b.shape[0]}")
    n = a.shape[0]
    if n < 4:
        raise ValueError(f"an infinite homography needs at least 4 vanishing-point pairs, got {n}")
    T_a = _vanishing_conditioner(a, image_points_from, "image_points_from")
    T_b = _vanishing_conditioner(b, image_points_to, "image_points_to")
    an = _unit_rows(a @ T_a.T)
    bn = _unit_rows(b @ T_b.T)
    what = "vanishing points"
    _check_coincident(an, "v_from", what)
    _check_coincident(bn, "v_to", what)
    for name, u in (("v_from", an), ("v_to", bn)):
        if n == 4:
            triples = _collinear_triples(u)
            if triples:
                raise ValueError(
                    f"{name}: vanishing points {triples[0]} are collinear, i.e. those three "
                    "3-D directions are coplanar; use directions with no three coplanar"
                )
    M, sv = _dlt(an, bn)
    if not sv[7] > _DEGENERATE_TOL * sv[0]:
        _raise_degenerate(an, bn, what, sv)
    H_inf = np.linalg.solve(T_b, M @ T_a)
    H_inf = normalize_infinite_homography(H_inf)
    mapped = _unit_rows((a @ H_inf.T) @ T_b.T)
    sines = np.linalg.norm(np.cross(mapped, bn), axis=1)
    return InfiniteHomographyFit(
        H_inf=H_inf,
        condition=float(sv[0] / sv[7]),
        residual_rms=float(np.sqrt(np.mean(sines**2))),
        num_directions=n,
    )


def estimate_infinite_homography(
    v_from: ArrayLike,
    v_to: ArrayLike,
    *,
    image_points_from: ArrayLike | None = None,
    image_points_to: ArrayLike | None = None,
) -> np.ndarray:
    """Infinite homography ``v_to ~ H_inf v_from`` with det(H_inf) = 1.

    For the planner pass ``v_from`` = desired, ``v_to`` = current. Use six or
    more well-spread directions: four random ones have a heavy error tail
    (measured against ground truth).

    Args:
        v_from, v_to: (N, 3) homogeneous vanishing points, N >= 4 (see
            ``vanishing_point``); some may be at infinity.
        image_points_from, image_points_to: optional (K, 2) pixels of the
            features each set was measured on (e.g. the segment end points),
            used for conditioning (recommended under noise).

    Returns:
        (3, 3) H_inf, det 1.

    Raises:
        ValueError: see ``fit_infinite_homography``.
    """
    return fit_infinite_homography(
        v_from, v_to, image_points_from=image_points_from, image_points_to=image_points_to
    ).H_inf


@_value_errors
def vanishing_point(segments: ArrayLike) -> np.ndarray:
    """Homogeneous least-squares intersection of the image lines of parallel
    3-D segments.

    Each segment's line is ``a x b`` in Hartley-conditioned coordinates, whose
    normal part has the segment's length, so longer (better determined) edges
    weigh more. The result is the right singular vector of the stacked lines,
    kept homogeneous (it may be at infinity: never divided by w).

    Args:
        segments: (M, 2, 2) pixel end points [[u_a, v_a], [u_b, v_b]] of M >= 2
            image segments of parallel 3-D edges.

    Returns:
        (3,) unit homogeneous vanishing point, w >= 0.

    Raises:
        ValueError: fewer than 2 segments, non-finite input, a segment with
            coincident end points, or all segments on one image line.
    """
    seg = _as_float_array(segments, "segments")
    if seg.ndim != 3 or seg.shape[1:] != (2, 2):
        raise ValueError(f"segments must have shape (M, 2, 2), got {seg.shape}")
    m = seg.shape[0]
    if m < 2:
        raise ValueError(f"a vanishing point needs at least 2 segments, got {m}")
    T = _hartley_transform(seg.reshape(-1, 2), "segments")
    ends = _homogeneous(seg.reshape(-1, 2)) @ T.T
    a, b = ends[0::2], ends[1::2]
    lengths = np.linalg.norm(a[:, :2] - b[:, :2], axis=1)
    short = np.flatnonzero(lengths <= _DEGENERATE_TOL)
    if short.size:
        raise ValueError(f"segment {int(short[0])} has coincident end points")
    lines = np.cross(a, b)
    _, sv, vt = np.linalg.svd(lines)  # full: with 2 lines the null vector is row 3
    if not sv[1] > _DEGENERATE_TOL * sv[0]:
        raise ValueError("all segments lie on one image line: their vanishing point is undefined")
    v = np.linalg.solve(T, vt[-1])
    v /= np.linalg.norm(v)
    if abs(v[2]) > 1e-12:
        v *= np.sign(v[2])
    else:
        v *= np.sign(v[np.argmax(np.abs(v))])
    if not np.all(np.isfinite(v)):
        raise ValueError("vanishing_point: non-finite result")
    return v


@_value_errors
def normalize_infinite_homography(H_inf: ArrayLike) -> np.ndarray:
    """``H_inf / cbrt(det H_inf)``: the det-1 representative (the ``- I`` terms of
    eq. 18 and 20 need det H_inf = 1).

    Raises:
        ValueError: non-finite, zero or singular input.
    """
    M = _as_matrix(H_inf, "H_inf")
    sv = np.linalg.svd(M, compute_uv=False)
    if not sv[2] > 1e-12 * sv[0]:
        raise ValueError(f"H_inf is singular (singular value ratio {sv[2] / sv[0]:.1e})")
    det = float(np.linalg.det(M / np.linalg.norm(M)))
    out = M / (np.cbrt(det) * np.linalg.norm(M))
    if not np.all(np.isfinite(out)):
        raise ValueError("normalize_infinite_homography: non-finite result")
    return out


def _rank_one_scale(M: np.ndarray, lam: float, max_iter: int = 50) -> float:
    """Refine lam to minimize the rank-1 residual sigma_2^2 + sigma_3^2 of
    ``M - lam I``.

    The stationarity condition is the fixed point lam = (tr M - sigma_1 u_1.v_1) / 3
    (the optimal lam for the best rank-1 fit of M - lam I); it is solved by
    the secant method from the plain fixed-point step (which alone converges
    only linearly, ~60 SVDs).
    """
    trace = float(np.trace(M))
    eye = np.eye(3)

    def step(lam_: float) -> float:
        U, S, Vt = np.linalg.svd(M - lam_ * eye)
        return (trace - S[0] * float(U[:, 0] @ Vt[0])) / 3.0

    x0, x1 = lam, step(lam)
    g0, g1 = step(x0) - x0, step(x1) - x1
    for _ in range(max_iter):
        if g1 == 0.0 or g1 == g0:
            break
        x2 = x1 - g1 * (x1 - x0) / (g1 - g0)
        if abs(x2 - x1) <= 1e-15 * max(1.0, abs(x1)):
            x1 = x2
            break
        x0, g0 = x1, g1
        x1, g1 = x2, step(x2) - x2
    # Guard: never worse than the first guess (secant steps can overshoot).
    def residual(lam_: float) -> float:
        S = np.linalg.svd(M - lam_ * eye, compute_uv=False)
        return float(S[1] ** 2 + S[2] ** 2)

    return x1 if np.isfinite(x1) and residual(x1) <= residual(lam) else lam


@_value_errors
def scale_homography(H: ArrayLike, H_inf: ArrayLike, p_desired: ArrayLike | None = None) -> np.ndarray:
    """H rescaled so that ``H - H_inf`` has rank 1 (with det(H_inf) = 1).

    ``H_inf^-1 H`` has a double eigenvalue (the third is ``1 - n^T R^T t / d``);
    H is divided by it (so that H - H_inf has rank 1; other normalizations, H[2,2] = 1 or
    unit Frobenius, give 7-350 px plan errors). Under noise the pair splits:
    the mean of the two closest eigenvalues (real part) is the first guess,
    and, when ``p_desired`` is given, it is refined to the scale that makes
    ``H_inf^-1 H / lam - I`` closest to rank 1 in the Hartley coordinates of
    ``p_desired`` (least squares; identical without noise). The refinement
    roughly halves the median plan error at sigma = 0.5 px (see the tests).

    Args:
        H: (3, 3) plane homography, desired -> current, any nonzero scale.
        H_inf: (3, 3) infinite homography, same direction, any nonzero scale
            (it is taken at det 1).
        p_desired: optional (N, 2) desired pixels, the conditioning for the
            least-squares refinement.

    Returns:
        (3, 3) scaled H.

    Raises:
        ValueError: non-finite or singular input, or a vanishing double
            eigenvalue.
    """
    Hm = _as_matrix(H, "H")
    A = normalize_infinite_homography(H_inf)
    Hn = Hm / np.linalg.norm(Hm)
    M = np.linalg.solve(A, Hn)
    mu = np.linalg.eigvals(M)
    pairs = ((0, 1), (0, 2), (1, 2))
    i, j = min(pairs, key=lambda p: abs(mu[p[0]] - mu[p[1]]))
    lam = float(np.real(mu[i] + mu[j]) / 2.0)
    if p_desired is not None:
        p1 = _as_pixels(p_desired, "p_desired")
        if p1.shape[0] >= 2:
            T = _hartley_transform(p1, "p_desired")
            lam = _rank_one_scale(T @ M @ np.linalg.inv(T), lam)
    if not abs(lam) > _DEGENERATE_TOL * np.max(np.abs(mu)):
        raise ValueError("scale_homography: the double eigenvalue of H_inf^-1 H is zero")
    out = Hn / lam
    if not np.all(np.isfinite(out)):
        raise ValueError("scale_homography: non-finite result")
    return out


# --------------------------------------------------------------------------
# Principal matrix power of H_inf.


@dataclass(frozen=True, eq=False)
class _PrincipalPower:
    """``A^s`` for a det-1 ``A`` with no eigenvalue on the closed negative
    real axis, by eigendecomposition (or logm/expm if A is defective)."""

    A: np.ndarray
    angle_deg: float
    V: np.ndarray | None  # complex eigenvectors (None: defective, use L)
    V_inv: np.ndarray | None
    log_lambda: np.ndarray | None  # principal logs of the eigenvalues
    L: np.ndarray  # real principal logarithm of A

    @staticmethod
    def of(H_inf: np.ndarray, max_rotation_deg: float) -> _PrincipalPower:
        A = normalize_infinite_homography(H_inf)
        lam, V = np.linalg.eig(A)
        lam = lam.astype(complex)
        is_real = np.abs(lam.imag) <= 1e-12 * np.abs(lam)
        if np.any(is_real & (lam.real <= 0)):
            raise ValueError(
                "H_inf has negative real eigenvalues: the rotation is too close to 180 deg "
                "(or H_inf is a bad estimate); its principal power is not real"
            )
        angle = float(np.degrees(np.max(np.abs(np.angle(lam)))))
        if angle > max_rotation_deg:
            raise ValueError(
                f"rotation of {angle:.1f} deg is too close to 180 deg for a stable interpolation "
                f"(limit {max_rotation_deg:.1f} deg)"
            )
        log_lambda = np.log(lam)
        if np.linalg.cond(V) < _MAX_EIGENVECTOR_CONDITION:
            V = V.astype(complex)
            V_inv = np.linalg.inv(V)
            L = (V * log_lambda) @ V_inv
            return _PrincipalPower(A, angle, V, V_inv, log_lambda, np.real(L))
        # Defective (a Jordan block under noise): the Schur-based logm is
        # still exact where the eigendecomposition is not.
        L = scipy.linalg.logm(A)
        if np.iscomplexobj(L):
            if np.max(np.abs(L.imag)) > 1e-8 * max(1.0, np.max(np.abs(L.real))):
                raise ValueError("H_inf has no real principal logarithm")
            L = L.real
        if not np.all(np.isfinite(L)):
            raise ValueError("H_inf: non-finite matrix logarithm")
        return _PrincipalPower(A, angle, None, None, None, np.asarray(L, dtype=float))

    def power(self, s: float) -> np.ndarray:
        if self.V is not None:
            return np.real((self.V * np.exp(s * self.log_lambda)) @ self.V_inv)
        return scipy.linalg.expm(s * self.L)


@_value_errors
def rotation_angle_deg(H_inf: ArrayLike) -> float:
    """Rotation angle (deg) of the rotation H_inf is conjugate to, from the
    argument of its eigenvalues (0 if they are all real and positive, 180 if
    two are negative).

    Raises:
        ValueError: non-finite or singular input.
    """
    A = normalize_infinite_homography(H_inf)
    lam = np.linalg.eigvals(A).astype(complex)
    return float(np.degrees(np.max(np.abs(np.angle(lam)))))


@_value_errors
def infinite_homography_power(
    H_inf: ArrayLike, s: ArrayLike, *, max_rotation_deg: float = DEFAULT_MAX_ROTATION_DEG
) -> np.ndarray:
    """Principal matrix power ``H_inf(s) = H_inf^s = K R(s theta) K^-1``.

    Computed as ``V diag(lambda^s) V^-1`` on the det-1 representative, with
    principal complex powers (not the literal angle extraction of eq. 6, which
    is undefined under noise for small rotations). A defective H_inf falls
    back to ``expm(s logm H_inf)``.

    Args:
        H_inf: (3, 3) infinite homography at any nonzero scale.
        s: scalar or 1-D array in [0, 1].
        max_rotation_deg: refuse rotations beyond this angle.

    Returns:
        (3, 3) for scalar s, else (len(s), 3, 3).

    Raises:
        ValueError: non-finite or singular input, s outside [0, 1], or a
            rotation too close to 180 deg (negative real eigenvalues or an
            angle above ``max_rotation_deg``).
    """
    scalar = np.ndim(s) == 0
    ss = _as_s(s)
    pp = _PrincipalPower.of(_as_matrix(H_inf, "H_inf"), max_rotation_deg)
    out = np.stack([pp.power(float(si)) for si in ss]) if ss.size else np.zeros((0, 3, 3))
    if not np.all(np.isfinite(out)):
        raise ValueError("infinite_homography_power: non-finite result")
    return out[0] if scalar else out


# --------------------------------------------------------------------------
# Trajectory plans (eq. 12 and eq. 20).


def _smooth_window(s: np.ndarray, start: float, end: float) -> tuple[np.ndarray, np.ndarray]:
    """0 before ``start``, 1 after ``end``, 10x^3 - 15x^4 + 6x^5 between (x the fraction
    of the window: zero speed and acceleration at both edges), and its derivative in s."""
    width = end - start
    x = np.clip((s - start) / width, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x), 30.0 * x * x * (1.0 - x) ** 2 / width


def plan_timing(s: np.ndarray, rotation_lag: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(u, du/ds, v, dv/ds): how far along its straight line (u) and along its geodesic
    (v) the planned frame is at path parameter s in [0, 1].

    ``rotation_lag`` 0 keeps them in step, u = v = s (the paper's plan). A lag L > 0
    holds the rotation back: with h = |L| / 2, the translation runs over s in [0, 1 - h]
    and the rotation over [h, 1], each as a smooth step (10x^3 - 15x^4 + 6x^5); L < 0 holds the
    translation back the same way. Near |L| = 1 the two run one after the other (the
    frame travels its line, then turns; or turns, then travels). Both ends are
    unchanged, and so are the line and the geodesic: only which orientation goes with
    which point of the line changes, so the path and rotation ratios stay those of the
    shortest motion. The derivatives stay below 15 / (8 (1 - h)) <= 3.75 (a retimed plan's
    duration follows its largest image speed, as any plan's). s is clipped to [0, 1].
    """
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    if rotation_lag == 0.0:
        ones = np.ones_like(s)
        return s, ones, s, ones
    h = abs(rotation_lag) / 2.0
    lead, dlead = _smooth_window(s, 0.0, 1.0 - h)
    lag, dlag = _smooth_window(s, h, 1.0)
    if rotation_lag > 0:
        return lead, dlead, lag, dlag
    return lag, dlag, lead, dlead


@dataclass(frozen=True, eq=False)
class ImageTrajectoryPlan:
    """A frozen image-space plan, cheap to evaluate at any s in [0, 1].

    Build it with ``make_trajectory_plan``. ``frame`` is "camera" (eq. 12,
    IBUVS-C) or "tool" (eq. 20, IBUVS-R). ``evaluate(0)`` is ``H P1`` (the
    current image, exactly so without noise) and ``evaluate(1)`` is ``P1``.

    Attributes:
        frame: "camera" or "tool".
        H: (3, 3) plane homography desired -> current, scaled (rank-1 H - H_inf).
        H_inf: (3, 3) infinite homography desired -> current, det 1.
        p_desired: (N, 2) desired pixels P1.
        x: (N, 3) hand-eye term (zeros for the camera frame).
        rotation_angle_deg: angle of the planned rotation.
        retreat: the planned frame's retreat along the optical axis at mid-path,
            as a fraction of the points' depth at the taught pose (0: the
            shortest path; see ``make_trajectory_plan``).
        rotation_lag: how the rotation is timed against the translation (0: in
            step, the paper's; see ``make_trajectory_plan``).
        turn: the rotation vector (rad, the planned camera's frame) by which the
            camera turns off its geodesic at mid-path (zeros: along the geodesic; see
            ``make_trajectory_plan``); ``turn_deg`` is its angle.
    """

    frame: str
    H: np.ndarray
    H_inf: np.ndarray
    p_desired: np.ndarray
    x: np.ndarray
    rotation_angle_deg: float
    _power: _PrincipalPower = field(repr=False)
    _b: np.ndarray = field(repr=False)  # (3, N)  H P1 + x
    _c: np.ndarray = field(repr=False)  # (3, N)  (H_inf - H) P1 + (H_inf - I) x
    _xT: np.ndarray = field(repr=False)  # (3, N)
    _Wb: np.ndarray | None = field(repr=False)  # V^-1 b (complex)
    _Wc: np.ndarray | None = field(repr=False)  # V^-1 c (complex)
    _r: np.ndarray | None = field(default=None, repr=False)  # (3, N) retreat term, sin(pi s) r
    retreat: float = 0.0
    rotation_lag: float = 0.0
    _turn: tuple[np.ndarray, np.ndarray, float] | None = field(default=None, repr=False)  # (K W K^-1, K W^2 K^-1, |w|)
    turn: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def turn_deg(self) -> float:
        """The turn's peak angle off the geodesic, in degrees (0: none)."""
        return math.degrees(math.sqrt(sum(c * c for c in self.turn)))

    @property
    def num_points(self) -> int:
        return int(self.p_desired.shape[0])

    # Homogeneous q(s) and q'(s), shapes (S, 3, N).
    def _q(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pp = self._power
        u, du, v, dv = plan_timing(s, self.rotation_lag)
        if pp.V is not None:
            e = np.exp(-v[:, None] * pp.log_lambda[None, :])  # (S, 3)
            z = self._Wb[None] + u[:, None, None] * self._Wc[None]  # (S, 3, N)
            ez = e[:, :, None] * z
            q = np.real(np.einsum("ij,sjn->sin", pp.V, ez)) - self._xT[None]
            dz = e[:, :, None] * (du[:, None, None] * self._Wc[None]
                                  - dv[:, None, None] * pp.log_lambda[None, :, None] * z)
            dq = np.real(np.einsum("ij,sjn->sin", pp.V, dz))
            return self._with_retreat(s, *self._turned(s, q, dq))
        q = np.empty((s.size, 3, self.num_points))
        dq = np.empty_like(q)
        for k in range(s.size):
            M = scipy.linalg.expm(-v[k] * pp.L)
            bc = self._b + u[k] * self._c
            q[k] = M @ bc - self._xT
            dq[k] = M @ (du[k] * self._c - dv[k] * (pp.L @ bc))
        return self._with_retreat(s, *self._turned(s, q, dq))

    def _turn_terms(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """a, b and their derivatives in s, with ``K R_c(s)^T K^-1 = I + a A1 + b A2``
        (Rodrigues' formula about the turn's fixed axis, ``R_c(s) = exp(sin(pi s) [w]x)``)."""
        _, _, theta = self._turn
        phi, dphi = np.sin(np.pi * s), np.pi * np.cos(np.pi * s)
        c, sn = np.cos(theta * phi), np.sin(theta * phi)
        return -sn, 1.0 - c, -theta * dphi * c, theta * dphi * sn

    def _turned(self, s: np.ndarray, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q, dq of the plan turned off its geodesic (``make_trajectory_plan``'s ``turn``):
        ``M (q + x) - x`` with ``M = K R_c^T K^-1``, and its derivative ``M dq + M' (q + x)``."""
        if self._turn is None:
            return q, dq
        A1, A2, _ = self._turn
        a, b, da, db = (t[:, None, None] for t in self._turn_terms(s))
        M = np.eye(3) + a * A1 + b * A2  # (S, 3, 3)
        dM = da * A1 + db * A2
        y = q + self._xT[None]
        return (np.einsum("sij,sjn->sin", M, y) - self._xT[None],
                np.einsum("sij,sjn->sin", M, dq) + np.einsum("sij,sjn->sin", dM, y))

    def _with_retreat(self, s: np.ndarray, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._r is None:
            return q, dq
        return (q + np.sin(np.pi * s)[:, None, None] * self._r[None],
                dq + (np.pi * np.cos(np.pi * s))[:, None, None] * self._r[None])

    @staticmethod
    def _pixels(q: np.ndarray, dq: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        w = q[:, 2:3, :]
        p = q[:, :2, :] / w
        dp = None if dq is None else (dq[:, :2, :] - p * dq[:, 2:3, :]) / w
        return p, dp

    def depth_ratio(self, s: ArrayLike) -> np.ndarray:
        """(len(s), N) planned depth ratio z_s / z1 of each point (1 at s = 1)."""
        ss = _as_s(s)
        return self._q(ss)[0][:, 2, :]

    def evaluate(self, s: ArrayLike) -> np.ndarray:
        """(len(s), N, 2) planned pixels P_s (s scalar counts as length 1)."""
        ss = _as_s(s)
        with np.errstate(all="ignore"):
            q, _ = self._q(ss)
            p, _ = self._pixels(q, None)
        out = np.transpose(p, (0, 2, 1))
        if not np.all(np.isfinite(out)):
            raise ValueError("the plan is not finite at the requested s (a point at the camera centre plane)")
        return out

    def derivative(self, s: ArrayLike) -> np.ndarray:
        """(len(s), N, 2) analytic dP_s/ds in px per unit s."""
        ss = _as_s(s)
        with np.errstate(all="ignore"):
            q, dq = self._q(ss)
            _, dp = self._pixels(q, dq)
        out = np.transpose(dp, (0, 2, 1))
        if not np.all(np.isfinite(out)):
            raise ValueError("the plan derivative is not finite at the requested s")
        return out

    def evaluate_at(self, s: float) -> np.ndarray:
        """(N, 2) planned pixels at one s in [0, 1] (fast path, ~10 us; a turn adds ~20 us)."""
        p, _ = self._at(s, derivative=False)
        return p

    def derivative_at(self, s: float) -> np.ndarray:
        """(N, 2) dP_s/ds at one s in [0, 1] (fast path)."""
        return self._at(s, derivative=True)[1]

    def evaluate_with_derivative_at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """((N, 2), (N, 2)) P_s and dP_s/ds at one s in [0, 1]."""
        return self._at(s, derivative=True)

    def _at(self, s: float, derivative: bool) -> tuple[np.ndarray, np.ndarray | None]:
        s = float(s)
        if not 0.0 <= s <= 1.0:
            if not (np.isfinite(s) and -1e-12 <= s <= 1 + 1e-12):
                raise ValueError(f"s must lie in [0, 1], got {s}")
            s = min(max(s, 0.0), 1.0)
        pp = self._power
        if pp.V is None:
            q, dq = self._q(np.array([s]))
            p, dp = self._pixels(q, dq)
            out_p, out_dp = p[0].T, dp[0].T
        else:
            u, du, v, dv = s, 1.0, s, 1.0  # in step (plan_timing at lag 0), at no cost on the tick
            if self.rotation_lag:
                u, du, v, dv = (float(a[0]) for a in plan_timing(np.array([s]), self.rotation_lag))
            e = np.exp(-v * pp.log_lambda)
            z = self._Wb + u * self._Wc
            q = (pp.V @ (e[:, None] * z)).real - self._xT
            if derivative or self._turn is not None:
                dq = (pp.V @ (e[:, None] * (du * self._Wc - dv * pp.log_lambda[:, None] * z))).real
            if self._turn is not None:
                q, dq = (t[0] for t in self._turned(np.array([s]), q[None], dq[None]))
            if self._r is not None:
                q = q + math.sin(math.pi * s) * self._r
            with np.errstate(all="ignore"):
                p = q[:2] / q[2]
                out_p = p.T
                out_dp = None
                if derivative:
                    if self._r is not None:
                        dq = dq + math.pi * math.cos(math.pi * s) * self._r
                    out_dp = ((dq[:2] - p * dq[2]) / q[2]).T
        if not np.all(np.isfinite(out_p)) or (out_dp is not None and not np.all(np.isfinite(out_dp))):
            raise ValueError(f"the plan is not finite at s = {s}")
        return out_p, out_dp


def _epipole_and_inverse_depths(Hs: np.ndarray, A: np.ndarray, P1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``H - H_inf = e w^T`` (rank 1): e ~ K t (the translation's image) and, per plane
    point, ``w^T P1_i`` (its inverse depth at the desired pose, in e's units)."""
    U, S, Vt = np.linalg.svd(Hs - A)
    e = U[:, 0] * S[0]
    return e, Vt[0] @ P1


def off_plane_parallax(H_inf: ArrayLike, e: ArrayLike, p_desired: ArrayLike, p_current: ArrayLike) -> np.ndarray:
    """Parallax coefficients kappa_j with ``P0_j ~ H_inf P1_j + kappa_j e`` (least squares).

    For a point off the plane of H, ``(z0/z1) P0 = H_inf P1 + K t / z1``, and
    ``K t / z1`` is the epipole ``e`` (from ``H - H_inf = e w^T``) times the
    point's inverse depth in e's units: kappa_j plays the role ``w^T P1_i``
    plays for plane points, so the plan of eq. 12 / 20 extends to it.

    Raises:
        ValueError: when a point lies on the epipolar line through the epipole
            direction (kappa undetermined) or inputs are not finite.
    """
    A = _as_matrix(H_inf, "H_inf")
    e = _as_float_array(e, "e").reshape(3)
    P1 = _homogeneous(_as_pixels(p_desired, "p_desired")).T
    P0 = _homogeneous(_as_pixels(p_current, "p_current")).T
    a = np.cross(P0.T, (A @ P1).T)  # (M, 3)
    d = np.cross(P0.T, e[None, :])  # (M, 3)
    den = np.sum(d * d, axis=1)
    if np.any(den < 1e-18 * max(float(e @ e), 1e-300) * np.sum(P0.T**2, axis=1)):
        raise ValueError("an off-plane point lies on the epipole direction: its parallax is undetermined")
    return -np.sum(a * d, axis=1) / den


@_value_errors
def make_trajectory_plan(
    H: ArrayLike,
    H_inf: ArrayLike,
    p_desired: ArrayLike,
    x: ArrayLike | None = None,
    *,
    max_rotation_deg: float = DEFAULT_MAX_ROTATION_DEG,
    p_desired_off_plane: ArrayLike | None = None,
    p_current_off_plane: ArrayLike | None = None,
    retreat: float = 0.0,
    principal_guess: ArrayLike | None = None,
    rotation_lag: float = 0.0,
    turn: ArrayLike | None = None,
    intrinsics_guess: ArrayLike | None = None,
) -> ImageTrajectoryPlan:
    """Freeze an image-space plan: eq. 12 (``x`` None) or eq. 20 (``x`` given).

    Camera frame (IBUVS-C, eq. 12): ``P_s ~ H_inf(s)^-1 [(1-s) H + s H_inf] P1``,
    the image of a straight-line + geodesic motion of the camera.
    Tool frame (IBUVS-R, eq. 20): ``P_s ~ H_inf(s)^-1 [((1-s) H + s H_inf) P1
    + (s (H_inf - I) - (H_inf(s) - I)) x]``, the image of a straight-line +
    geodesic motion of the tool frame carrying the camera.

    The eigendecomposition of H_inf is computed once here. H_inf is taken at
    det 1 and H rescaled by ``scale_homography`` (both idempotent).

    Args:
        H: (3, 3) plane homography desired -> current.
        H_inf: (3, 3) infinite homography desired -> current.
        p_desired: (N, 2) or (N, 3) desired pixels P1 (of points on H's plane
            only: off-plane points are tens of px wrong).
        x: (N, 3) hand-eye term from ``estimate_hand_eye_term`` for the tool
            frame, or None for the camera frame.
        max_rotation_deg: refuse rotations beyond this angle.
        p_desired_off_plane, p_current_off_plane: (M, 2) desired and current
            pixels of points off H's plane (e.g. on the edge rig), planned too
            (plane + parallax, see ``off_plane_parallax``); the plan's points are
            then the N plane points followed by these M.
        retreat: beyond the paper, for visibility: the planned frame also
            backs away along its optical axis by ``retreat`` x the points'
            depth at the taught pose times sin(pi s) (none at either end), which
            draws the image towards the principal point while it turns. A
            retreat of depth d adds d / z1_i K e_z to point i's homogeneous
            image; 1 / z1_i is known up to one scale from H - H_inf (rank one,
            normalised here to mean 1), K e_z = [cx, cy, 1] is taken at
            ``principal_guess`` (e.g. the image centre; only the shape of the
            detour depends on it, not its ends).
        principal_guess: (2,) pixel, required with a retreat.
        rotation_lag: beyond the paper, for visibility: in (-1, 1), how the
            rotation is timed against the translation along the same line and
            geodesic (``plan_timing``; 0: in step). The image of a frame at u
            along its line and v along its geodesic is
            ``P ~ H_inf^-v [((1-u) H + u H_inf) P1 + (u (H_inf - I) - (H_inf^v - I)) x] ``
            (eq. 12 / 20 with the two parameters apart).
        turn: beyond the paper, for visibility: (3,) a rotation vector (rad) in the
            planned camera's frame by which the camera turns off its geodesic on the
            way, as ``R_c(s) = exp(sin(pi s) [turn]x)`` (none at either end), e.g. to
            look back towards the target; the line is unchanged (for the tool frame,
            the tool's line: the camera's offset turns with it through ``x``). A
            turned frame's homogeneous image is ``K R_c^T K^-1 (q + x) - x`` of the
            unturned one's q (x = 0 for the camera frame), with K taken at
            ``intrinsics_guess``. With the true K the plan is exactly the image of
            that motion; with a guess only the turn's image is off, by about the
            turn's angle times the error of f in px, never the ends (measured on a
            domain-study start with K guessed from the image size, f 17 % and the
            principal point 14 px off: 4.8 px at most along a 4.9 deg turn). With a
            retreat too, the camera backs away along its turned optical axis.
        intrinsics_guess: (3, 3) K, required with a turn (e.g. the camera model's).

    Raises:
        ValueError: non-finite or degenerate H / H_inf, bad shapes, no points,
            a rotation too close to 180 deg, a point that the planned path
            takes behind the camera, a turn that is not a finite 3-vector, or a
            turn without a usable ``intrinsics_guess``.
    """
    A = normalize_infinite_homography(_as_matrix(H_inf, "H_inf"))
    p1 = _as_pixels(p_desired, "p_desired")
    Hs = scale_homography(_as_matrix(H, "H"), A, p1)
    n = p1.shape[0]
    if n < 1:
        raise ValueError("p_desired has no points")
    if x is None:
        frame = "camera"
        xx = np.zeros((n, 3))
    else:
        frame = "tool"
        xx = _as_float_array(x, "x")
        if xx.shape != (n, 3):
            raise ValueError(f"x must have shape ({n}, 3) (one vector per point), got {xx.shape}")
    if not (math.isfinite(rotation_lag) and -1.0 < rotation_lag < 1.0):
        raise ValueError(f"rotation_lag must lie in (-1, 1), got {rotation_lag}")
    pp = _PrincipalPower.of(A, max_rotation_deg)
    P1 = _homogeneous(p1).T  # (3, N)
    xT = xx.T.copy()
    h = Hs @ P1  # the current image of each point, scaled z0 / z1
    inverse_depth = None  # of each planned point at the taught pose, up to one scale (for a retreat)
    if retreat:
        _, inverse_depth = _epipole_and_inverse_depths(Hs, A, P1)
    if (p_desired_off_plane is None) != (p_current_off_plane is None):
        raise ValueError("give both p_desired_off_plane and p_current_off_plane, or neither")
    if p_desired_off_plane is not None:
        q1 = _as_pixels(p_desired_off_plane, "p_desired_off_plane")
        q0 = _as_pixels(p_current_off_plane, "p_current_off_plane")
        if q0.shape != q1.shape:
            raise ValueError(f"off-plane points: {q1.shape[0]} desired but {q0.shape[0]} current")
        e, w_plane = _epipole_and_inverse_depths(Hs, A, P1)
        kappa = off_plane_parallax(A, e, q1, q0)
        if inverse_depth is not None:
            inverse_depth = np.concatenate([inverse_depth, kappa])
        Q1 = _homogeneous(q1).T
        h = np.hstack([h, A @ Q1 + np.outer(e, kappa)])
        if frame == "tool":
            # x_i = K R_CF p_FCo / z1_i: one vector g scaled by each point's inverse depth,
            # which is what the parallax coefficient measures (w_i for plane points).
            g = (xT @ w_plane) / float(w_plane @ w_plane)
            xT = np.hstack([xT, np.outer(g, kappa)])
        else:
            xT = np.hstack([xT, np.zeros((3, q1.shape[0]))])
        xx = xT.T.copy()
        P1 = np.hstack([P1, Q1])
        p1 = np.vstack([p1, q1])
    b = h + xT
    c = A @ P1 - h + (A - np.eye(3)) @ xT
    r = None
    if retreat:
        if not (math.isfinite(retreat) and retreat > 0):
            raise ValueError(f"retreat must be a positive fraction of the depth, got {retreat}")
        if principal_guess is None:
            raise ValueError("a retreat needs principal_guess (e.g. the image centre)")
        w = inverse_depth * np.sign(np.mean(inverse_depth))  # the SVD's sign is arbitrary
        if np.all(np.isfinite(w)) and np.all(w > 0.2 * np.mean(w)):
            inverse_depth = w / float(np.mean(w))
        else:
            # No usable translation (a pure rotation: H ~ H_inf) or a degenerate split:
            # the points taken at one depth (the target's extent is small against its distance).
            inverse_depth = np.ones(P1.shape[1])
        centre = np.append(_as_float_array(principal_guess, "principal_guess").reshape(2), 1.0)
        r = retreat * np.outer(centre, inverse_depth)
    turned = None
    turn_vector = (0.0, 0.0, 0.0)
    if turn is not None:
        w = _as_float_array(turn, "turn").reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"turn must be a finite rotation vector of 3 elements, got {w.tolist()}")
        if np.any(w):
            if intrinsics_guess is None:
                raise ValueError("a turn needs intrinsics_guess (a 3x3 K)")
            Kg = _as_matrix(intrinsics_guess, "intrinsics_guess")
            theta = float(np.linalg.norm(w))
            W = skew(w / theta)
            Kg_inv = np.linalg.inv(Kg)
            turned = (Kg @ W @ Kg_inv, Kg @ W @ W @ Kg_inv, theta)
            turn_vector = tuple(float(c) for c in w)
    Wb = Wc = None
    if pp.V is not None:
        Wb = pp.V_inv @ b
        Wc = pp.V_inv @ c
    plan = ImageTrajectoryPlan(
        frame=frame,
        H=Hs,
        H_inf=A,
        p_desired=p1,
        x=xx,
        rotation_angle_deg=pp.angle_deg,
        _power=pp,
        _b=b,
        _c=c,
        _xT=xT,
        _Wb=Wb,
        _Wc=Wc,
        _r=r,
        retreat=float(retreat),
        rotation_lag=float(rotation_lag),
        _turn=turned,
        turn=turn_vector,
    )
    for arr in (plan.H, plan.H_inf, plan.p_desired, plan.x, b, c, xT):
        arr.setflags(write=False)
    s = np.linspace(0.0, 1.0, _FEASIBILITY_SAMPLES)
    depth = plan._q(s)[0][:, 2, :]
    if not np.all(np.isfinite(depth)):
        raise ValueError("the plan is not finite (degenerate H / H_inf)")
    k, i = np.unravel_index(np.argmin(depth), depth.shape)
    if depth[k, i] < _MIN_DEPTH_RATIO:
        raise ValueError(
            f"the planned path takes point {int(i)} behind the camera (depth ratio "
            f"{depth[k, i]:.2g} at s = {s[k]:.3f}); the {frame}-frame plan is infeasible"
        )
    return plan


#: Retreats tried, in order, when no turn or retiming keeps the view (fractions of the depth);
#: the smallest that keeps the margin is then refined by bisection.
VISIBILITY_RETREATS = (0.01, 0.02, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3, 0.45, 0.6, 0.8, 1.0)

#: Turns off the geodesic tried first when the shortest plan leaves the view
#: (``make_trajectory_plan``'s ``turn``): their peak angles in deg, about each of ``VISIBILITY_TURN_AXES``.
VISIBILITY_TURNS_DEG = (2.0, 4.0, 7.0, 10.0, 15.0, 20.0, 30.0, 45.0)

#: The axes of those turns, in the planned camera's frame: tilt (about x), pan (about y),
#: their diagonals, and roll (about the optical axis, z).
VISIBILITY_TURN_AXES = tuple(
    tuple(float(c) for c in a / np.linalg.norm(a))
    for a in np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0],
                       [0, 0, 1], [0, 0, -1]], dtype=float)
)

#: Rotation lags tried when no turn in step keeps the view (``plan_timing``):
#: the same line and geodesic, the rotation held back (> 0) or the translation (< 0).
VISIBILITY_LAGS = (0.2, -0.2, 0.4, -0.4, 0.6, -0.6, 0.8, -0.8, 0.9, -0.9, 0.99, -0.99)


def plan_view_margin(plan: ImageTrajectoryPlan, image_size: tuple[int, int], num_samples: int = 65) -> float:
    """The smallest distance in px of any planned point from the image border over s in
    [0, 1] (negative: the plan takes a point outside the image)."""
    width, height = image_size
    P = plan.evaluate(np.linspace(0.0, 1.0, num_samples))
    margin = np.minimum(np.minimum(P[..., 0], width - P[..., 0]), np.minimum(P[..., 1], height - P[..., 1]))
    return float(np.min(margin))


@dataclass(frozen=True)
class VisiblePlan:
    """A plan and why it was chosen (see ``make_visible_trajectory_plan``)."""

    plan: ImageTrajectoryPlan
    kind: str  # "shortest" | "visibility" (its plan.rotation_lag, plan.turn and plan.retreat say how)
    margin_px: float  # its predicted smallest distance from the border
    shortest_margin_px: float  # the shortest path's (negative: it leaves the view)


def make_visible_trajectory_plan(
    H: ArrayLike,
    H_inf: ArrayLike,
    p_desired: ArrayLike,
    x: ArrayLike | None = None,
    *,
    image_size: tuple[int, int],
    margin_px: float,
    retreats: tuple[float, ...] = VISIBILITY_RETREATS,
    lags: tuple[float, ...] = VISIBILITY_LAGS,
    turns_deg: tuple[float, ...] = VISIBILITY_TURNS_DEG,
    intrinsics_guess: ArrayLike | None = None,
    **kwargs,
) -> VisiblePlan:
    """The shortest plan when it keeps every point ``margin_px`` inside the image,
    otherwise one that does, as short as possible:

    1. the same straight line, with the camera turning off its geodesic on the way to
       look back towards the target (``make_trajectory_plan``'s ``turn``, beyond the
       paper; the calibrated 2-1/2-D variant that servos a point's image with a
       straight translation, t + (x, y) + theta u_z, leaves the geodesic too): the
       first of ``turns_deg`` (ascending) at which a turn about one of
       ``VISIBILITY_TURN_AXES`` keeps the margin, then bisected (5 halvings) along the
       axis that kept the most. The path stays the straight line; the rotation
       travelled grows only by the turn's out-and-back, second order when it is
       across the geodesic's axis; and the plan lasts about as long as the shortest;
    2. else the same straight line and geodesic, retimed (``make_trajectory_plan``'s
       ``rotation_lag``: the frame turns later or earlier along its line, which moves
       where the target appears on the way while the path and the rotation stay the
       shortest): the smallest |lag| of ``lags`` that keeps ``margin_px``. Second,
       because a retimed plan runs its turn and its line one after the other under
       one time scaling and lasts up to ~3.7x as long (25-49 s against 8-16 s for the
       turn, on 21 domain-study starts), and a real arm drifts over that time where
       the image barely sees it (measured with the station's arm: 1.089 against
       1.005 x the straight line on one start);
    3. else a turn again, timed with the lag that came closest;
    4. else a detour: the planned frame backs away along its optical axis on the way
       (the smallest of ``retreats`` (ascending) that keeps the margin, refined by
       6 halvings; ``make_trajectory_plan``'s ``retreat``, the principal point taken
       from ``intrinsics_guess``, else the image centre), in step or timed with the
       lag that came closest, whichever needs the smaller retreat.

    When none keeps it, the plan with the largest margin of those tried (the caller may
    refuse it).

    A point that starts nearer the border than ``margin_px`` (a re-plan while
    tracking, from an image where a feature drifted outwards) asks for no more
    than it has: the margin kept is the smaller of ``margin_px`` and the start's.

    Args:
        H, H_inf, p_desired, x, kwargs: as for ``make_trajectory_plan``.
        image_size: (width, height) in px.
        margin_px: the distance from the border every planned point keeps.
        retreats, lags, turns_deg: the candidates of each kind (empty: none tried).
        intrinsics_guess: (3, 3) K the turns are drawn with, and whose principal
            point the retreats take (e.g. the camera model's); None: the principal
            point at the image centre and fx = fy = (width + height) / 4.

    Raises:
        ValueError: as ``make_trajectory_plan`` for the shortest plan, or an
            ``intrinsics_guess`` that is not a finite K with fx, fy > 0.
    """
    shortest = make_trajectory_plan(H, H_inf, p_desired, x, **kwargs)
    m0 = plan_view_margin(shortest, image_size)
    m_start = plan_view_margin(shortest, image_size, num_samples=1)  # s = 0: the image seen now
    margin_px = min(margin_px, m_start - 1e-6)  # (the plans evaluate s = 0 to within 1e-12 px)
    if m0 >= margin_px:
        return VisiblePlan(shortest, "shortest", m0, m0)
    best = VisiblePlan(shortest, "shortest", m0, m0)
    if intrinsics_guess is None:
        f = (image_size[0] + image_size[1]) / 4.0
        K_guess = np.array([[f, 0.0, image_size[0] / 2.0], [0.0, f, image_size[1] / 2.0], [0.0, 0.0, 1.0]])
    else:
        K_guess = _as_matrix(intrinsics_guess, "intrinsics_guess")
        if not (K_guess[0, 0] > 0 and K_guess[1, 1] > 0 and np.allclose(K_guess[2], [0.0, 0.0, 1.0])
                and K_guess[1, 0] == 0.0):
            raise ValueError(f"intrinsics_guess must be a K with fx, fy > 0, got {K_guess.tolist()}")
    centre = (float(K_guess[0, 2]), float(K_guess[1, 2]))

    def attempt(retreat: float, lag: float, turn: np.ndarray | None = None) -> VisiblePlan | None:
        try:
            plan = make_trajectory_plan(H, H_inf, p_desired, x, retreat=retreat, principal_guess=centre,
                                        rotation_lag=lag, turn=turn, intrinsics_guess=K_guess, **kwargs)
        except ValueError:
            return None
        return VisiblePlan(plan, "visibility", plan_view_margin(plan, image_size), m0)

    def least_keeping(low: float, high: float, found: VisiblePlan, plan_at, halvings: int) -> VisiblePlan:
        """Bisection: the plan of the least value in (low, high] that keeps the margin
        (``found``, at ``high``, does; ``plan_at(value)`` makes one), to (high - low) / 2**halvings."""
        for _ in range(halvings):
            mid = (low + high) / 2.0
            trial = plan_at(mid)
            if trial is not None and trial.margin_px >= margin_px:
                high, found = mid, trial
            else:
                low = mid
        return found

    def least_turn(lag: float) -> tuple[VisiblePlan | None, VisiblePlan | None]:
        """(the least turn that keeps the margin or None, the largest-margin turn tried)."""
        low, widest = 0.0, None
        for size in turns_deg:
            tried = [(axis, attempt(0.0, lag, math.radians(size) * np.asarray(axis))) for axis in VISIBILITY_TURN_AXES]
            for _, p in tried:
                if p is not None and (widest is None or p.margin_px > widest.margin_px):
                    widest = p
            keeping = [(axis, p) for axis, p in tried if p is not None and p.margin_px >= margin_px]
            if keeping:
                axis, found = max(keeping, key=lambda ap: ap[1].margin_px)

                def turn_at(deg: float) -> VisiblePlan | None:
                    return attempt(0.0, lag, math.radians(deg) * np.asarray(axis))

                return least_keeping(low, size, found, turn_at, 5), widest
            low = size
        return None, widest

    in_step, widest_in_step = least_turn(0.0)  # the least turn in step
    if in_step is not None:
        return in_step
    widest_turns = [widest_in_step]

    for size in sorted({abs(lag) for lag in lags}):  # the least retiming that keeps the margin
        tried = [p for p in (attempt(0.0, lag) for lag in lags if abs(lag) == size) if p is not None]
        keeping = [p for p in tried if p.margin_px >= margin_px]
        if keeping:  # (of the two signs, the larger margin)
            return max(keeping, key=lambda p: p.margin_px)
        for p in tried:
            if p.margin_px > best.margin_px:
                best = p

    closest = best.plan.rotation_lag
    lags_tried = (0.0,) if closest == 0.0 else (0.0, closest)
    if closest != 0.0:  # a turn timed with the lag that came closest
        lagged, widest_lagged = least_turn(closest)
        if lagged is not None:
            return lagged
        widest_turns.append(widest_lagged)

    def least_retreat(lag: float) -> tuple[VisiblePlan | None, VisiblePlan | None]:
        """(the least retreat that keeps the margin or None, the largest-margin plan tried)."""
        low, widest = 0.0, None
        for retreat in retreats:
            found = attempt(retreat, lag)
            if found is None:
                low = retreat
                continue
            if widest is None or found.margin_px > widest.margin_px:
                widest = found
            if found.margin_px >= margin_px:  # the smallest retreat that keeps it, to 1/64 of the step
                return least_keeping(low, retreat, found, lambda r: attempt(r, lag), 6), widest
            low = retreat
        return None, widest

    # The detour in step, and timed with the lag that came closest: the smaller retreat.
    searched = [least_retreat(lag) for lag in lags_tried]
    detours = [found for found, _ in searched if found is not None]
    if detours:
        return min(detours, key=lambda d: d.plan.retreat)
    for widest in widest_turns + [w for _, w in searched]:  # none keeps it: the largest margin tried
        if widest is not None and widest.margin_px > best.margin_px:
            best = widest
    return best


def plan_camera_trajectory(
    H: ArrayLike,
    H_inf: ArrayLike,
    p_desired: ArrayLike,
    s: ArrayLike,
    *,
    max_rotation_deg: float = DEFAULT_MAX_ROTATION_DEG,
) -> np.ndarray:
    """Eq. 12 (IBUVS-C): image trajectory of the shortest camera motion.

    ``P_s ~ H_inf(s)^-1 [(1-s) H + s H_inf] P1`` with H, H_inf desired ->
    current (any scale: normalized inside).

    Args:
        H, H_inf: (3, 3) homographies desired -> current.
        p_desired: (N, 2) or (N, 3) desired pixels of the plane points.
        s: scalar or 1-D array in [0, 1].

    Returns:
        (len(s), N, 2) pixels; s = 0 gives ``H P1`` (the current image), s = 1
        gives P1.

    Raises:
        ValueError: see ``make_trajectory_plan``; s outside [0, 1].
    """
    return make_trajectory_plan(H, H_inf, p_desired, None, max_rotation_deg=max_rotation_deg).evaluate(s)


def plan_tool_trajectory(
    H: ArrayLike,
    H_inf: ArrayLike,
    p_desired: ArrayLike,
    x: ArrayLike,
    s: ArrayLike,
    *,
    max_rotation_deg: float = DEFAULT_MAX_ROTATION_DEG,
) -> np.ndarray:
    """Eq. 20 (IBUVS-R): image trajectory of the shortest tool-frame motion.

    ``P_s ~ H_inf(s)^-1 [((1-s) H + s H_inf) P1 + (s (H_inf - I) - (H_inf(s) - I)) x]``.

    Args:
        H, H_inf: (3, 3) homographies desired -> current.
        p_desired: (N, 2) or (N, 3) desired pixels of the plane points.
        x: (N, 3) hand-eye term (``estimate_hand_eye_term``) computed with the
            same scaled H.
        s: scalar or 1-D array in [0, 1].

    Returns:
        (len(s), N, 2) pixels.

    Raises:
        ValueError: see ``make_trajectory_plan``; s outside [0, 1].
    """
    if x is None:
        raise ValueError("plan_tool_trajectory needs the hand-eye term x")
    return make_trajectory_plan(H, H_inf, p_desired, x, max_rotation_deg=max_rotation_deg).evaluate(s)


@_value_errors
def max_image_speed(plan: ImageTrajectoryPlan, num_samples: int = 257) -> float:
    """Largest image speed ``max_i |dP_i/ds|`` over s in [0, 1], px per unit s.

    A grid of ``num_samples`` values of s, then a bounded scalar refinement
    around the best sample. A time scaling s(t) of duration T with peak
    ds/dtau = r gives image speeds at most ``r * max_image_speed / T`` px/s.
    """
    if num_samples < 3:
        raise ValueError("num_samples must be at least 3")
    s = np.linspace(0.0, 1.0, int(num_samples))
    speed = np.linalg.norm(plan.derivative(s), axis=2).max(axis=1)
    return refined_grid_max(s, speed, lambda si: float(np.linalg.norm(plan.derivative_at(si), axis=1).max()))


def refined_grid_max(x: np.ndarray, values: np.ndarray, f: Callable[[float], float]) -> float:
    """The maximum of f over [x[0], x[-1]] from its ``values`` on the grid ``x``: the best
    sample, refined by a bounded scalar search between its two neighbours."""
    k = int(np.argmax(values))
    best = float(values[k])
    lo, hi = x[max(k - 1, 0)], x[min(k + 1, x.size - 1)]
    res = scipy.optimize.minimize_scalar(lambda xi: -f(xi), bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-6})
    if np.isfinite(res.fun):
        best = max(best, -float(res.fun))
    return best


# --------------------------------------------------------------------------
# Hand-eye term (eq. 17-18).


class HandEyeRankWarning(UserWarning):
    """The hand-eye term was solved from a rank-2 system (one calibration
    rotation, or rotations about parallel axes): its component along the
    rotation axis is unknown and set to zero."""


@dataclass(frozen=True)
class HandEyeEstimate:
    """Result of ``solve_hand_eye_term``.

    Attributes:
        x: (N, 3) hand-eye term per point, ``x_i = K R_CF p_FCo / z1_i``.
        num_rotations: calibration rotations used.
        rank: rank of the solved system: 3 (full) or 2 (truncated).
        truncated: True when rank is 2; x then misses its component along
            ``unresolved_direction``.
        unresolved_direction: (3,) unit homogeneous direction (the image of
            the rotation axis, ``K R_CF k``) along which x is unknown, or None.
        condition: sigma_max / sigma_min of the conditioned stacked system
            over the rank used.
    """

    x: np.ndarray
    num_rotations: int
    rank: int
    truncated: bool
    unresolved_direction: np.ndarray | None
    condition: float


@_value_errors
def solve_hand_eye_term(
    H: ArrayLike,
    rotations: Sequence[tuple[ArrayLike, ArrayLike]],
    p_desired: ArrayLike,
    *,
    H_inf: ArrayLike | None = None,
    min_rotation: float = 1e-3,
) -> HandEyeEstimate:
    """Eq. 17-18 stacked over calibration rotations, by least squares.

    For each pure rotation r of the tool frame about its own origin, from the
    pose where H was measured, with ``H_r``, ``H_r_inf`` mapping image 0 ->
    image r: ``(H_r_inf - I) x_i = (H_r - H_r_inf) H P1_i``. One rotation
    gives a rank-2 system (the axis component is lost: 20-55 px plan errors);
    two about different axes recover x exactly. The system is solved in
    Hartley-conditioned pixel coordinates; with rank 2 the minimum-norm
    (truncated) solution in those coordinates is returned.

    x does not depend on the current pose (``K R_CF p_FCo / z1_i``), so it
    stays valid when re-planning from a later image.

    Args:
        H: (3, 3) desired -> current homography at the calibration pose,
            already scaled by ``scale_homography`` (or pass ``H_inf``).
        rotations: sequence of (H_r, H_r_inf) pairs, any scale (each is
            normalized: det(H_r_inf) = 1, H_r scaled against it by
            ``scale_homography`` conditioned on the image-0 marks ``H P1``).
        p_desired: (N, 2) or (N, 3) desired pixels.
        H_inf: optional desired -> current infinite homography; if given H is
            rescaled with it.
        min_rotation: smallest accepted |H_r_inf - I| (2-norm, conditioned
            coordinates, about the angle in rad).

    Raises:
        ValueError: no rotation, bad shapes, non-finite or degenerate input, a
            calibration rotation that is (close to) the identity.
    """
    Hm = _as_matrix(H, "H")
    if H_inf is not None:
        Hm = scale_homography(Hm, H_inf)
    p1 = _as_pixels(p_desired, "p_desired")
    n = p1.shape[0]
    if n < 1:
        raise ValueError("p_desired has no points")
    try:
        pairs = list(rotations)
    except TypeError as e:
        raise ValueError("rotations must be a sequence of (H_r, H_r_inf) pairs") from e
    if not pairs:
        raise ValueError("the hand-eye term needs at least one calibration rotation (two for full rank)")
    T = _hartley_transform(p1, "p_desired") if n > 1 else _similarity(p1[0], 1.0)
    T_inv = np.linalg.inv(T)
    HP1 = Hm @ _homogeneous(p1).T  # (3, N)
    # The marks in image 0 (where the rotations start), to condition the
    # rank-1 scale of each H_r as scale_homography(H_r, H_r_inf, p_0) does.
    p0 = (HP1[:2] / HP1[2]).T if np.all(np.abs(HP1[2]) > 1e-12 * np.abs(HP1).max()) else None
    if p0 is not None and not np.all(np.isfinite(p0)):
        p0 = None
    A_rows, B_rows = [], []
    for r, pair in enumerate(pairs):
        try:
            H_r, H_r_inf = pair
        except (TypeError, ValueError) as e:
            raise ValueError(f"rotations[{r}] must be a pair (H_r, H_r_inf)") from e
        Ar_inf = normalize_infinite_homography(_as_matrix(H_r_inf, f"rotations[{r}] H_r_inf"))
        Ar = scale_homography(_as_matrix(H_r, f"rotations[{r}] H_r"), Ar_inf, p0 if n >= 2 else None)
        A_r = T @ (Ar_inf - np.eye(3)) @ T_inv
        if not np.linalg.norm(A_r, 2) > min_rotation:
            raise ValueError(
                f"calibration rotation {r} is too small (|H_r_inf - I| = {np.linalg.norm(A_r, 2):.1e}); "
                "rotate the tool by 15-30 deg"
            )
        A_rows.append(A_r)
        B_rows.append(T @ (Ar - Ar_inf) @ HP1)
    A = np.vstack(A_rows)
    B = np.vstack(B_rows)
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    rank = 3 if (len(pairs) >= 2 and S[2] > 1e-6 * S[0]) else 2
    xn = Vt[:rank].T @ ((U[:, :rank].T @ B) / S[:rank, None])
    x = (T_inv @ xn).T
    unresolved = None
    if rank == 2:
        d = T_inv @ Vt[2]
        unresolved = d / np.linalg.norm(d)
    if not np.all(np.isfinite(x)):
        raise ValueError("solve_hand_eye_term: non-finite result")
    return HandEyeEstimate(
        x=x,
        num_rotations=len(pairs),
        rank=rank,
        truncated=rank == 2,
        unresolved_direction=unresolved,
        condition=float(S[0] / S[rank - 1]),
    )


def estimate_hand_eye_term(
    H: ArrayLike,
    rotations: Sequence[tuple[ArrayLike, ArrayLike]],
    p_desired: ArrayLike,
    *,
    H_inf: ArrayLike | None = None,
) -> np.ndarray:
    """Hand-eye term ``x_i = K R_CF p_FCo / z1_i`` per point (eq. 17-18).

    See ``solve_hand_eye_term`` (which also returns rank and conditioning).
    With one calibration rotation (or parallel axes) the rank-2 truncated
    solution is returned and a ``HandEyeRankWarning`` is issued.

    Args:
        H: (3, 3) desired -> current homography at the calibration pose,
            already scaled by ``scale_homography`` (or pass ``H_inf``).
        rotations: sequence of (H_r, H_r_inf) pairs mapping image 0 -> image r,
            one per pure tool rotation about the tool origin.
        p_desired: (N, 2) or (N, 3) desired pixels.

    Returns:
        (N, 3) x.

    Raises:
        ValueError: see ``solve_hand_eye_term``.
    """
    est = solve_hand_eye_term(H, rotations, p_desired, H_inf=H_inf)
    if est.truncated:
        warnings.warn(
            HandEyeRankWarning(
                f"hand-eye term from a rank-2 system ({est.num_rotations} rotation(s)): its component "
                "along the calibration rotation axis is unknown (set to zero); use two rotations "
                "about different axes"
            ),
            stacklevel=2,
        )
    return est.x

