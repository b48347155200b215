"""Calibrated baselines for the studies: PBVS and 2½-D visual servoing of a free camera.

Simulator side only: both read K, the true camera poses and the target geometry,
everything our uncalibrated servo does not know. They are the prior art our
planned methods are measured against, each at its best: the camera moves exactly
as its control law says (a free-flying camera, perfect pose, no arm, no noise), so
what they show is what the law itself does with the view.

- ``pbvs``: position-based visual servoing, the camera's straight line and
  geodesic rotation, both at the same pace (the path our IBUVS-C plans in the
  image). Its path and rotation are optimal by construction; what it risks is the
  view: a mark may leave the image on the way.
- ``2.5d``: 2½-D visual servoing (Malis, Chaumette & Boudet 1999) in ViSP's
  variant with a straight translation: the features are the camera's position in
  the taught camera frame ``t``, the normalised image point (x, y) of one mark (the
  one nearest the marks' centroid in the taught image) and the rotation about the
  optical axis θu_z, each decreasing exponentially (e = s - s*, ė = -λ e, the
  exact interaction matrix inverted at every step). The point stays on its straight
  image line, so the view is usually kept; the price is a rotation that is not
  the geodesic.

A baseline run fails when a plate mark, from which it would estimate its pose,
leaves the image (with the scenario's ``visibility_margin_px``) or, for 2½-D, when the law has not converged by its
time limit. The result carries the same metrics as a servo run's report (the
camera frame's path and rotation against the optimum, the final pose error, the
smallest margin of any mark on the way).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.common.eigen_geometry import AngleAxis

from uvs.diagrams.metrics import MIN_GEODESIC_DEG, MIN_STRAIGHT_LINE_M, path_length_m, pose_errors, rotation_traveled_deg
from uvs.diagrams.scenario import Scenario
from uvs.diagrams.views import project, rim_points
from uvs.models.target_model import TargetModel, load_target_model

__all__ = ["BASELINE_METHODS", "pbvs_trajectory", "two_half_d_trajectory", "run_baseline"]

BASELINE_METHODS = ("pbvs", "2.5d")


def _log_rotation(R: np.ndarray) -> np.ndarray:
    """θu of a rotation matrix (robust near 0; near pi the axis of the symmetric part)."""
    aa = AngleAxis(RotationMatrix(R).ToQuaternion())
    return aa.angle() * aa.axis()


def _exp_rotation(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    if theta < 1e-15:
        return np.eye(3)
    return AngleAxis(theta, w / theta).rotation()


def pbvs_trajectory(X_WC0: RigidTransform, X_WC1: RigidTransform, num_steps: int = 200) -> list[RigidTransform]:
    """The camera poses of PBVS from C0 to C1: straight line and geodesic, s from 0 to 1."""
    R0 = X_WC0.rotation().matrix()
    w = _log_rotation(R0.T @ X_WC1.rotation().matrix())
    p0, p1 = X_WC0.translation(), X_WC1.translation()
    return [
        RigidTransform(RotationMatrix(R0 @ _exp_rotation(s * w)), (1.0 - s) * p0 + s * p1)
        for s in np.linspace(0.0, 1.0, int(num_steps) + 1)
    ]


def _two_half_d_features(R: np.ndarray, p: np.ndarray, R1: np.ndarray, p1: np.ndarray,
                         point_W: np.ndarray) -> np.ndarray:
    """s = [t (3): C's origin in C1; x, y: the point's normalised image; θu_z of R_CC1]."""
    t = R1.T @ (p - p1)
    p_C = R.T @ (point_W - p)
    theta_u = _log_rotation(R.T @ R1)
    return np.array([t[0], t[1], t[2], p_C[0] / p_C[2], p_C[1] / p_C[2], theta_u[2]])


def _move(R: np.ndarray, p: np.ndarray, twist_C: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera (R_WC, p_WC) after moving with body twist [v; w] (in C) for dt."""
    return R @ _exp_rotation(np.asarray(twist_C[3:]) * dt), p + R @ (np.asarray(twist_C[:3]) * dt)


def two_half_d_trajectory(
    X_WC0: RigidTransform,
    X_WC1: RigidTransform,
    point_W: np.ndarray,
    gain: float = 1.0,
    dt: float = 0.02,
    time_limit_s: float = 60.0,
    tolerance: float = 1e-5,
) -> tuple[list[RigidTransform], bool]:
    """The camera poses of 2½-D VS (t, x, y, θu_z) from C0 until its error is below tolerance.

    The interaction matrix ∂s/∂twist is taken by central differences at every step
    (exact to ~1e-8) and inverted; the error then decays as exp(-gain t), each
    feature on its own straight line.

    Returns:
        (poses, converged): converged False when the time limit came first or the
        interaction matrix became singular (the point at the optical centre's depth).
    """
    point_W = np.asarray(point_W, dtype=float)
    R1, p1 = X_WC1.rotation().matrix(), X_WC1.translation()
    s_star = _two_half_d_features(R1, p1, R1, p1, point_W)
    R, p = X_WC0.rotation().matrix(), X_WC0.translation()
    poses = [X_WC0]
    h = 1e-6
    converged = False
    for _ in range(int(math.ceil(time_limit_s / dt))):
        e = _two_half_d_features(R, p, R1, p1, point_W) - s_star
        if np.max(np.abs(e)) < tolerance:
            converged = True
            break
        L = np.column_stack([
            (_two_half_d_features(*_move(R, p, d, 1.0), R1, p1, point_W)
             - _two_half_d_features(*_move(R, p, -d, 1.0), R1, p1, point_W)) / (2 * h)
            for d in np.eye(6) * h
        ])
        if not np.all(np.isfinite(L)) or np.linalg.cond(L) > 1e10:
            break
        R, p = _move(R, p, -gain * np.linalg.solve(L, e), dt)
        poses.append(RigidTransform(RotationMatrix(R), p))
    return poses, converged


