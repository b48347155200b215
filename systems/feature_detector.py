"""FeatureDetector: coloured target marks in an image to identified pixel features.

A mark is a blob of the right hue, size and shape, not whatever shares its hue.
The detector knows the marks' colours (as any detector knows what it looks for)
and that a plane mark is a disc and an edge a bar, never where they are or how
large they look:

* Colour: a pixel belongs to a mark's colour class when its chroma is high both
  absolutely and relative to its brightness (a pale or grey background is
  neither) and its hue is within the tolerance of that mark's. Colour is
  compared in an opponent plane, where a pixel that mixes a mark with a grey
  background keeps the mark's hue, so anti-aliased edge pixels can weigh in with
  their coverage and centres come out sub-pixel.
* Size: a blob touching the image border (the border may cut it) or covering a
  large part of the image (a background, a wall) is no candidate for any mark,
  and it does not make a real mark ambiguous either.
* Shape: a plane mark is a compact blob (solid and not elongated, as a disc seen
  from any usable angle); an edge is an elongated one. A point is the largest
  compact blob of its colour, valid when no other compact blob of that colour
  has a tenth of its area; the edges of a colour are its elongated blobs of a
  tenth of the largest one's area or more, none when there are more than the rig
  has of that colour.
* Whole: the plane marks are discs of one size on one plane, so the area each
  covers in the image follows from where it is: the cube root of a small disc's
  imaged area is an affine function of its image position (the image-to-plane
  homography G scales areas by det G / (g3 . [p, 1])^3, g3 . [p, 1] affine in the
  image position p; its inverse is the disc's magnification). A mark
  that covers clearly less than the other marks' fit predicts at its place is
  partly hidden (an occluder that leaves the blob convex, which the shape test
  cannot see) and reported invalid: its centre would be off by up to a pixel.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from pydrake.common.value import Value
from pydrake.systems.framework import LeafSystem, ValueProducer
from pydrake.systems.sensors import ImageRgba8U

from uvs.systems.features import ImageFeatures, MarkAppearance, servo_features

# Opponent colour axes: adding grey to a colour moves it along neither.
_OPP = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.array([[np.sqrt(2.0)], [np.sqrt(6.0)]])


@dataclass(frozen=True)
class DetectorConfig:
    """Detection thresholds.

    Attributes:
        min_chroma: opponent-plane chroma (0..~0.8 for 0..1 RGB) a pixel needs to
            count as part of a mark; greys (the arm, the plate, a floor) have ~0.
        min_saturation: chroma relative to the pixel's brightest channel (0..~0.8)
            a pixel needs as well. Shading scales both, so a mark keeps its value
            (0.55..0.71 for the target's colours) in light and shadow, while a pale,
            bright background (RenderEngineVtk's default sky, 0.14) stays below it.
        hue_tolerance_deg: largest hue difference between a pixel and a mark colour.
        min_area_px: smallest blob kept, in pixels.
        max_area_fraction: largest part of the image a mark's blob may cover; a larger
            blob of a mark's colour is background, neither a mark nor a rival of one.
        min_point_solidity: area / convex-hull area below which a point blob is taken
            as partly hidden (occluded or cut) or not a disc: no candidate.
        max_point_elongation: ratio of principal extents above which a blob is no
            disc (3 is a disc seen 70 deg off its axis): no candidate.
        min_edge_elongation: ratio of principal extents an edge blob must exceed.
        border_px: a blob closer than this to the image border is no candidate (the
            border may cut it), so a mark there is reported invalid.
        weight_radius_px: how far beyond a blob anti-aliased pixels are weighed in.
        min_area_ratio: a plane mark whose imaged area (anti-aliased coverage) is
            below this fraction of what the other marks predict at its place is
            taken as partly hidden and reported invalid (see
            :func:`partly_hidden_marks`; judged when at least 6 marks are seen).
            Whole marks come within 3 % of the prediction on rendered views;
            a tenth of a disc hidden moves its centre by ~0.1 of its radius.
            0 turns the test off, for a target whose plane marks differ in size.
    """

    min_chroma: float = 0.08
    min_saturation: float = 0.25
    hue_tolerance_deg: float = 7.0
    min_area_px: int = 4
    max_area_fraction: float = 0.05
    min_point_solidity: float = 0.80
    max_point_elongation: float = 3.0
    min_edge_elongation: float = 2.5
    border_px: float = 1.0
    weight_radius_px: int = 2
    min_area_ratio: float = 0.9

    def __post_init__(self) -> None:
        if not 0.0 < self.min_chroma < 0.8:
            raise ValueError(f"min_chroma: must be in (0, 0.8), got {self.min_chroma}")
        if not 0.0 <= self.min_saturation < 0.8:
            raise ValueError(f"min_saturation: must be in [0, 0.8), got {self.min_saturation}")
        if not 0.0 < self.hue_tolerance_deg < 90.0:
            raise ValueError(f"hue_tolerance_deg: must be in (0, 90), got {self.hue_tolerance_deg}")
        if self.min_area_px < 1:
            raise ValueError(f"min_area_px: must be >= 1, got {self.min_area_px}")
        if not 0.0 < self.max_area_fraction <= 1.0:
            raise ValueError(f"max_area_fraction: must be in (0, 1], got {self.max_area_fraction}")
        if not self.max_point_elongation >= 1.0:
            raise ValueError(f"max_point_elongation: must be >= 1, got {self.max_point_elongation}")
        if not 0.0 <= self.min_area_ratio < 1.0:
            raise ValueError(f"min_area_ratio: must be in [0, 1), got {self.min_area_ratio}")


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


def _upper_quartile(values: np.ndarray) -> float:
    """np.percentile(values, 75) (linear interpolation), by partial sorting."""
    pos = 0.75 * (values.size - 1)
    lo = int(pos)
    hi = min(lo + 1, values.size - 1)
    part = np.partition(values, (lo, hi))
    return float(part[lo] + (pos - lo) * (part[hi] - part[lo]))


#: Fewest plane marks seen for :func:`partly_hidden_marks` to judge: a fit of 5 others, one of
#: them perhaps hidden too, leaves the law's 3 coefficients over-determined.
MIN_MARKS_FOR_AREA_TEST = 6


def _area_law_fits(X: np.ndarray, root: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares fits of the area law (the cube root of the area affine in the position,
    rows of X = [1, u, v]), one per row of the 0/1 weights W (c, m): (coefficients (c, 3),
    usable (c,)); a fit of fewer than 4 marks, or of marks on a line, is not usable."""
    A = np.einsum("ck,kp,kq->cpq", W, X, X)
    b = np.einsum("ck,kp,k->cp", W, X, root)
    usable = (W.sum(axis=1) >= 4) & (np.linalg.cond(A) < 1e8)
    A[~usable] = np.eye(3)
    return np.linalg.solve(A, b[..., None])[..., 0], usable


def _area_law_ratios(X: np.ndarray, root: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """(m,) each mark's area over the area law's prediction at its place, the law fitted to
    the ``fitted`` marks other than itself; inf where those fit no plane."""
    m = len(root)
    W = np.repeat(fitted[None, :].astype(float), m, axis=0)
    W[np.arange(m), np.arange(m)] = 0.0
    coef, usable = _area_law_fits(X, root, W)
    predicted = np.einsum("ip,ip->i", X, coef)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(usable & (predicted > 0.0), (root / predicted) ** 3, np.inf)


def _tightest_fit(X: np.ndarray, root: np.ndarray, leave_out: int) -> np.ndarray:
    """(m,) bool: the marks left when the ``leave_out`` marks whose removal makes the area
    law fit the rest most tightly (least RMS relative residual) are taken out."""
    m = len(root)
    if leave_out <= 0:
        return np.ones(m, dtype=bool)
    sets = np.array(list(itertools.combinations(range(m), leave_out)))
    W = np.ones((len(sets), m))
    W[np.arange(len(sets))[:, None], sets] = 0.0
    coef, usable = _area_law_fits(X, root, W)
    residual = (coef @ X.T) / root - 1.0
    rms = np.where(usable, np.sqrt((W * residual**2).sum(axis=1) / W.sum(axis=1)), np.inf)
    return W[int(np.argmin(rms))].astype(bool)


def partly_hidden_marks(
    points: np.ndarray, valid: np.ndarray, areas: np.ndarray, min_area_ratio: float
) -> np.ndarray:
    """Which plane marks cover too little of the image for where they are: partly hidden.

    Equal small discs on one plane image with areas ``a`` whose cube roots are an
    affine function of the image position p: the image-to-plane homography G
    scales areas by det(G) / (g3 . [p, 1])^3, whose inverse is the disc's imaged
    area over its true one. Each mark's area is compared with that law fitted (by
    least squares) to the other marks, and flagged when below ``min_area_ratio``
    times the prediction. A second hidden mark among the others would lower the
    prediction and tilt the fit, so the marks (one with 6 marks seen, two with 7
    or more) whose removal lets the law fit the rest most tightly are left out of
    every fit; with whole marks that costs a fit of 5 or more marks nothing. The
    mark furthest below is flagged, left out, and the rest judged again, while at
    least :data:`MIN_MARKS_FOR_AREA_TEST` are left. A fit whose marks lie on a
    line predicts nothing (the mark is kept).

    Args:
        points: (N, 2) image positions.
        valid: (N,) marks seen.
        areas: (N,) imaged areas (pixels); ignored where not valid.
        min_area_ratio: in [0, 1); 0 flags nothing.

    Returns:
        (N,) bool, True for the marks taken as partly hidden (all valid ones).
    """
    points, areas = np.asarray(points, dtype=float), np.asarray(areas, dtype=float)
    flagged = np.zeros(len(points), dtype=bool)
    if min_area_ratio <= 0.0:
        return flagged
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(points), axis=1) & np.isfinite(areas) & (areas > 0)
    while np.count_nonzero(ok) >= MIN_MARKS_FOR_AREA_TEST:
        kept = np.flatnonzero(ok)
        m = kept.size
        # Centred and scaled positions keep the 3x3 normal equations well conditioned.
        p = points[kept] - points[kept].mean(axis=0)
        X = np.column_stack([np.ones(m), p / max(float(np.abs(p).max()), 1e-9)])
        root = np.cbrt(areas[kept])
        fitted = _tightest_fit(X, root, min(2, m - 5))
        ratios = _area_law_ratios(X, root, fitted)
        worst = int(np.argmin(ratios))
        if not ratios[worst] < min_area_ratio:
            break
        flagged[kept[worst]] = True
        ok[kept[worst]] = False
    return flagged


@dataclass(frozen=True)
class _Blob:
    area: int
    centre: np.ndarray  # weighted centre, continuous pixel coordinates
    cov: np.ndarray  # weighted 2x2 covariance of the blob's pixels
    bbox: tuple[int, int, int, int]  # x0, y0, x1 (excl), y1 (excl)
    solidity: float
    coords: np.ndarray  # (n, 2) continuous coordinates of weighted pixels
    weights: np.ndarray  # (n,)

    @property
    def coverage(self) -> float:
        """Area in pixels with anti-aliased pixels counted by their coverage (sub-pixel exact)."""
        return float(self.weights.sum())

    @property
    def elongation(self) -> float:
        """Ratio of the principal extents (1 for a disc seen face on)."""
        small, large = np.linalg.eigvalsh(self.cov)
        return float(np.sqrt(large / small)) if small > 0 else np.inf


class FeatureExtractor:
    """Pure detection of the target's marks in RGB(A) images (no Drake).

    A mark is a blob of the right hue, size and shape: pixels of the mark's
    colour (chroma and saturation above the thresholds, hue within the
    tolerance) joined into blobs; blobs touching the border or covering more
    than ``max_area_fraction`` of the image are dropped; a point is then the
    largest compact blob of its colour (solidity and elongation), an edge an
    elongated one, and a plane mark that covers clearly less of the image than
    the other marks predict at its place is partly hidden: invalid
    (:func:`partly_hidden_marks`). Whatever shares a mark's hue but not its size and shape is
    ignored, so it neither becomes the mark nor makes it ambiguous.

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
        # uint8 RGB(A) straight to the opponent plane of 0..1 RGB (alpha weighs nothing).
        self._to_opp = np.zeros((2, 4), dtype=np.float32)
        self._to_opp[:, :3] = _OPP / 255.0
        self._cos_tol2 = float(np.cos(self._tol) ** 2)
        # Channel spreads (uint8 levels) a pixel must exceed to pass min_chroma and, per
        # level of its brightest channel, min_saturation, a level low (see _classify).
        self._min_spread = int(np.floor(config.min_chroma * 255.0 / np.sqrt(2.0 / 3.0))) - 1
        self._spread_per_value = float(config.min_saturation / np.sqrt(2.0 / 3.0))
        self._max_area = config.max_area_fraction * self.image_size[0] * self.image_size[1]

    def _opponent(self, rgb: np.ndarray) -> np.ndarray:
        """Opponent-plane vectors (..., 2) of uint8 RGB(A) pixels (..., C), on the 0..1 RGB scale."""
        return cv2.transform(rgb.astype(np.float32), self._to_opp[:, : rgb.shape[-1]])

    def _classify(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Per pixel of a uint8 image: the matching mark class (-1 for none); and the
        (rows, columns, classes) of the labelled pixels, in raster order."""
        # Marks cover a small part of the image: classify only the pixels that may pass
        # both chroma thresholds. On the 0..255 scale a pixel's chroma is at most
        # sqrt(2/3) x its channel spread (max - min), so it needs a spread above
        # min_chroma x 255 / sqrt(2/3) and above min_saturation x max / sqrt(2/3) (a pale,
        # tinted background fails the second). Both bounds are taken a level low.
        r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        brightest = cv2.max(cv2.max(r, g), b)
        spread = cv2.subtract(brightest, cv2.min(cv2.min(r, g), b))
        relative = cv2.convertScaleAbs(brightest, alpha=self._spread_per_value, beta=-1.0)
        rows, cols = np.nonzero((spread > self._min_spread) & (spread > relative))
        pixels = rgb[rows, cols]
        o = self._opponent(pixels[:, None, :])[:, 0, :]
        chroma2 = o[:, 0] ** 2 + o[:, 1] ** 2
        # Chroma both absolute and relative to the brightest channel (shading scales both).
        value = brightest[rows, cols].astype(np.float32)
        value *= self.config.min_saturation / 255.0
        floor = np.maximum(value, np.float32(self.config.min_chroma))
        coloured = chroma2 > floor * floor
        rows, cols, o = rows[coloured], cols[coloured], o[coloured]
        labels = np.full(rgb.shape[:2], -1, dtype=np.int16)
        hue = np.arctan2(o[:, 1], o[:, 0])
        diff = np.abs((hue[:, None] - self._hues[None, :] + np.pi) % (2.0 * np.pi) - np.pi)
        best = np.argmin(diff, axis=1).astype(np.int16)
        ok = diff[np.arange(best.size), best] < self._tol
        rows, cols, best = rows[ok], cols[ok], best[ok]
        labels[rows, cols] = best
        return labels, (rows, cols, best)

    def _blobs(self, labels: np.ndarray, rgb: np.ndarray, k: int, rows: np.ndarray, cols: np.ndarray) -> list[_Blob]:
        """Blobs of class k that may be marks (inside the image, not huge), given its pixels."""
        r = self.config.weight_radius_px
        m = r + 2  # margin around a blob: its rim (one pixel) and the weighed pixels beyond
        h, w = labels.shape
        # Work in the bounding box of this colour only.
        by0, by1 = max(0, rows.min() - m), min(h, rows.max() + m + 1)
        bx0, bx1 = max(0, cols.min() - m), min(w, cols.max() + m + 1)
        mask = (labels[by0:by1, bx0:bx1] == k).astype(np.uint8)
        count, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        ring = np.ones((3, 3), dtype=np.uint8)
        min_chroma2 = self.config.min_chroma**2
        sh, sw = mask.shape
        blobs = []
        for c in range(1, count):
            x, y, bw, bh, area = stats[c]
            # Size first (cheap): specks, background-sized regions and blobs the border
            # may cut are no marks, and they are dropped before they are measured.
            if area < self.config.min_area_px or area > self._max_area:
                continue
            if self._touches_border((bx0 + x, by0 + y, bx0 + x + bw, by0 + y + bh)):
                continue
            x0, y0 = max(0, x - m), max(0, y - m)
            x1, y1 = min(sw, x + bw + m), min(sh, y + bh + m)
            o = self._opponent(rgb[by0 + y0 : by0 + y1, bx0 + x0 : bx0 + x1])
            along = o @ self._axes[k]
            chroma2 = o[..., 0] ** 2 + o[..., 1] ** 2
            coloured = chroma2 > min_chroma2
            same = coloured & (along > 0) & (along * along >= self._cos_tol2 * chroma2)
            # The saturation gate keeps pale pixels out of the labels, and the mark's rim,
            # mixed with a bright grey, is pale too: take back the rim pixels of its hue.
            strong = (comp[y0:y1, x0:x1] == c).astype(np.uint8)
            core = (strong.astype(bool) | (same & cv2.dilate(strong, ring).astype(bool))).astype(np.uint8)
            cx, cy, cw, ch = cv2.boundingRect(core)
            bbox = (int(bx0 + x0 + cx), int(by0 + y0 + cy), int(bx0 + x0 + cx + cw), int(by0 + y0 + cy + ch))
            if self._touches_border(bbox):
                continue
            # Pixels of another colour (another mark, a coloured background: chroma above
            # min_chroma at a hue off this mark's) are no part of it; greys and the mark
            # mixed with grey are.
            window = cv2.dilate(core, kernel).astype(bool) & ~(coloured & ~same)
            # Coverage of the mark's colour: its chroma along the mark's axis relative to
            # the blob's interior level, so shading inside the blob does not shift the
            # centre while partly covered edge pixels count by their coverage.
            inside = core.astype(bool)
            interior = _upper_quartile(along[inside])
            weight = np.clip(along / max(interior, 1e-6), 0.0, 1.0) * window
            ys, xs = np.nonzero(weight > 0)
            wts = weight[ys, xs]
            coords = np.column_stack([xs + bx0 + x0 + 0.5, ys + by0 + y0 + 0.5])
            total = wts.sum()
            centre = (coords * wts[:, None]).sum(axis=0) / total
            d = coords - centre
            cov = (d * wts[:, None]).T @ d / total
            area = int(np.count_nonzero(inside))
            contours, _ = cv2.findContours(core, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            hull_area = cv2.contourArea(cv2.convexHull(np.vstack(contours)))
            # Pixel-count area against the hull of pixel centres (which is ~perimeter/2 smaller).
            perimeter = sum(cv2.arcLength(cnt, True) for cnt in contours)
            solidity = float(area / max(hull_area + perimeter / 2.0 + 1.0, 1.0))
            blobs.append(_Blob(area, centre, cov, bbox, solidity, coords, wts))
        blobs.sort(key=lambda b: -b.area)
        return blobs

    def _touches_border(self, bbox: tuple[int, int, int, int]) -> bool:
        x0, y0, x1, y1 = bbox
        m = self.config.border_px
        w, h = self.image_size
        return x0 < m or y0 < m or x1 > w - m or y1 > h - m

    def _is_disc(self, blob: _Blob) -> bool:
        """Compact: solid (not partly hidden, not ragged) and not elongated."""
        return (
            blob.solidity >= self.config.min_point_solidity
            and blob.elongation <= self.config.max_point_elongation
        )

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
        if rgb.dtype != np.uint8:
            rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        labels, (rows, cols, classes) = self._classify(rgb)
        points = np.full((self.num_points, 2), np.nan)
        point_valid = np.zeros(self.num_points, dtype=bool)
        point_area = np.full(self.num_points, np.nan)
        segments = np.full((self.num_segments, 2, 2), np.nan)
        segment_valid = np.zeros(self.num_segments, dtype=bool)
        # One pass over the labelled pixels, grouped by class (a scan per class is slow).
        order = np.argsort(classes, kind="stable")
        rows, cols, classes = rows[order], cols[order], classes[order]
        starts = np.searchsorted(classes, np.arange(len(self._classes) + 1))
        for k, cls in enumerate(self._classes):
            if starts[k] == starts[k + 1]:
                continue
            blobs = self._blobs(labels, rgb, k, rows[starts[k]:starts[k + 1]], cols[starts[k]:starts[k + 1]])
            if cls.points:
                (index,) = cls.points
                # Candidates by shape; among them a second sizeable one makes the identity ambiguous.
                discs = [b for b in blobs if self._is_disc(b)]
                if len(discs) == 1 or (len(discs) > 1 and discs[1].area < 0.1 * discs[0].area):
                    points[index] = discs[0].centre
                    point_valid[index] = True
                    point_area[index] = discs[0].coverage
            else:
                bars = [(b, seg) for b in blobs if (seg := self._segment(b)) is not None]
                kept = [seg for b, seg in bars if b.area >= 0.1 * bars[0][0].area] if bars else []
                if len(kept) > len(cls.segments):
                    continue  # more bars than the rig has: something is off, report none
                for index, seg in zip(cls.segments, kept):
                    segments[index] = seg
                    segment_valid[index] = True
        hidden = partly_hidden_marks(points, point_valid, point_area, self.config.min_area_ratio)
        points[hidden] = np.nan
        point_valid &= ~hidden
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

    .. pydrake_system::

        name: FeatureDetector
        input_ports:
        - image
        output_ports:
        - features
        - servo_features

    A mark is recognised by hue, size and shape (see FeatureExtractor): a blob of
    its colour that is inside the image, not background-sized, and compact (a
    plane mark) or elongated (an edge); a mark not seen so is reported invalid.

    Input ``image`` (ImageRgba8U); outputs ``features`` (ImageFeatures: plane
    marks and rig edges) and ``servo_features`` (the point features the servo
    regulates, see ``servo_features``). The detection is computed when first
    evaluated and cached until the image changes, so all systems sampling at
    one instant share one detection, and the frames of one unchanged image (a
    camera held still) are detected once and only their noise is drawn anew.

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
        # One detection per image, shared by both outputs; the noise (a function of the
        # time) is drawn on it, so frames of one image (a camera held still) detect once.
        self._clean = self.DeclareCacheEntry(
            "noise_free_detection",
            ValueProducer(allocate=lambda: Value(empty), calc=self._calc_clean),
            prerequisites_of_calc={self._image.ticket()},
        )
        self._detection = self.DeclareCacheEntry(
            "detection",
            ValueProducer(allocate=lambda: Value(empty), calc=self._calc_detection),
            prerequisites_of_calc={self._clean.ticket(), self.time_ticket()} if self._noise > 0.0
            else {self._clean.ticket()},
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

    def _calc_clean(self, context, value) -> None:
        value.set_value(self._extractor.detect(np.asarray(self._image.Eval(context).data)))

    def _calc_detection(self, context, value) -> None:
        features = self._clean.Eval(context)
        if self._noise > 0.0:
            rng = np.random.default_rng([self._seed, int(round(context.get_time() * 1e6)) % (1 << 63)])
            features = add_feature_noise(features, self._noise, rng)
        value.set_value(features)
