"""The feature set passed between the detector, the estimators and the servo."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uvs.systems.immutable import Immutable


@dataclass(frozen=True)
class MarkAppearance:
    """What a detector may know about a mark: its identity, kind and colour (never its geometry).

    Attributes:
        kind: "point" (a plane mark) or "edge" (a bar of the edge rig).
        index: point index, or segment index in the ImageFeatures order.
        direction_index: edges only (the 3-D direction the bar follows); -1 for points.
        rgba: the mark's colour, 0..1.
    """

    kind: str
    index: int
    direction_index: int
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class ImageFeatures(Immutable):
    """Features detected in one image, in a fixed identity order.

    Identity is the index: row i of ``points`` is always plane mark i, and
    segment j always belongs to 3-D direction ``segment_direction[j]``, so two
    ImageFeatures of the same target correspond row by row. A feature that was
    not found is kept in place with ``valid`` False (its coordinates are NaN),
    never dropped.

    For segments the identity is the direction only: the parallel edges of one
    direction look alike (one colour), so which of them fills which of the
    direction's rows, and the order of a segment's two end points, may differ
    from image to image. Use segments per direction (vanishing points), not row
    by row.

    Attributes:
        points: (N, 2) pixel centres [u, v] of the coplanar marks (for H).
        point_valid: (N,) True where the mark was found.
        segments: (M, 2, 2) pixel end points of the rig edges (for H_inf).
        segment_valid: (M,) True where the edge was found.
        segment_direction: (M,) index of the 3-D direction each edge follows;
            edges sharing an index are parallel in 3-D.
        image_size: (width, height) of the image the features come from.
    """

    points: np.ndarray
    point_valid: np.ndarray
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    segment_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    segment_direction: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    image_size: tuple[int, int] = (640, 480)

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=float).reshape(-1, 2)
        point_valid = np.asarray(self.point_valid, dtype=bool).reshape(-1)
        segments = np.asarray(self.segments, dtype=float).reshape(-1, 2, 2)
        segment_valid = np.asarray(self.segment_valid, dtype=bool).reshape(-1)
        segment_direction = np.asarray(self.segment_direction, dtype=int).reshape(-1)
        if point_valid.shape[0] != points.shape[0]:
            raise ValueError(
                f"ImageFeatures.point_valid has {point_valid.shape[0]} entries for {points.shape[0]} points"
            )
        if not (segment_valid.shape[0] == segment_direction.shape[0] == segments.shape[0]):
            raise ValueError(
                "ImageFeatures.segment_valid / segment_direction must have one entry per segment "
                f"({segments.shape[0]}), got {segment_valid.shape[0]} / {segment_direction.shape[0]}"
            )
        for name, value in (
            ("points", points),
            ("point_valid", point_valid),
            ("segments", segments),
            ("segment_valid", segment_valid),
            ("segment_direction", segment_direction),
        ):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_segments(self) -> int:
        return int(self.segments.shape[0])

    def point_vector(self) -> np.ndarray:
        """(2N,) [u0, v0, u1, v1, ...], NaN where a point is invalid."""
        return np.where(self.point_valid[:, None], self.points, np.nan).reshape(-1)

    def row_valid(self) -> np.ndarray:
        """(2N,) validity of each coordinate of :meth:`point_vector` (finite and valid)."""
        return np.repeat(self.point_valid, 2) & np.isfinite(self.points.reshape(-1))

    def homogeneous_points(self) -> np.ndarray:
        """(N, 3) homogeneous pixels [u, v, 1] (NaN rows where invalid)."""
        return np.hstack([self.points, np.ones((self.num_points, 1))])


def empty_features(
    num_points: int,
    num_segments: int = 0,
    image_size: tuple[int, int] = (640, 480),
    segment_direction: np.ndarray | None = None,
) -> ImageFeatures:
    """ImageFeatures with every point and segment missing (NaN, invalid): a port's model value.

    Args:
        num_points: N plane marks.
        num_segments: M rig edges.
        image_size: (width, height).
        segment_direction: (M,) direction of each edge (zeros if None).
    """
    return ImageFeatures(
        points=np.full((num_points, 2), np.nan),
        point_valid=np.zeros(num_points, dtype=bool),
        segments=np.full((num_segments, 2, 2), np.nan),
        segment_valid=np.zeros(num_segments, dtype=bool),
        segment_direction=np.zeros(num_segments, dtype=int) if segment_direction is None else segment_direction,
        image_size=image_size,
    )


def servo_features(features: ImageFeatures) -> ImageFeatures:
    """The point features the servo regulates: the plane marks, then the rig edges' midpoints.

    Each edge has an identity of its own (its colour), so its midpoint is a
    point feature like a mark, but off the plane: it gives the image the depth
    structure a plane alone lacks (a tilt and a sideways shift of the camera
    look alike on a distant plane). Invalid edges give invalid points.
    """
    mid = features.segments.mean(axis=1)
    return ImageFeatures(
        points=np.vstack([features.points, mid]),
        point_valid=np.concatenate([features.point_valid, features.segment_valid]),
        image_size=features.image_size,
    )


def same_frame(a: ImageFeatures | None, b: ImageFeatures | None) -> bool:
    """Whether two feature sets are bit for bit the same measurement (a repeated camera frame).

    A camera that delivers a new image of a moving scene never repeats its
    detections exactly (sub-pixel centres change); a frozen camera, or one slower
    than the control loop, repeats them. Points and segments are compared with
    their validity (NaN where invalid counts as equal). None is never the same.
    """
    if a is None or b is None:
        return False
    return bool(
        a.points.shape == b.points.shape
        and a.segments.shape == b.segments.shape
        and np.array_equal(a.point_valid, b.point_valid)
        and np.array_equal(a.segment_valid, b.segment_valid)
        and np.array_equal(a.points, b.points, equal_nan=True)
        and np.array_equal(a.segments, b.segments, equal_nan=True)
    )
