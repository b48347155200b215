"""IdealFeatureCamera: a stand-in for camera + detector that projects the true target.

Simulator side (it reads K, the camera pose and the target geometry), for fast
studies and tests of the servo systems: features are the exact pinhole
projections of the mark centres and edge axes, with optional Gaussian noise;
a mark closer than a margin to the border is reported invalid, as the real
detector does. It is clearly not a camera: no rendering, no occlusion.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem, ValueProducer

from uvs.diagrams.views import project
from uvs.systems.features import ImageFeatures, servo_features


def project_target(
    K: np.ndarray,
    X_WC: RigidTransform,
    plane_W: np.ndarray,
    segments_W: np.ndarray,
    segment_direction: np.ndarray,
    image_size: tuple[int, int],
    margin_px: float = 8.0,
) -> ImageFeatures:
    """Exact features of a target seen from X_WC; marks out of the image (with margin) or
    behind the camera are invalid."""
    w, h = image_size

    def inside(uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        return (z > 0) & (uv[:, 0] > margin_px) & (uv[:, 0] < w - margin_px) & (uv[:, 1] > margin_px) & (
            uv[:, 1] < h - margin_px
        )

    pts, zp = project(K, X_WC, plane_W)
    ends, ze = project(K, X_WC, np.asarray(segments_W).reshape(-1, 3))
    ok_p = inside(pts, zp)
    ok_e = inside(ends, ze).reshape(-1, 2).all(axis=1)
    segs = ends.reshape(-1, 2, 2)
    return ImageFeatures(
        points=np.where(ok_p[:, None], pts, np.nan),
        point_valid=ok_p,
        segments=np.where(ok_e[:, None, None], segs, np.nan),
        segment_valid=ok_e,
        segment_direction=segment_direction,
        image_size=image_size,
    )


class IdealFeatureCamera(LeafSystem):
    """Exact projections of the target's marks: a labelled stand-in for the rendered camera.

    .. pydrake_system::

        name: IdealFeatureCamera
        input_ports:
        - X_WC
        output_ports:
        - features
        - servo_features

    Input ``X_WC`` (RigidTransform, the true camera pose: simulator side only);
    outputs ``features`` and ``servo_features`` like the FeatureDetector's,
    computed by exact projection, with optional Gaussian noise.

    Args:
        K: intrinsics.
        plane_W: (N, 3) plane mark centres in the world.
        segments_W: (M, 2, 3) edge axis end points in the world.
        segment_direction: (M,) direction index of each edge.
        image_size: (width, height).
        noise_px: standard deviation of Gaussian noise on every pixel coordinate.
        seed: the noise of a frame is a pure function of (seed, time).
        margin_px: marks closer than this to the border are invalid.
    """

    def __init__(
        self,
        K: np.ndarray,
        plane_W: np.ndarray,
        segments_W: np.ndarray,
        segment_direction: np.ndarray,
        image_size: tuple[int, int],
        noise_px: float = 0.0,
        seed: int = 0,
        margin_px: float = 8.0,
    ) -> None:
        super().__init__()
        self._args = (np.asarray(K, float), np.asarray(plane_W, float), np.asarray(segments_W, float),
                      np.asarray(segment_direction, int), tuple(image_size))
        self._noise, self._seed, self._margin = float(noise_px), int(seed), float(margin_px)
        self._pose = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        K, plane, segs, dirs, size = self._args
        model = project_target(K, RigidTransform(), plane, segs.reshape(-1, 3), dirs, size, margin_px)
        self._cache = self.DeclareCacheEntry(
            "projection",
            ValueProducer(allocate=lambda: AbstractValue.Make(model), calc=self._calc),
            prerequisites_of_calc={self._pose.ticket(), self.time_ticket()},
        )
        deps = {self._cache.ticket()}
        self.DeclareAbstractOutputPort(
            "features", lambda: AbstractValue.Make(model), lambda c, o: o.set_value(self._cache.Eval(c)), deps
        )
        self.DeclareAbstractOutputPort(
            "servo_features", lambda: AbstractValue.Make(servo_features(model)),
            lambda c, o: o.set_value(servo_features(self._cache.Eval(c))), deps,
        )

    def _calc(self, context, value) -> None:
        K, plane, segs, dirs, size = self._args
        f = project_target(K, self._pose.Eval(context), plane, segs.reshape(-1, 3), dirs, size, self._margin)
        if self._noise > 0:
            rng = np.random.default_rng([self._seed, int(round(context.get_time() * 1e6)) % (1 << 63)])
            f = ImageFeatures(
                points=f.points + rng.normal(0.0, self._noise, f.points.shape),
                point_valid=f.point_valid,
                segments=f.segments + rng.normal(0.0, self._noise, f.segments.shape),
                segment_valid=f.segment_valid,
                segment_direction=f.segment_direction,
                image_size=f.image_size,
            )
        value.set_value(f)
