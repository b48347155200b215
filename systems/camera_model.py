"""A pinhole camera model of the eye-in-hand set-up, fitted from images and the
arm's known motions, and the image Jacobian it implies.

The servo side may not read K, the hand-eye transform or the target; it may
*estimate* them. Every sample pairs the tool pose X_WF(q) (from the
arm's own kinematics) with the pixels seen there. A static target, a rigid
camera mount and a pinhole camera explain all samples with few parameters:

- intrinsics k = (fx, fy, cx, cy, skew), K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]];
- the camera pose in the tool frame X_FC (6);
- each point's world position p_W (3 per point; the arm's base is known and
  the target static).

Why a model: the unstructured Jacobian estimators (Broyden, RLS, Kalman) learn
each of its 2N x 6 entries from feature differences, and detection noise
divided by small steps swamps its weak directions (a tilt and a sideways shift
of a distant plate look alike). Here those directions follow from the point
depths and the geometry, which every sample constrains.

Pure functions (numpy/scipy), tested without a simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from uvs.systems.immutable import Immutable

from .features import ImageFeatures, servo_features
from .vision_geometry import estimate_homography, skew

__all__ = [
    "CameraModel",
    "CameraModelFit",
    "ModelSamples",
    "fit_camera_model",
    "hand_eye_term",
    "initial_camera_model",
    "intrinsic_matrix",
    "point_tool_jacobian",
    "solve_tool_pose",
]


def intrinsic_matrix(intrinsics: np.ndarray) -> np.ndarray:
    """K from (fx, fy, cx, cy, skew)."""
    fx, fy, cx, cy, s = np.asarray(intrinsics, dtype=float)
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _so3_right_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_r(phi): exp([phi + dphi]x) = exp([phi]x) exp([J_r(phi) dphi]x) to first order."""
    phi = np.asarray(phi, dtype=float)
    theta = float(np.linalg.norm(phi))
    W = skew(phi)
    if theta < 1e-6:
        return np.eye(3) - 0.5 * W + W @ W / 6.0
    return np.eye(3) - (1.0 - math.cos(theta)) / theta**2 * W + (theta - math.sin(theta)) / theta**3 * (W @ W)


def _so3_exp(phi: np.ndarray) -> np.ndarray:
    """exp([phi]x), the rotation matrix of a rotation vector (Rodrigues' formula; ~30x
    cheaper than scipy's Rotation for one vector, which the fit's every step needs)."""
    phi = np.asarray(phi, dtype=float)
    theta = math.sqrt(float(phi @ phi))
    W = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * (W @ W)
    return np.eye(3) + (math.sin(theta) / theta) * W + ((1.0 - math.cos(theta)) / theta**2) * (W @ W)


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcast): np.cross without its axis handling."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _invert(X: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    R = X[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(X)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, X[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def point_tool_jacobian(
    intrinsics: np.ndarray, X_FC: np.ndarray, uv: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """The image Jacobian of N points w.r.t. the tool's body twist [w; v] (in F).

    A static point at camera coordinates p_C moves as
    dp_C/dt = ([p_C]x R_CF + R_CF [p_FC]x) w - R_CF v when the tool moves with
    body twist (w, v); its pixel p = K p_C / z moves as (1/z) B dp_C/dt with
    B = [[fx, skew, cx - u], [0, fy, cy - v]]. Writing p_C = z K^-1 [u, v, 1]
    gives, per point, L_v = -(1/z) B R_CF and L_w = B [K^-1 p]x R_CF - L_v [p_FC]x:
    the classic interaction matrix in pixel units, moved to the tool frame.

    Args:
        intrinsics: (fx, fy, cx, cy, skew).
        X_FC: (4, 4) camera pose in the tool frame.
        uv: (N, 2) pixels the Jacobian is evaluated at (e.g. measured).
        depth: (N,) the points' depths z along the optical axis.

    Returns:
        (2N, 6) L, rows [u0, v0, u1, v1, ...], columns [w; v]; NaN rows
        where depth is not positive or the inputs are not finite.
    """
    fx, fy, cx, cy, s = np.asarray(intrinsics, dtype=float)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    z = np.asarray(depth, dtype=float).reshape(-1)
    R_CF = np.asarray(X_FC, dtype=float)[:3, :3].T
    p_FC = np.asarray(X_FC, dtype=float)[:3, 3]
    N = uv.shape[0]
    B = np.zeros((N, 2, 3))
    B[:, 0, 0], B[:, 0, 1], B[:, 0, 2] = fx, s, cx - uv[:, 0]
    B[:, 1, 1], B[:, 1, 2] = fy, cy - uv[:, 1]
    # K^-1 [u, v, 1] of the upper-triangular K, by back substitution.
    ray = np.empty((N, 3))
    ray[:, 1] = (uv[:, 1] - cy) / fy
    ray[:, 0] = (uv[:, 0] - cx - s * ray[:, 1]) / fx
    ray[:, 2] = 1.0
    # As (2N x 3) products (B's rows e: e^T [ray]x = (e x ray)^T), not N stacked 2 x 3 ones:
    # the model's J is evaluated at every control tick.
    with np.errstate(divide="ignore", invalid="ignore"):
        L_v = (B.reshape(2 * N, 3) @ R_CF) / -np.repeat(z, 2)[:, None]
    L_w = _cross_rows(B, ray[:, None, :]).reshape(2 * N, 3) @ R_CF - L_v @ skew(p_FC)
    L = np.concatenate([L_w, L_v], axis=1)
    bad = ~((z > 0) & np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1]))
    L[np.repeat(bad, 2)] = np.nan
    return L


