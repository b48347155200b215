"""Images for people: detected features drawn and labelled on camera frames."""

from __future__ import annotations

import cv2
import numpy as np

from uvs.systems.features import ImageFeatures

_POINT_COLOUR = (255, 255, 255)
_EDGE_COLOUR = (255, 255, 0)
_MISSING_COLOUR = (255, 80, 80)


def annotate_features(rgb: np.ndarray, features: ImageFeatures, scale: int = 2, title: str = "") -> np.ndarray:
    """An RGB image (upscaled by ``scale``) with points ``P<i>`` and edges ``E<k>.<j>`` marked.

    Missing features are listed in the bottom-left corner, never silently left out.
    """
    image = cv2.resize(np.ascontiguousarray(rgb[..., :3]), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    def px(p: np.ndarray) -> tuple[int, int]:
        return int(round(p[0] * scale)), int(round(p[1] * scale))

    missing = []
    for i, (p, ok) in enumerate(zip(features.points, features.point_valid)):
        if not ok:
            missing.append(f"P{i}")
            continue
        cv2.drawMarker(image, px(p), _POINT_COLOUR, cv2.MARKER_CROSS, 6 * scale, 1, cv2.LINE_AA)
        cv2.putText(image, f"P{i}", px(p + np.array([5.0, -5.0])), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale,
                    _POINT_COLOUR, 1, cv2.LINE_AA)
    seen: dict[int, int] = {}
    for j, (seg, ok, k) in enumerate(zip(features.segments, features.segment_valid, features.segment_direction)):
        n = seen.get(int(k), 0)
        seen[int(k)] = n + 1
        if not ok:
            missing.append(f"E{k}.{n}")
            continue
        cv2.line(image, px(seg[0]), px(seg[1]), _EDGE_COLOUR, 1, cv2.LINE_AA)
        mid = seg.mean(axis=0)
        cv2.putText(image, f"E{k}.{n}", px(mid + np.array([4.0, 8.0])), cv2.FONT_HERSHEY_SIMPLEX, 0.3 * scale,
                    _EDGE_COLOUR, 1, cv2.LINE_AA)
    h = image.shape[0]
    if title:
        cv2.putText(image, title, (8, 18 * scale // 2 + 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale, (255, 255, 255),
                    1, cv2.LINE_AA)
    summary = (
        f"{int(features.point_valid.sum())}/{features.num_points} points, "
        f"{int(features.segment_valid.sum())}/{features.num_segments} edges"
        + (f"; missing: {' '.join(missing)}" if missing else "")
    )
    cv2.putText(image, summary, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale,
                _MISSING_COLOUR if missing else (255, 255, 255), 1, cv2.LINE_AA)
    return image


def write_png(path, rgb: np.ndarray) -> None:
    """Writes an RGB image as PNG (raises OSError naming the path on failure)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