class _Outlines:
    """The plate marks' outlines (their rims), to test views fast.

    A calibrated baseline estimates the camera's pose from the plate's marks (PnP
    with K), so it is lost when one of those leaves the image; the rig edges, which
    only our H_inf needs at plan time, are not its concern.
    """

    def __init__(self, target: TargetModel, X_WT: RigidTransform) -> None:
        normal_T = np.array([0.0, 0.0, 1.0])
        names, chunks = [], []
        for mark in target.plane_marks:
            names.append(mark.name)
            chunks.append(rim_points(mark.p_TM, normal_T, mark.radius_m))
        self.names = names
        self.starts = np.cumsum([0] + [len(c) for c in chunks[:-1]])
        self.points_W = X_WT.multiply(np.vstack(chunks).T).T

    def margins(self, K: np.ndarray, size: tuple[int, int], X_WC: RigidTransform, near_m: float) -> np.ndarray:
        """Per mark: the smallest distance of its outline to the border (-inf: behind the near plane)."""
        R, p = X_WC.rotation().matrix(), X_WC.translation()
        p_C = (self.points_W - p) @ R
        uvw = p_C @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        w, h = size
        d = np.min(np.column_stack([uv[:, 0], w - uv[:, 0], uv[:, 1], h - uv[:, 1]]), axis=1)
        d = np.where(p_C[:, 2] > near_m, d, -np.inf)
        return np.minimum.reduceat(d, self.starts)


def _reference_point(K: np.ndarray, X_WC1: RigidTransform, plane_W: np.ndarray) -> np.ndarray:
    """The mark nearest the marks' centroid in the taught image (2½-D's one point)."""
    uv, _ = project(K, X_WC1, plane_W)
    return plane_W[int(np.argmin(np.linalg.norm(uv - uv.mean(axis=0), axis=1)))]


def run_baseline(scenario: Scenario, method: str, target: TargetModel | None = None) -> dict:
    """One calibrated baseline on a scenario: a report with the servo reports' metric keys.

    Keys: ``method``, ``converged``, ``failure`` (None, "left the view: ...", or
    "2.5d did not converge ..."), ``camera_path_ratio``, ``camera_rotation_ratio``
    (None where the optimum is too short for a ratio), ``camera_path_length_m``,
    ``camera_straight_line_m``, ``final_translation_error_m``,
    ``final_rotation_error_deg``, ``min_margin_px`` (the smallest distance of any
    plate mark's outline to the border on the way), ``sim_time_s``.
    """
    if method not in BASELINE_METHODS:
        raise ValueError(f"method: must be one of {', '.join(BASELINE_METHODS)}, got {method!r}")
    target = target or load_target_model(scenario.target.model)
    K = scenario.camera.intrinsics()
    size = (scenario.camera.width, scenario.camera.height)
    X_WT = scenario.X_WT()
    X0, X1 = scenario.X_WC_start(), scenario.X_WC_desired()
    converged, failure, dt = True, None, 1.0 / 200.0
    if method == "pbvs":
        poses = pbvs_trajectory(X0, X1)
    else:
        plane_W = X_WT.multiply(target.plane_points_T().T).T
        dt = 0.02
        poses, converged = two_half_d_trajectory(X0, X1, _reference_point(K, X1, plane_W), dt=dt)
        if not converged:
            failure = "2.5d did not converge within its time limit (or its interaction matrix became singular)"
    outlines = _Outlines(target, X_WT)
    margins = np.array([outlines.margins(K, size, X, scenario.camera.clip_near_m) for X in poses])
    worst = int(np.argmin(margins.min(axis=1)))
    out = [n for n, m in zip(outlines.names, margins[worst]) if m < scenario.visibility_margin_px]
    if out and failure is None:
        converged = False
        failure = (f"left the view: {len(out)} plate mark{'s' if len(out) > 1 else ''} ({', '.join(out)}; margin "
                   f"{margins[worst].min():.1f} px at {100.0 * worst / max(len(poses) - 1, 1):.0f} % of the way)")
    line = float(np.linalg.norm(X1.translation() - X0.translation()))
    geodesic = pose_errors(X0, X1)[1]
    length, turned = path_length_m(poses), rotation_traveled_deg(poses)
    final_m, final_deg = pose_errors(poses[-1], X1)
    return dict(
        method=method, converged=converged, failure=failure,
        camera_path_ratio=length / line if line >= MIN_STRAIGHT_LINE_M else None,
        camera_rotation_ratio=turned / geodesic if geodesic >= MIN_GEODESIC_DEG else None,
        camera_path_length_m=length, camera_straight_line_m=line,
        final_translation_error_m=final_m, final_rotation_error_deg=final_deg,
        min_margin_px=float(margins[worst].min()), sim_time_s=(len(poses) - 1) * dt,
    )