@dataclass(frozen=True)
class CameraModel(Immutable):
    """Estimated intrinsics, hand-eye transform and point positions.

    Attributes:
        intrinsics: (5,) fx, fy, cx, cy, skew in px.
        X_FC: (4, 4) camera pose in the tool frame.
        p_W: (N, 3) point positions in the world (NaN where not modelled).
        point_ok: (N,) points the model covers.
    """

    intrinsics: np.ndarray
    X_FC: np.ndarray
    p_W: np.ndarray
    point_ok: np.ndarray

    def __post_init__(self) -> None:
        for name, dtype in (("intrinsics", float), ("X_FC", float), ("p_W", float), ("point_ok", bool)):
            value = np.array(getattr(self, name), dtype=dtype)
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def K(self) -> np.ndarray:
        return intrinsic_matrix(self.intrinsics)

    @property
    def num_points(self) -> int:
        return int(self.p_W.shape[0])

    def camera_points(self, X_WF: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame with the tool at X_WF (4, 4)."""
        X_WC = np.asarray(X_WF, dtype=float) @ self.X_FC
        return (self.p_W - X_WC[:3, 3]) @ X_WC[:3, :3]  # R_WC^T (p_W - p_WC), row by row

    def project(self, X_WF: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((N, 2) pixels, (N,) depths) predicted with the tool at X_WF."""
        p_C = self.camera_points(X_WF)
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = p_C @ self.K.T
            return uvw[:, :2] / uvw[:, 2:3], p_C[:, 2]

    def tool_jacobian(self, X_WF: np.ndarray, uv_measured: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """L (2N, 6) w.r.t. the tool's body twist at X_WF, and its usable rows.

        Evaluated at ``uv_measured`` where it is finite (e.g. points the model
        does not hold fixed, whose bearing the image knows better) with the
        model's depths; at the model's own projections elsewhere (for fixed
        points under detector noise the better choice: noisy pixels move J's
        weak directions from frame to frame).
        """
        uv_model, z = self.project(X_WF)
        uv = uv_model
        if uv_measured is not None:
            m = np.asarray(uv_measured, dtype=float).reshape(-1, 2)
            uv = np.where(np.all(np.isfinite(m), axis=1)[:, None], m, uv_model)
        L = point_tool_jacobian(self.intrinsics, self.X_FC, uv, z)
        rows = np.repeat(self.point_ok, 2) & np.all(np.isfinite(L), axis=1)
        return np.where(rows[:, None], L, 0.0), rows


@dataclass(frozen=True)
class ModelSamples(Immutable):
    """Tool poses and the pixels seen there.

    Attributes:
        X_WF: (S, 4, 4) tool poses (from the arm's kinematics).
        uv: (S, N, 2) pixels (anything where invalid).
        valid: (S, N) True where point i was seen in sample s.
    """

    X_WF: np.ndarray
    uv: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        X = np.asarray(self.X_WF, dtype=float).reshape(-1, 4, 4)
        uv = np.asarray(self.uv, dtype=float)
        valid = np.asarray(self.valid, dtype=bool)
        if uv.ndim != 3 or uv.shape[2] != 2 or uv.shape[0] != X.shape[0] or valid.shape != uv.shape[:2]:
            raise ValueError(
                f"ModelSamples: X_WF {X.shape}, uv {uv.shape}, valid {valid.shape} must be (S, 4, 4), (S, N, 2), (S, N)"
            )
        valid = valid & np.all(np.isfinite(uv), axis=2) & np.all(np.isfinite(X), axis=(1, 2))[:, None]
        for name, value in (("X_WF", X), ("uv", np.where(valid[..., None], uv, 0.0)), ("valid", valid)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def num_samples(self) -> int:
        return int(self.X_WF.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.uv.shape[1])


@dataclass(frozen=True)
class CameraModelFit:
    """The outcome of a fit.

    Attributes:
        model: the fitted model (None when the fit failed).
        ok: the fit converged to a usable model (finite, points in front,
            reprojection RMS at most the threshold).
        reason: why it is not ok ("" when ok).
        rms_px: reprojection RMS over the valid observations of every
            modelled point.
        max_px: largest reprojection error.
        num_samples: samples used.
        num_observations: valid (sample, point) pairs used (every modelled point).
        condition_number: of the fit's Jacobian with unit-norm columns at the
            solution (how well the samples determine the parameters), for the
            shared parameters and the rigid points (the fit that sets K and X_FC).
        nfev: residual evaluations.
    """

    model: CameraModel | None
    ok: bool
    reason: str
    rms_px: float
    max_px: float
    num_samples: int
    num_observations: int
    condition_number: float
    nfev: int


# --------------------------------------------------------------------------
# Initialisation from a linear (batch) Jacobian


def _rotation_field_fit(
    L: np.ndarray, uv: np.ndarray, intrinsics: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """For given intrinsics: R_CF, p_FC and inverse depths that best explain L.

    From point_tool_jacobian, L_w + L_v [p_FC]x = B [K^-1 p]x R_CF is linear in
    (M = R_CF, p_FC): solve it by least squares, project M on SO(3)
    (Procrustes), refit p_FC, then each inverse depth from L_v = -rho B R_CF.

    Returns:
        (relative residual, R_CF, p_FC, rho (N,)).
    """
    N = uv.shape[0]
    L = L.reshape(N, 2, 6)
    L_w, L_v = L[:, :, :3], L[:, :, 3:]
    fx, fy, cx, cy, s = intrinsics
    B = np.zeros((N, 2, 3))
    B[:, 0, 0], B[:, 0, 1], B[:, 0, 2] = fx, s, cx - uv[:, 0]
    B[:, 1, 1], B[:, 1, 2] = fy, cy - uv[:, 1]
    ray = np.linalg.solve(intrinsic_matrix(intrinsics), np.column_stack([uv, np.ones(N)]).T).T
    G = B @ skew(ray)  # (N, 2, 3): pixel rates of a pure camera rotation
    # Unknowns x = [vec(M) row-major (9), p_FC (3)]; L_w[:, :, j] = G M[:, j] - (L_v [p]x)[:, :, j].
    E = [skew(e) for e in np.eye(3)]  # [p]x = sum_k p_k E_k
    rows, rhs = [], []
    for j in range(3):
        A = np.zeros((N, 2, 12))
        for a in range(3):
            A[:, :, 3 * a + j] = G[:, :, a]  # M[a, j]
        for k in range(3):
            A[:, :, 9 + k] = (L_v @ E[k])[:, :, j]
        rows.append(A.reshape(2 * N, 12))
        rhs.append(L_w[:, :, j].reshape(2 * N))
    A, b = np.vstack(rows), np.concatenate(rhs)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    U, _, Vt = np.linalg.svd(x[:9].reshape(3, 3))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    # p_FC with R fixed.
    b2 = b - A[:, :9] @ R.reshape(9)
    p, *_ = np.linalg.lstsq(A[:, 9:], b2, rcond=None)
    BR = B @ R
    rho = -np.einsum("nij,nij->n", L_v, BR) / np.maximum(np.einsum("nij,nij->n", BR, BR), 1e-300)
    model = np.concatenate([G @ R - L_v @ skew(p), -rho[:, None, None] * BR], axis=2)
    res = float(np.linalg.norm(model - L) / max(np.linalg.norm(L), 1e-300))
    return res, R, p, rho


def initial_camera_model(
    L: np.ndarray,
    uv: np.ndarray,
    rows_ok: np.ndarray,
    X_WF: np.ndarray,
    image_size: tuple[int, int],
    focal_range: tuple[float, float] = (0.15, 5.0),
) -> tuple[CameraModel | None, str]:
    """A first camera model from a linear image Jacobian, without ground truth.

    The principal point starts at the image centre and the skew at 0; the
    focal length (fx = fy) is searched on a log grid over ``focal_range`` x
    the image width and refined by golden-section search, scoring each by
    how well L's rotational block matches a rotated camera's rotation field
    (:func:`_rotation_field_fit`); the winner gives R_CF, p_FC and the
    depths (from the translational block).

    Args:
        L: (2N, 6) image Jacobian w.r.t. the tool's body twist, near X_WF.
        uv: (N, 2) pixels at X_WF.
        rows_ok: (2N,) rows of L that were fitted.
        X_WF: (4, 4) the tool pose of uv.
        image_size: (width, height) in px (the image's own size, not a calibration).
        focal_range: the focal lengths tried, in image widths.

    Returns:
        (model or None, reason it failed).
    """
    L = np.asarray(L, dtype=float)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    N = uv.shape[0]
    pts = np.asarray(rows_ok, dtype=bool).reshape(N, 2).all(axis=1) & np.all(np.isfinite(uv), axis=1)
    pts &= np.all(np.isfinite(L.reshape(N, 12)), axis=1)
    if pts.sum() < 4:
        return None, f"model init: only {int(pts.sum())} points with a probe Jacobian (need 4)"
    w, h = image_size
    cx, cy = 0.5 * w, 0.5 * h
    Lp, uvp = L.reshape(N, 2, 6)[pts].reshape(-1, 6), uv[pts]

    def score(log_f: float) -> float:
        f = math.exp(log_f)
        return _rotation_field_fit(Lp, uvp, np.array([f, f, cx, cy, 0.0]))[0]

    grid = np.linspace(math.log(focal_range[0] * w), math.log(focal_range[1] * w), 40)
    scores = [score(g) for g in grid]
    i = int(np.argmin(scores))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    # Golden-section refinement of the bracketing grid cell.
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = score(c), score(d)
    for _ in range(30):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = score(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = score(d)
    f = math.exp(0.5 * (a + b))
    intrinsics = np.array([f, f, cx, cy, 0.0])
    res, R_CF, p_FC, rho = _rotation_field_fit(Lp, uvp, intrinsics)
    if not (math.isfinite(res) and np.all(np.isfinite(rho))):
        return None, "model init: no finite solution"
    if np.median(rho) <= 0:
        return None, "model init: the points come out behind the camera"
    # A point whose depth is not resolved gets the median depth (the fit refines it).
    rho = np.where(rho > 0.1 * np.median(rho), rho, np.median(rho))
    X_FC = np.eye(4)
    X_FC[:3, :3], X_FC[:3, 3] = R_CF.T, p_FC
    ray = np.linalg.solve(intrinsic_matrix(intrinsics), np.column_stack([uvp, np.ones(len(uvp))]).T).T
    p_C = ray / rho[:, None]
    X_WC = np.asarray(X_WF, dtype=float) @ X_FC
    p_W = np.full((N, 3), np.nan)
    p_W[pts] = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
    return CameraModel(intrinsics, X_FC, p_W, pts), ""


# --------------------------------------------------------------------------
# Nonlinear least squares over the samples


class _Problem:
    """Residuals of the samples as a function of the parameter vector.

    Parameters: [fx, fy, cx, cy, skew, d_rot (3), p_FC (3), then per modelled
    point u, v, rho]: each point is anchored at the first sample as the pixel
    (u, v) it projects to there and its inverse depth rho (well conditioned
    for small baselines, and a change of K does not move the anchor). R_CF =
    R0_CF exp(d_rot) around the initial rotation.
    """

    def __init__(self, samples: ModelSamples, points: np.ndarray, R0_FC: np.ndarray) -> None:
        self.points = points
        self.P = int(points.sum())
        X = samples.X_WF
        # T_s = X_F_s F_ref: tool motion from the reference sample to sample s.
        self.T = _invert(X) @ X[0]
        self.uv = samples.uv[:, points]
        self.valid = samples.valid[:, points]
        self.mask = np.repeat(self.valid[..., None], 2, axis=2)
        self.R0_FC = R0_FC
        self.X_ref = X[0]

    def unpack(self, x: np.ndarray):
        P = self.P
        k = x[:5]
        R_FC = self.R0_FC @ _so3_exp(x[5:8])
        p_FC = x[8:11]
        u, v, rho = x[11:11 + P], x[11 + P:11 + 2 * P], x[11 + 2 * P:11 + 3 * P]
        return k, R_FC, p_FC, u, v, rho

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, P, 2) pixels and (S, P) depths."""
        k, R_FC, p_FC, u, v, rho = self.unpack(x)
        K = intrinsic_matrix(k)
        ray = np.linalg.solve(K, np.vstack([u, v, np.ones_like(u)]))  # (3, P)
        p_Fref = R_FC @ (ray / rho) + p_FC[:, None]
        # p_C(s) = R_CF (T_s p_Fref - p_FC): one batched product K R_CF T_s per sample.
        KR = K @ R_FC.T
        M = KR @ self.T[:, :3, :3]  # (S, 3, 3)
        o = (self.T[:, :3, 3] - p_FC) @ KR.T  # (S, 3)
        uvw = np.swapaxes(M @ p_Fref, 1, 2) + o[:, None, :]  # (S, P, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            return uvw[..., :2] / uvw[..., 2:3], uvw[..., 2]  # K's last row is [0, 0, 1]: w = depth

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """(S, P, 2) reprojection errors, zero where a point was not seen."""
        uv, _ = self.predict(x)
        return np.where(self.mask, uv - self.uv, 0.0)

    def jacobian(self, x: np.ndarray, shared: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
        """d residuals / d parameters in blocks: (S, P, 2, 11) for the shared
        parameters (None when ``shared`` is False: a step that holds them needs
        only the points' blocks) and (S, P, 2, 3) for each point's own (u, v, rho).

        Analytic (a point's residuals depend only on its own (u, v, rho), so the
        point block is (S, P, 2, 3), not (S, P, 2, 3P)). With the ray
        m = K^-1 [u, v, 1], the point q = m / rho in the reference camera frame,
        B_s = R_FC^T A_s R_FC (A_s, b_s: the rotation and translation of T_s), the
        point in camera s is c = B_s q + R_FC^T (A_s p_FC + b_s - p_FC) and the
        pixel pi(K c). The rotation is R_FC = R0 exp([d]), so a change dd
        turns R_FC by w = J_r(d) dd (SO(3)'s right Jacobian) and moves c by
        ([c]x - B_s [q]x) w. Zero where a point was not seen, like the residuals.
        """
        P = self.P
        k, R, p, u, v, rho = self.unpack(x)
        K = intrinsic_matrix(k)
        Kinv = np.linalg.inv(K)
        m = np.stack([u, v, np.ones_like(u)], axis=1) @ Kinv.T  # (P, 3), m_z = 1
        q = m / rho[:, None]
        A = self.T[:, :3, :3]
        S = A.shape[0]
        B = R.T @ A @ R  # (S, 3, 3)
        o = (A @ p + self.T[:, :3, 3] - p) @ R  # (S, 3): R^T (A p + b - p)
        c = np.matmul(q[None], np.swapaxes(B, 1, 2)) + o[:, None, :]  # (S, P, 3)
        w = c @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = 1.0 / w[..., 2]
            pu, pv = w[..., 0] * iz, w[..., 1] * iz
        # d pixel / d c = D K with D = d pixel / d w = iz [[1, 0, -pu], [0, 1, -pv]]. The
        # products below are batched per sample or per point (as (2P x 3) or (2S x 3)
        # matrices), not per (sample, point) pair: numpy's matmul of (S, P) stacks of
        # 2 x 3 matrices took most of the fit's time.
        E = np.empty(c.shape[:2] + (2, 3))
        E[..., 0, :] = iz[..., None] * (K[0] - pu[..., None] * K[2])
        E[..., 1, :] = iz[..., None] * (K[1] - pv[..., None] * K[2])
        EB = np.matmul(E.reshape(S, 2 * P, 3), B).reshape(S, P, 2, 3)  # d pixel / d q
        EB_points = EB.transpose(1, 0, 2, 3).reshape(P, 2 * S, 3)
        mask = self.mask[..., None]
        dq_point = np.stack([np.broadcast_to(Kinv[:, 0], (P, 3)), np.broadcast_to(Kinv[:, 1], (P, 3)), -q],
                            axis=2) / rho[:, None, None]
        Jp = np.matmul(EB_points, dq_point).reshape(P, S, 2, 3).transpose(1, 0, 2, 3)
        Jp = np.where(mask, Jp, 0.0)  # (S, P, 2, 3)
        if not shared:
            return None, Jp
        Jg = np.zeros((S, P, 2, 11))
        # Intrinsics through the projection w = K c ...
        izc = iz[..., None] * c
        Jg[..., 0, 0] = izc[..., 0]
        Jg[..., 1, 1] = izc[..., 1]
        Jg[..., 0, 2] = izc[..., 2]
        Jg[..., 1, 3] = izc[..., 2]
        Jg[..., 0, 4] = izc[..., 1]
        # ... and through the ray: dq = -K^-1 (dK m) / rho, for (fx, fy, cx, cy, skew).
        col0, col1 = Kinv[:, 0], Kinv[:, 1]
        scale = np.stack([m[:, 0], m[:, 1], np.ones(P), np.ones(P), m[:, 1]], axis=1) / rho[:, None]  # (P, 5)
        dq = -np.where(np.array([True, False, True, False, True])[None, None, :], col0[None, :, None],
                       col1[None, :, None]) * scale[:, None, :]  # (P, 3, 5)
        Jg[..., :5] += np.matmul(EB_points, dq).reshape(P, S, 2, 5).transpose(1, 0, 2, 3)
        # Rotation: e^T [c]x = (e x c)^T for each row e of E (and of EB with q).
        Jr = _so3_right_jacobian(x[5:8])
        rot = _cross_rows(E, c[:, :, None, :]) - _cross_rows(EB, q[None, :, None, :])
        Jg[..., 5:8] = (rot.reshape(-1, 3) @ Jr).reshape(S, P, 2, 3)
        Jg[..., 8:11] = np.matmul(E.reshape(S, 2 * P, 3), R.T @ A - R.T).reshape(S, P, 2, 3)
        return np.where(mask, Jg, 0.0), Jp

    def normal_equations(
        self, Jg: np.ndarray | None, Jp: np.ndarray, r: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(J^T W J, J^T W r) of the weighted problem, assembled from the blocks
        (without ``Jg``, the shared rows and columns are left zero).

        The point blocks are block diagonal, so the products are small: the
        shared block is one (11 x 2SP) (2SP x 11) product, the point blocks are
        batched per point (no large matrix product: OpenBLAS threads on a busy
        machine made those 5-10x slower than the whole fit should take).
        """
        P = self.P
        n = 11 + 3 * P
        Wp = Jp * w[:, :, None, None]
        A = np.zeros((n, n))
        g = np.zeros(n)
        Jp_points = Jp.transpose(1, 0, 2, 3).reshape(P, -1, 3)  # (P, 2S, 3)
        pp = Wp.transpose(1, 3, 0, 2).reshape(P, 3, -1) @ Jp_points  # (P, 3, 3)
        idx = 11 + np.arange(3)[:, None] * P + np.arange(P)[None, :]  # (3, P): column of (component, point)
        if Jg is not None:
            Wg = Jg * w[:, :, None, None]
            A[:11, :11] = Wg.reshape(-1, 11).T @ Jg.reshape(-1, 11)
            gp = (Wg.transpose(1, 3, 0, 2).reshape(P, 11, -1) @ Jp_points).transpose(1, 0, 2)  # (11, P, 3)
            A[:11, idx.T.reshape(-1)] = gp.reshape(11, 3 * P)
            A[idx.T.reshape(-1), :11] = gp.reshape(11, 3 * P).T
            g[:11] = Wg.reshape(-1, 11).T @ r.reshape(-1)
        for c in range(3):
            for d in range(3):
                A[idx[c], idx[d]] = pp[:, c, d]
        g[idx.T.reshape(-1)] = np.einsum("spak,spa->pk", Wp, r).reshape(-1)
        return A, g

    def pack(self, model: CameraModel) -> np.ndarray | None:
        """Parameters of a model (anchored at the first sample); None if a point is behind it."""
        X_WC = self.X_ref @ model.X_FC
        X_CW = _invert(X_WC)
        p_C = model.p_W[self.points] @ X_CW[:3, :3].T + X_CW[:3, 3]
        if not np.all(p_C[:, 2] > 0):
            return None
        uvw = p_C @ model.K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        return np.concatenate([model.intrinsics, np.zeros(3), model.X_FC[:3, 3], uv[:, 0], uv[:, 1], 1.0 / p_C[:, 2]])

    def model(self, x: np.ndarray, num_points: int) -> CameraModel:
        k, R_FC, p_FC, u, v, rho = self.unpack(x)
        X_FC = np.eye(4)
        X_FC[:3, :3], X_FC[:3, 3] = R_FC, p_FC
        ray = np.linalg.solve(intrinsic_matrix(k), np.vstack([u, v, np.ones_like(u)]))
        X_WC = self.X_ref @ X_FC
        p_W = np.full((num_points, 3), np.nan)
        p_W[self.points] = (X_WC[:3, :3] @ (ray / rho) + X_WC[:3, 3:4]).T
        return CameraModel(k, X_FC, p_W, self.points)



def _robust_levenberg_marquardt(problem: _Problem, x0: np.ndarray, scale: float, max_iterations: int,
                                free: np.ndarray | None = None):
    """Levenberg-Marquardt on the soft-L1 robust cost, by iteratively reweighted
    Gauss-Newton steps on the (few) normal equations.

    ``free`` (a mask over the parameters; None: all) limits the steps to those
    parameters, the others keep their value in ``x0``.

    A pixel pair's weight follows its 2-D error: 1 / sqrt(1 + |e|^2 / c^2).
    Marquardt's scaling (damping proportional to the normal matrix's
    diagonal) makes the step invariant to the parameters' units (px, rad, m,
    1/m). Written out instead of scipy's least_squares, whose exact
    trust-region solver takes a full SVD of the tall Jacobian at every step
    (~100x slower here), and to use the problem's block structure.

    Returns:
        (x, residual evaluations, final normal matrix J^T W J, error text or ""); with the
        shared parameters held (``free`` covers points only) its shared rows and columns
        are zero, as only the points' blocks are built.
    """

    def cost_and_weights(r: np.ndarray) -> tuple[float, np.ndarray]:
        t = np.sum(r**2, axis=2) / scale**2
        return float(scale**2 * np.sum(2.0 * (np.sqrt(1.0 + t) - 1.0))), 1.0 / np.sqrt(1.0 + t)

    x = np.array(x0, dtype=float)
    r = problem.residuals(x)
    nfev = 1
    cost, w = cost_and_weights(r)
    if not math.isfinite(cost):
        return x, nfev, None, "the initial residuals are not finite"
    lam = 1e-3
    free = np.ones(x.size, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    shared = bool(free[:11].any())  # with the shared parameters held, only the points' blocks are needed
    A, g = problem.normal_equations(*problem.jacobian(x, shared), r, w)
    for _ in range(max_iterations):
        Af, gf = A[np.ix_(free, free)], g[free]
        d = np.maximum(np.diag(Af), 1e-300)
        improved = False
        predicted = math.inf  # what the Gauss-Newton model expects of this iteration's first step
        while lam < 1e8:
            try:
                step = np.zeros(x.size)
                step[free] = -np.linalg.solve(Af + lam * np.diag(d), gf)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            if not math.isfinite(predicted):
                sf = step[free]
                predicted = -(2.0 * float(gf @ sf) + float(sf @ Af @ sf))
            x_new = x + step
            r_new = problem.residuals(x_new)
            nfev += 1
            cost_new, w_new = cost_and_weights(r_new)
            if math.isfinite(cost_new) and cost_new < cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        # Converged: the cost fell by less than 1e-8 of itself and the least damped step of the
        # iteration was not expected to gain more than 1e-6 of it either (a step shortened by a
        # raised lambda may gain little far from the minimum), or the step is negligible.
        small = (cost - cost_new < 1e-8 * cost and predicted < 1e-6 * cost) or np.all(
            np.abs(step) <= 1e-10 * (np.abs(x) + 1e-10))
        x, r, cost, w = x_new, r_new, cost_new, w_new
        lam = max(lam / 10.0, 1e-9)
        A, g = problem.normal_equations(*problem.jacobian(x, shared), r, w)
        if small:
            break
    return x, nfev, A, ""


def _condition_number(A: np.ndarray | None) -> float:
    """Condition number of the fit's Jacobian with unit-norm columns (units
    removed), from its normal matrix A = J^T W J."""
    if A is None:
        return math.inf
    d = np.sqrt(np.diag(A))
    if not np.all(d > 0):
        return math.inf
    ev = np.linalg.eigvalsh(A / np.outer(d, d))
    return float(math.sqrt(ev[-1] / ev[0])) if ev[0] > 0 else math.inf


def fit_camera_model(
    samples: ModelSamples,
    initial: CameraModel,
    *,
    loss_scale_px: float = 0.5,
    max_rms_px: float = 2.0,
    max_iterations: int = 50,
    min_observations: int = 3,
    rigid: np.ndarray | None = None,
) -> CameraModelFit:
    """Refines a camera model by robust nonlinear least squares on the reprojections.

    Minimises sum_obs c^2 rho(|pi(K, X_WC(s), p_W,i) - uv_s,i|^2 / c^2) over
    the valid observations, X_WC(s) = X_WF(s) X_FC, over the intrinsics, X_FC
    and the points, with the soft-L1 loss rho(t) = 2 (sqrt(1 + t) - 1) and
    c = ``loss_scale_px``: quadratic for small errors, linear for outliers such
    as a mis-detected mark (:func:`_robust_levenberg_marquardt`). Points seen fewer than
    ``min_observations`` times, or not covered by ``initial``, are left out.

    The samples' first pose anchors the point parameters, so it should be one
    where the points are seen (the probe's start).

    Only the ``rigid`` points (fixed points of the scene, e.g. a plate's mark
    centres) determine the intrinsics and X_FC. The others (e.g. the image
    midpoint of an edge: the projected midpoint of a segment is not the
    projection of its 3-D midpoint, so it slides along the edge as the view
    changes, by a fraction of a pixel) are then fitted with the shared
    parameters and the rigid points held (each depends on its own three
    parameters only): a model that let them pull the shared parameters was off
    by 6 mm in X_FC and 0.6 % in the focal length with exact features (its
    residual only 0.04 px), which bowed IBUVS-R's tool path. Their fitted
    positions give the Jacobian rows of those points; one that the fitted
    camera puts behind it is left out of the model.

    Args:
        samples: tool poses and pixels; the only data the fit reads.
        initial: starting point (e.g. :func:`initial_camera_model` or the last fit).
        loss_scale_px: c of the robust loss, px.
        max_rms_px: a fit with a larger reprojection RMS is not ok.
        max_iterations: Levenberg-Marquardt iterations at most (a warm start
            needs few).
        min_observations: fewest samples a point must be seen in.
        rigid: (N,) the points that are fixed in the scene; None: all of them.

    Returns:
        The fit; ``ok`` False (with a reason) when it failed or is poor.
    """
    N = samples.num_points
    if rigid is None:
        rigid = np.ones(N, dtype=bool)
    else:
        rigid = np.asarray(rigid)
        if rigid.dtype != bool or rigid.shape != (N,):
            raise ValueError(f"rigid: must be a boolean mask with one entry per point ({N}), "
                             f"got {rigid.dtype} of shape {rigid.shape}")

    def failed(reason: str, model=None, rms=math.nan, mx=math.nan, obs=0, cond=math.nan, nfev=0) -> CameraModelFit:
        return CameraModelFit(model, False, reason, rms, mx, samples.num_samples, obs, cond, nfev)

    if initial.num_points != N:
        raise ValueError(f"the initial model has {initial.num_points} points, the samples {N}")
    points = initial.point_ok & (samples.valid.sum(axis=0) >= min_observations) & np.all(np.isfinite(initial.p_W), axis=1)
    if points.sum() < 4:
        return failed(f"only {int(points.sum())} points seen often enough (need 4)")
    if (points & rigid).sum() < 4:
        return failed(f"only {int((points & rigid).sum())} fixed points seen often enough (need 4)")
    shared = _Problem(samples, points & rigid, initial.X_FC[:3, :3])
    x0 = shared.pack(initial)
    if x0 is None or not np.all(np.isfinite(x0)):
        return failed("the initial model puts a point behind the camera")
    obs = int(shared.mask.sum()) // 2
    if 2 * obs < x0.size:
        return failed(f"{obs} observations cannot fit {x0.size} parameters")
    x, nfev, normal, solver_error = _robust_levenberg_marquardt(shared, x0, loss_scale_px, max_iterations)
    if solver_error:
        return failed(f"the solver failed: {solver_error}", obs=obs, nfev=nfev)
    problem = shared
    if (points & ~rigid).any() and np.all(np.isfinite(x)):
        # The other points, with the shared parameters and the fixed points held (each sliding
        # point then depends on its own three parameters only).
        fitted = shared.model(x, N)
        p_W = np.where(rigid[:, None], fitted.p_W, initial.p_W)
        X_CW = _invert(samples.X_WF[0] @ fitted.X_FC)
        points = points & (rigid | (p_W @ X_CW[2, :3] + X_CW[2, 3] > 0))  # in front of the fitted camera
        start = CameraModel(fitted.intrinsics, fitted.X_FC, p_W, points)
        problem = _Problem(samples, points, start.X_FC[:3, :3])
        x1 = problem.pack(start)
        if x1 is None or not np.all(np.isfinite(x1)):
            return failed("the fitted camera puts a fixed point behind it", obs=obs, nfev=nfev)
        P = problem.P
        own = np.zeros(x1.size, dtype=bool)
        loose = ~rigid[points]
        for c in range(3):
            own[11 + c * P:11 + (c + 1) * P] = loose
        x, more, _, solver_error = _robust_levenberg_marquardt(problem, x1, loss_scale_px, max_iterations, free=own)
        nfev += more
        if solver_error:
            return failed(f"the solver failed: {solver_error}", obs=obs, nfev=nfev)
        obs = int(problem.mask.sum()) // 2
    r = problem.residuals(x)
    _, z = problem.predict(x)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r))):
        return failed("the fit left the floats", obs=obs, nfev=nfev)
    err = np.linalg.norm(r, axis=2)[problem.valid]
    rms, mx = float(np.sqrt(np.mean(err**2))), float(err.max())
    cond = _condition_number(normal)
    model = problem.model(x, N)
    if not np.all(z[problem.valid] > 0):
        return failed("the fit puts a seen point behind the camera", model, rms, mx, obs, cond, nfev)
    if not (model.intrinsics[0] > 0 and model.intrinsics[1] > 0):
        return failed("the fit gives a non-positive focal length", model, rms, mx, obs, cond, nfev)
    if not rms <= max_rms_px:
        return failed(f"reprojection RMS {rms:.3g} px > {max_rms_px:g} px", model, rms, mx, obs, cond, nfev)
    return CameraModelFit(model, True, "", rms, mx, samples.num_samples, obs, cond, int(nfev))


# --------------------------------------------------------------------------
# Using the model: the pose of an image, the hand-eye term


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, p
    return X


def _planar_pose_guess(model: CameraModel, uv: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """X_WC from the homography between the points' best-fit plane and the
    normalised image (Zhang's decomposition); None when degenerate."""
    P = model.p_W[points]
    o = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - o)
    e1, e2, n = Vt[0], Vt[1], np.cross(Vt[0], Vt[1])
    ab = np.column_stack([(P - o) @ e1, (P - o) @ e2])
    ray = np.linalg.solve(model.K, np.column_stack([uv[points], np.ones(int(points.sum()))]).T).T
    try:
        G = estimate_homography(ab, ray[:, :2] / ray[:, 2:3])  # plane (a, b) -> normalised image
    except ValueError:
        return None
    scale = 2.0 / (np.linalg.norm(G[:, 0]) + np.linalg.norm(G[:, 1]))
    G = G * scale * (1.0 if G[2, 2] > 0 else -1.0)  # the plane's origin in front of the camera
    r1, r2 = G[:, 0], G[:, 1]
    U, _, Vt2 = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    R_C_plane = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt2)]) @ Vt2
    R_CW = R_C_plane @ np.vstack([e1, e2, n])
    t_CW = G[:, 2] - R_CW @ o
    if not np.all(np.isfinite(R_CW)) or not np.all(np.isfinite(t_CW)):
        return None
    return _invert(_pose(R_CW, t_CW))


def solve_tool_pose(
    model: CameraModel, uv: np.ndarray, valid: np.ndarray | None = None, loss_scale_px: float = 0.5
) -> tuple[np.ndarray | None, float, str]:
    """The tool pose X_WF at which the model sees its points at ``uv``.

    E.g. the pose of the taught image, which the servo side never knows
    otherwise: it follows from the estimated K, X_FC and points. Started
    from the homography of the points' best-fit plane (no initial pose is
    needed, large rotations included), then refined by robust least squares
    on the reprojection error over all the points.

    Args:
        model: a fitted camera model.
        uv: (N, 2) pixels of the model's points.
        valid: (N,) pixels to use (default: the finite ones).
        loss_scale_px: soft-L1 scale.

    Returns:
        (X_WF (4, 4) or None, reprojection RMS px, reason when None).
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if uv.shape[0] != model.num_points:
        raise ValueError(f"uv has {uv.shape[0]} points, the model {model.num_points}")
    ok = model.point_ok & np.all(np.isfinite(uv), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if ok.sum() < 4:
        return None, math.nan, f"only {int(ok.sum())} modelled points seen (need 4)"
    X_WC0 = _planar_pose_guess(model, uv, ok)
    if X_WC0 is None:
        return None, math.nan, "the points' plane gives no pose"
    X_CF = _invert(model.X_FC)
    X_WF0 = X_WC0 @ X_CF

    def pose(x: np.ndarray) -> np.ndarray:
        return _pose(X_WF0[:3, :3] @ _so3_exp(x[:3]), X_WF0[:3, 3] + x[3:])

    def residuals(x: np.ndarray) -> np.ndarray:
        p, _ = model.project(pose(x))
        return (p[ok] - uv[ok]).ravel()

    with np.errstate(all="ignore"):
        sol = least_squares(residuals, np.zeros(6), loss="soft_l1", f_scale=loss_scale_px)
    X_WF = pose(sol.x)
    _, z = model.project(X_WF)
    r = residuals(sol.x).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    if not (np.all(np.isfinite(X_WF)) and np.all(z[ok] > 0) and math.isfinite(rms)):
        return None, rms, "the pose puts a point behind the camera"
    return X_WF, rms, ""


def solve_marks_pose(
    model: CameraModel, features: ImageFeatures, max_rms_px: float, what: str = "pose"
) -> tuple[np.ndarray | None, float, str]:
    """The tool pose at which the model sees a view's marks (``solve_tool_pose``), or
    (None, rms, why not, naming ``what``, e.g. "taught pose"): no pose, or one
    reprojecting the marks above ``max_rms_px``.

    Only the marks are used: the rig edges' image midpoints slide along their edges
    as the view changes, so the model holds only effective positions for them.
    ``features`` are the view's ImageFeatures (marks first, as the model's points).
    """
    sf = servo_features(features)
    marks = np.arange(sf.num_points) < features.num_points
    X_WF, rms, why = solve_tool_pose(model, sf.points, sf.point_valid & marks)
    if X_WF is None:
        return None, rms, f"{what}: {why}"
    if not rms <= max_rms_px:
        return None, rms, f"{what} reprojects at {rms:.2f} px RMS (> {max_rms_px:g})"
    return X_WF, rms, ""


def hand_eye_term(model: CameraModel, X_WF: np.ndarray) -> np.ndarray:
    """x_i = K R_CF p_FCo / z_i of every modelled point at tool pose X_WF (eq. 18: the hand-eye offset seen in pixels over
    the point's depth).

    With X_WF the taught pose (:func:`solve_tool_pose` of the taught image)
    this is the IBUVS-R hand-eye term of eq. 20, from the model instead of the
    calibration homographies.

    Returns:
        (N, 3); NaN rows for points not modelled or not in front.
    """
    _, z = model.project(X_WF)
    v = model.K @ model.X_FC[:3, :3].T @ model.X_FC[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = v[None, :] / z[:, None]
    x[~(model.point_ok & (z > 0))] = np.nan
    return x
