"""FeatureDetector: coloured target marks in an image to identified pixel features.

Each mark is recognised by its colour alone (the detector knows the marks'
colours, as any detector knows what it looks for; never their geometry). Colour
is compared in an opponent plane, where a pixel that mixes a mark with a grey
background keeps the mark's hue, so anti-aliased edge pixels can weigh in with
their coverage and centres come out sub-pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import Value
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageRgba8U

from uvs.models.target_model import MarkAppearance
from uvs.systems.features import ImageFeatures, servo_features

# Opponent colour axes: adding grey to a colour moves it along neither.
_OPP = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.array([[np.sqrt(2.0)], [np.sqrt(6.0)]])


@dataclass(frozen=True)
class DetectorConfig:
    """Detection thresholds.

    Attributes:
        min_chroma: opponent-plane chroma (0..~0.8 for 0..1 RGB) a pixel needs to
            count as part of a mark; greys (the arm, the plate, the floor) have ~0.
        hue_tolerance_deg: largest hue difference between a pixel and a mark colour.
        min_area_px: smallest blob kept, in pixels.
        min_point_solidity: area / convex-hull area below which a point blob is taken
            as partly hidden (occluded or cut) and reported invalid.
        min_edge_elongation: ratio of principal extents an edge blob must exceed.
        border_px: a blob closer than this to the image border is reported invalid,
            since the border may cut it.
        weight_radius_px: how far beyond a blob anti-aliased pixels are weighed in.
    """

    min_chroma: float = 0.08
    hue_tolerance_deg: float = 7.0
    min_area_px: int = 4
    min_point_solidity: float = 0.80
    min_edge_elongation: float = 2.5
    border_px: float = 1.0
    weight_radius_px: int = 2

    def validate(self, path: str = "DetectorConfig") -> None:
        if not 0.0 < self.min_chroma < 0.8:
            raise ValueError(f"{path}.min_chroma must be in (0, 0.8), got {self.min_chroma}")
        if not 0.0 < self.hue_tolerance_deg < 90.0:
            raise ValueError(f"{path}.hue_tolerance_deg must be in (0, 90), got {self.hue_tolerance_deg}")
        if self.min_area_px < 1:
            raise ValueError(f"{path}.min_area_px must be >= 1, got {self.min_area_px}")


@dataclass(frozen=True)
class _MarkClass:
    hue: float  # radians, in the opponent plane
    axis: np.ndarray  # unit chroma direction
    points: tuple[int, ...]  # point indices with this colour (one expected)
    segments: tuple[int, ...]  # segment indices with this colour (parallel edges)


def _colour_axis(rgba: tuple[float, ...]) -> np.ndarray:
    o = _OPP @ np.asarray(rgba[:3], dtype=float)
    norm = np.linalg.norm(o)
    if norm < 1e-6:
        raise ValueError(f"mark colour {rgba} is grey: it cannot be told from the background")
    return o / norm


def _mark_classes(appearance: tuple[MarkAppearance, ...], tolerance_rad: float) -> list[_MarkClass]:
    groups: dict[tuple[float, ...], list[MarkAppearance]] = {}
    for mark in appearance:
        groups.setdefault(tuple(np.round(mark.rgba[:3], 4)), []).append(mark)
    classes = []
    for rgb, marks in groups.items():
        kinds = {m.kind for m in marks}
        if len(kinds) > 1 or (kinds == {"point"} and len(marks) > 1):
            raise ValueError(f"marks {[(m.kind, m.index) for m in marks]} share colour {rgb}: identities would clash")
        if kinds == {"edge"} and len({m.direction_index for m in marks}) > 1:
            raise ValueError(f"edges of different directions share colour {rgb}")
        axis = _colour_axis(rgb)
        classes.append(
            _MarkClass(
                hue=float(np.arctan2(axis[1], axis[0])),
                axis=axis,
                points=tuple(m.index for m in marks if m.kind == "point"),
                segments=tuple(m.index for m in marks if m.kind == "edge"),
            )
        )
    hues = np.array([c.hue for c in classes])
    for i in range(len(hues)):
        for j in range(i + 1, len(hues)):
            gap = abs(np.angle(np.exp(1j * (hues[i] - hues[j]))))
            if gap < 2.0 * tolerance_rad:
                raise ValueError(
                    f"two mark colours are {np.degrees(gap):.1f} deg apart in hue, closer than twice the "
                    f"tolerance ({np.degrees(tolerance_rad):.1f} deg): lower DetectorConfig.hue_tolerance_deg"
                )
    return classes


@dataclass(frozen=True)
class _Blob:
    area: int
    centre: np.ndarray  # weighted centre, continuous pixel coordinates
    cov: np.ndarray  # weighted 2x2 covariance of the blob's pixels
    bbox: tuple[int, int, int, int]  # x0, y0, x1 (excl), y1 (excl)
    solidity: float
    coords: np.ndarray  # (n, 2) continuous coordinates of weighted pixels
    weights: np.ndarray  # (n,)


class FeatureExtractor:
    """Pure detection of the target's marks in RGB(A) images (no Drake).

    Args:
        appearance: the marks' identities and colours (TargetModel.appearance()).
        image_size: (width, height) of the images to expect.
        config: thresholds.
    """

    def __init__(
        self,
        appearance: tuple[MarkAppearance, ...],
        image_size: tuple[int, int],
        config: DetectorConfig = DetectorConfig(),
    ) -> None:
        config.validate()
        self.config = config
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self._tol = np.radians(config.hue_tolerance_deg)
        self._classes = _mark_classes(tuple(appearance), self._tol)
        self.num_points = sum(len(c.points) for c in self._classes)
        self.num_segments = sum(len(c.segments) for c in self._classes)
        directions = np.zeros(self.num_segments, dtype=int)
        for mark in appearance:
            if mark.kind == "edge":
                directions[mark.index] = mark.direction_index
        self._segment_direction = directions
        if sorted(i for c in self._classes for i in c.points) != list(range(self.num_points)):
            raise ValueError("point marks must be numbered 0..N-1")
        self._hues = np.array([c.hue for c in self._classes])
        self._axes = np.array([c.axis for c in self._classes])

    def _classify(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel: index of the matching mark class (-1 for none) and the opponent vector."""
        opp = rgb @ _OPP.T  # (H, W, 2)
        labels = np.full(rgb.shape[:2], -1, dtype=np.int16)
        # Marks cover a small part of the image: classify only the coloured pixels.
        rows, cols = np.nonzero(opp[..., 0] ** 2 + opp[..., 1] ** 2 > self.config.min_chroma**2)
        if rows.size:
            o = opp[rows, cols]
            hue = np.arctan2(o[:, 1], o[:, 0])
            diff = np.abs((hue[:, None] - self._hues[None, :] + np.pi) % (2.0 * np.pi) - np.pi)
            best = np.argmin(diff, axis=1)
            ok = diff[np.arange(best.size), best] < self._tol
            labels[rows[ok], cols[ok]] = best[ok]
        return labels, opp

    def _blobs(self, labels: np.ndarray, opp: np.ndarray, k: int, rows: np.ndarray, cols: np.ndarray) -> list[_Blob]:
        """Blobs of class k, given the rows and columns of its pixels."""
        r = self.config.weight_radius_px
        h, w = labels.shape
        # Work in the bounding box of this colour only.
        by0, by1 = max(0, rows.min() - r - 1), min(h, rows.max() + r + 2)
        bx0, bx1 = max(0, cols.min() - r - 1), min(w, cols.max() + r + 2)
        sub_labels = labels[by0:by1, bx0:bx1]
        mask = (sub_labels == k).astype(np.uint8)
        count, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        other = (sub_labels >= 0) & (sub_labels != k)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        sh, sw = mask.shape
        blobs = []
        for c in range(1, count):
            x, y, bw, bh, area = stats[c]
            if area < self.config.min_area_px:
                continue
            x0, y0 = max(0, x - r - 1), max(0, y - r - 1)
            x1, y1 = min(sw, x + bw + r + 1), min(sh, y + bh + r + 1)
            core = (comp[y0:y1, x0:x1] == c).astype(np.uint8)
            window = cv2.dilate(core, kernel).astype(bool) & ~other[y0:y1, x0:x1]
            # Coverage of the mark's colour: its chroma along the mark's axis relative to
            # the blob's interior level, so shading inside the blob does not shift the
            # centre while partly covered edge pixels count by their coverage.
            along = opp[by0 + y0 : by0 + y1, bx0 + x0 : bx0 + x1] @ self._axes[k]
            interior = float(np.percentile(along[core.astype(bool)], 75))
            weight = np.clip(along / max(interior, 1e-6), 0.0, 1.0) * window
            ys, xs = np.nonzero(weight > 0)
            wts = weight[ys, xs]
            coords = np.column_stack([xs + bx0 + x0 + 0.5, ys + by0 + y0 + 0.5])
            total = wts.sum()
            centre = (coords * wts[:, None]).sum(axis=0) / total
            d = coords - centre
            cov = (d * wts[:, None]).T @ d / total
            contours, _ = cv2.findContours(core, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            hull_area = cv2.contourArea(cv2.convexHull(np.vstack(contours)))
            # Pixel-count area against the hull of pixel centres (which is ~perimeter/2 smaller).
            perimeter = sum(cv2.arcLength(cnt, True) for cnt in contours)
            solidity = float(area / max(hull_area + perimeter / 2.0 + 1.0, 1.0))
            bbox = (int(bx0 + x), int(by0 + y), int(bx0 + x + bw), int(by0 + y + bh))
            blobs.append(_Blob(int(area), centre, cov, bbox, solidity, coords, wts))
        blobs.sort(key=lambda b: -b.area)
        return blobs

    def _touches_border(self, blob: _Blob) -> bool:
        x0, y0, x1, y1 = blob.bbox
        m = self.config.border_px
        w, h = self.image_size
        return x0 < m or y0 < m or x1 > w - m or y1 > h - m

    def _segment(self, blob: _Blob) -> np.ndarray | None:
        evals, evecs = np.linalg.eigh(blob.cov)
        if evals[1] <= 0 or evals[1] < self.config.min_edge_elongation**2 * max(evals[0], 1e-12):
            return None
        axis, centre = evecs[:, 1], blob.centre
        # Half-length of a uniform bar from its spread along the axis (var = L^2 / 12).
        half = float(np.sqrt(3.0 * evals[1]))
        # The end caps of a bar seen at an angle lie to one side of its axis: refit the
        # line on the middle of the bar only.
        for _ in range(2):
            t = (blob.coords - centre) @ axis
            middle = np.abs(t) < 0.6 * half
            if middle.sum() < 6:
                break
            wts = blob.weights[middle]
            pts = blob.coords[middle]
            mid = (pts * wts[:, None]).sum(axis=0) / wts.sum()
            d = pts - mid
            _, vecs = np.linalg.eigh((d * wts[:, None]).T @ d)
            axis = vecs[:, 1]
            centre = mid + axis * float(((blob.centre - mid) @ axis))
        return np.array([centre - half * axis, centre + half * axis])

    def detect(self, rgb: np.ndarray) -> ImageFeatures:
        """Features of one image.

        Args:
            rgb: (H, W, 3 or 4) uint8 image (alpha ignored) of the configured size.
        """
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
            raise ValueError(f"expected an (H, W, 3|4) colour image, got shape {rgb.shape}")
        if (rgb.shape[1], rgb.shape[0]) != self.image_size:
            raise ValueError(
                f"expected a {self.image_size[0]}x{self.image_size[1]} image, got {rgb.shape[1]}x{rgb.shape[0]}"
            )
        colour = rgb[..., :3].astype(np.float32) / 255.0
        labels, opp = self._classify(colour)
        points = np.full((self.num_points, 2), np.nan)
        point_valid = np.zeros(self.num_points, dtype=bool)
        segments = np.full((self.num_segments, 2, 2), np.nan)
        segment_valid = np.zeros(self.num_segments, dtype=bool)
        # One pass over the labelled pixels, grouped by class (a scan per class is slow).
        rows, cols = np.nonzero(labels >= 0)
        classes = labels[rows, cols]
        order = np.argsort(classes, kind="stable")
        rows, cols, classes = rows[order], cols[order], classes[order]
        starts = np.searchsorted(classes, np.arange(len(self._classes) + 1))
        for k, cls in enumerate(self._classes):
            if starts[k] == starts[k + 1]:
                continue
            blobs = self._blobs(labels, opp, k, rows[starts[k]:starts[k + 1]], cols[starts[k]:starts[k + 1]])
            if cls.points:
                (index,) = cls.points
                # A second sizeable blob of the same colour makes the identity ambiguous.
                if len(blobs) == 1 or (len(blobs) > 1 and blobs[1].area < 0.1 * blobs[0].area):
                    blob = blobs[0]
                    if not self._touches_border(blob) and blob.solidity >= self.config.min_point_solidity:
                        points[index] = blob.centre
                        point_valid[index] = True
            else:
                kept = [b for b in blobs if b.area >= 0.1 * blobs[0].area] if blobs else []
                if len(kept) > len(cls.segments):
                    continue  # more bars than the rig has: something is off, report none
                for index, blob in zip(cls.segments, kept):
                    if self._touches_border(blob):
                        continue
                    seg = self._segment(blob)
                    if seg is not None:
                        segments[index] = seg
                        segment_valid[index] = True
        return ImageFeatures(
            points=points,
            point_valid=point_valid,
            segments=segments,
            segment_valid=segment_valid,
            segment_direction=self._segment_direction,
            image_size=self.image_size,
        )


def add_feature_noise(features: ImageFeatures, sigma_px: float, rng: np.random.Generator) -> ImageFeatures:
    """Gaussian pixel noise on every valid point and segment end point."""
    if sigma_px <= 0.0:
        return features
    points = features.points + rng.normal(0.0, sigma_px, features.points.shape)
    segments = features.segments + rng.normal(0.0, sigma_px, features.segments.shape)
    return ImageFeatures(
        points=points,
        point_valid=features.point_valid,
        segments=segments,
        segment_valid=features.segment_valid,
        segment_direction=features.segment_direction,
        image_size=features.image_size,
    )


class FeatureDetector(LeafSystem):
    """Colour image in, identified pixel features (with a validity mask) out.

    Input ``image`` (ImageRgba8U); outputs ``features`` (ImageFeatures: plane
    marks and rig edges) and ``servo_features`` (the point features the servo
    regulates, see ``servo_features``). The detection is computed when first
    evaluated and cached until the image changes, so all systems sampling at
    one instant share one detection.

    Args:
        appearance: the marks' identities and colours (TargetModel.appearance()).
        image_size: (width, height) of the camera.
        config: detection thresholds.
        noise_px: standard deviation of Gaussian noise added to every feature.
        seed: seed of that noise; the noise of a frame is a pure function of
            (seed, time), so runs repeat exactly and contexts stay independent.
    """

    def __init__(
        self,
        appearance: tuple[MarkAppearance, ...],
        image_size: tuple[int, int],
        config: DetectorConfig = DetectorConfig(),
        noise_px: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if noise_px < 0:
            raise ValueError(f"noise_px must be >= 0, got {noise_px}")
        self._extractor = FeatureExtractor(appearance, image_size, config)
        self._noise = float(noise_px)
        self._seed = int(seed)
        width, height = image_size
        self._image = self.DeclareAbstractInputPort("image", Value(ImageRgba8U(width, height)))
        empty = self._extractor.detect(np.zeros((height, width, 3), dtype=np.uint8))
        # One detection per image, shared by both outputs.
        self._detection = self.DeclareCacheEntry(
            "detection",
            ValueProducer(allocate=lambda: Value(empty), calc=self._calc_detection),
            prerequisites_of_calc={self._image.ticket(), self.time_ticket()},
        )
        deps = {self._detection.ticket()}
        self.DeclareAbstractOutputPort(
            "features", lambda: Value(empty), lambda c, o: o.set_value(self._detection.Eval(c)), deps
        )
        self.DeclareAbstractOutputPort(
            "servo_features", lambda: Value(servo_features(empty)),
            lambda c, o: o.set_value(servo_features(self._detection.Eval(c))), deps,
        )

    @property
    def extractor(self) -> FeatureExtractor:
        return self._extractor

    def _calc_detection(self, context, value) -> None:
        image = self._image.Eval(context)
        features = self._extractor.detect(np.asarray(image.data))
        if self._noise > 0.0:
            rng = np.random.default_rng([self._seed, int(round(context.get_time() * 1e6)) % (1 << 63)])
            features = add_feature_noise(features, self._noise, rng)
        value.set_value(features)
