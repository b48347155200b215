"""Ground-truth views of the target: projections and visibility checks.

Simulator side only: these functions read K, the camera pose and the target
geometry, so the servo systems must never call them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.scenario import Scenario
from uvs.models.target_model import TargetModel, load_target_model
from uvs.systems.features import ImageFeatures


def project(K: np.ndarray, X_WC: RigidTransform, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points.

    Returns:
        (uv, depth): (..., 2) pixels and (...) depths along the optical axis.
    """
    p_W = np.asarray(p_W, dtype=float)
    p_C = X_WC.inverse().multiply(p_W.reshape(-1, 3).T).T
    uvw = p_C @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv.reshape(p_W.shape[:-1] + (2,)), p_C[:, 2].reshape(p_W.shape[:-1])


def ground_truth_features(
    K: np.ndarray, X_WC: RigidTransform, X_WT: RigidTransform, target: TargetModel, image_size: tuple[int, int]
) -> ImageFeatures:
    """The exact projections of the mark centres and edge axes (all marked valid)."""
    plane_W = X_WT.multiply(target.plane_points_T().T).T
    edges_T = target.edge_endpoints_T()
    edges_W = X_WT.multiply(edges_T.reshape(-1, 3).T).T.reshape(edges_T.shape)
    points, _ = project(K, X_WC, plane_W)
    segments, _ = project(K, X_WC, edges_W)
    return ImageFeatures(
        points=points,
        point_valid=np.ones(len(points), dtype=bool),
        segments=segments,
        segment_valid=np.ones(len(segments), dtype=bool),
        segment_direction=target.segment_directions(),
        image_size=image_size,
    )


def rim_points(centre: np.ndarray, normal: np.ndarray, radius: float, count: int = 12) -> np.ndarray:
    a = np.cross(normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    t = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return centre + radius * (np.outer(np.cos(t), a) + np.outer(np.sin(t), b))


@dataclass(frozen=True)
class ViewReport:
    """Where every mark lands in one view."""

    name: str
    out_of_view: tuple[str, ...]  # marks not wholly inside the image (with margin)
    margin_px: float  # smallest distance of any mark's outline to the image border
    bbox_px: tuple[float, float, float, float]  # (u_min, v_min, u_max, v_max) of all marks


def view_report(
    name: str,
    K: np.ndarray,
    image_size: tuple[int, int],
    X_WC: RigidTransform,
    X_WT: RigidTransform,
    target: TargetModel,
    margin_px: float = 0.0,
    near_m: float = 0.02,
) -> ViewReport:
    """Checks that each mark's whole outline projects inside the image, in front of the camera."""
    width, height = image_size
    outlines: dict[str, np.ndarray] = {}
    normal_T = np.array([0.0, 0.0, 1.0])
    for mark in target.plane_marks:
        outlines[mark.name] = rim_points(mark.p_TM, normal_T, mark.radius_m)
    for edge in target.edge_marks:
        d = edge.direction_T
        outlines[edge.name] = np.vstack(
            [rim_points(edge.p_TA, d, edge.radius_m), rim_points(edge.p_TB, d, edge.radius_m)]
        )
    out: list[str] = []
    margin = np.inf
    all_uv = []
    for mark_name, pts_T in outlines.items():
        uv, depth = project(K, X_WC, X_WT.multiply(pts_T.T).T)
        if np.any(depth <= near_m):
            out.append(mark_name)
            margin = -np.inf
            continue
        all_uv.append(uv)
        m = float(np.min(np.concatenate([uv[:, 0], width - uv[:, 0], uv[:, 1], height - uv[:, 1]])))
        margin = min(margin, m)
        if m < margin_px:
            out.append(mark_name)
    uv = np.vstack(all_uv) if all_uv else np.full((1, 2), np.nan)
    bbox = (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))
    return ViewReport(name, tuple(out), margin, bbox)


def check_views(scenario: Scenario, target: TargetModel | None = None) -> tuple[ViewReport, ViewReport]:
    """Refuses a scenario whose desired or start view does not contain every mark.

    Returns:
        The (desired, start) view reports when both views contain every mark.

    Raises:
        ConfigError: naming the marks out of view and the view they are missing from.
    """
    target = target or load_target_model(scenario.target.model)
    K = scenario.camera.intrinsics()
    size = (scenario.camera.width, scenario.camera.height)
    reports = (
        view_report("desired", K, size, scenario.X_WC_desired(), scenario.X_WT(), target,
                    scenario.visibility_margin_px, scenario.camera.clip_near_m),
        view_report("start", K, size, scenario.X_WC_start(), scenario.X_WT(), target,
                    scenario.visibility_margin_px, scenario.camera.clip_near_m),
    )
    problems = [
        f"{r.name} view misses {', '.join(r.out_of_view)} (margin {r.margin_px:.1f} px, "
        f"needs {scenario.visibility_margin_px:g})"
        for r in reports
        if r.out_of_view
    ]
    if problems:
        raise ConfigError(f"scenario {scenario.name!r}: features out of view: " + "; ".join(problems))
    return reports
