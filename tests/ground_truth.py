"""Independent ground truth for the target's image features (test code only).

The pinhole projection of the target's mark centres and edge axis end points,
written here from the camera model itself so that no code under test
(``uvs.diagrams.views``, ``uvs.diagrams.ideal_feature_camera``,
``uvs.systems.camera_model``) takes part in the truth it is checked against.
Only the model file reader (``uvs.models.target_model``) supplies the 3-D
points, and ``ImageFeatures`` is the container the servo side expects.

In the camera frame C, a point p_C = (x, y, z) lands at

    u = fx x / z + skew y / z + cx,    v = fy y / z + cy

(skew = K[0, 1], zero for the scenario cameras).
"""

from __future__ import annotations

import numpy as np

from uvs.systems.features import ImageFeatures


def _rotation_translation(X_AB) -> tuple[np.ndarray, np.ndarray]:
    """R_AB and p_AB of a pydrake RigidTransform (or a 4x4 matrix)."""
    M = np.asarray(X_AB.GetAsMatrix4() if hasattr(X_AB, "GetAsMatrix4") else X_AB, dtype=float)
    return M[:3, :3], M[:3, 3]


def to_frame(X_AB, p_B: np.ndarray) -> np.ndarray:
    """(..., 3) points measured in B -> measured in A: R_AB p_B + p_AB."""
    R, p = _rotation_translation(X_AB)
    return np.asarray(p_B, dtype=float) @ R.T + p


def project(K: np.ndarray, X_WC, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole pixels (..., 2) and depths (...) of world points seen from camera C."""
    R_WC, p_WC = _rotation_translation(X_WC)
    p_W = np.asarray(p_W, dtype=float)
    p_C = (p_W - p_WC) @ R_WC  # R_CW (p_W - p_WC), row-wise
    x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
    fx, skew, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * x / z + skew * y / z + cx
        v = fy * y / z + cy
    return np.stack([u, v], axis=-1), z


def target_points_W(target, X_WT) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) plane-mark centres and (M, 2, 3) edge axis end points in W, in the
    ImageFeatures identity order (plane marks by index, edges as the model lists them)."""
    plane_T = np.array([m.p_TM for m in sorted(target.plane_marks, key=lambda m: m.index)], dtype=float)
    edges_T = np.array([[e.p_TA, e.p_TB] for e in target.edge_marks], dtype=float).reshape(-1, 2, 3)
    return to_frame(X_WT, plane_T), to_frame(X_WT, edges_T)


def target_features(K: np.ndarray, X_WC, X_WT, target, image_size: tuple[int, int]) -> ImageFeatures:
    """Exact projections of every mark centre and edge axis, all marked valid (like
    ``uvs.diagrams.views.ground_truth_features``: no visibility test; callers that
    need one apply it)."""
    plane_W, edges_W = target_points_W(target, X_WT)
    points, _ = project(K, X_WC, plane_W)
    segments, _ = project(K, X_WC, edges_W)
    return ImageFeatures(
        points=points,
        point_valid=np.ones(len(points), dtype=bool),
        segments=segments,
        segment_valid=np.ones(len(segments), dtype=bool),
        segment_direction=np.array([e.direction_index for e in target.edge_marks], dtype=int),
        image_size=image_size,
    )
