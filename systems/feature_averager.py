"""FeatureAverager: the features averaged over the trailing frames in which they stood still.

Detector noise reaches the plan through H and H_inf (issue 3: 7.4 px median plan
error at 0.5 px noise). A plan is made with the arm at rest, where averaging K
frames divides that noise by sqrt(K); in motion the window shrinks to the current
frame, so nothing downstream lags.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer
from scipy.optimize import linear_sum_assignment

from .features import ImageFeatures, empty_features
from .immutable import replace
from uvs.systems.ports import TypedInputPort

__all__ = ["FeatureAveragerConfig", "FeatureAverager", "align_segments", "average_still_frames", "still_frames_noise_px"]


@dataclass(frozen=True)
class FeatureAveragerConfig:
    """Settings of the FeatureAverager.

    Attributes:
        max_frames: at most this many frames are averaged (1 disables it).
        still_rms_px: an older frame belongs to the window while the RMS distance
            of its valid points to the current frame's, beyond what the detector's
            noise accounts for (see ``average_still_frames``), is at most this:
            below the motion of one control period at the planner's speed (60-90 px/s
            at 20 Hz is 3-4.5 px). Two still frames with noise sigma per coordinate
            are 2 sigma apart (RMS, 2-D): at 1 px of noise that alone would be this
            threshold, and the window would keep breaking at rest.
    """

    max_frames: int = 10
    still_rms_px: float = 2.0

    def __post_init__(self) -> None:
        if int(self.max_frames) < 1:
            raise ValueError(f"max_frames: must be >= 1, got {self.max_frames!r}")
        if not (math.isfinite(self.still_rms_px) and self.still_rms_px > 0):
            raise ValueError(f"still_rms_px: must be positive, got {self.still_rms_px!r}")


def align_segments(reference: ImageFeatures, other: ImageFeatures) -> np.ndarray:
    """``other``'s segments reordered to correspond row by row to ``reference``'s.

    Segment identity is per direction only (see ImageFeatures): within each
    direction the rows, and the order of each segment's end points, are matched
    to the reference by least total end-point distance (an optimal assignment,
    :func:`scipy.optimize.linear_sum_assignment`, over each pair's cost with its
    end points in the better order). Where one frame sees fewer segments of a
    direction than the other, the assignment pairs as many as it can at the least
    total cost; a segment that is not valid, or not finite, takes no part.

    Returns:
        (M, 2, 2) segments: row r is ``other``'s segment matched to ``reference``'s
        row r, NaN where that row is not valid (or not finite) in ``reference`` or
        is left unmatched.
    """
    if other.num_segments != reference.num_segments:
        raise ValueError(f"the frames have {other.num_segments} and {reference.num_segments} segments")
    ref_segments = np.asarray(reference.segments, dtype=float)
    out = np.full_like(ref_segments, np.nan)
    other_segments = np.asarray(other.segments, dtype=float)
    ref_ok = np.asarray(reference.segment_valid, dtype=bool) & np.isfinite(ref_segments).all(axis=(1, 2))
    other_ok = np.asarray(other.segment_valid, dtype=bool) & np.isfinite(other_segments).all(axis=(1, 2))
    for d in np.unique(reference.segment_direction):
        rows = np.flatnonzero(reference.segment_direction == d)
        ref_rows = rows[ref_ok[rows]]
        cand = rows[other_ok[rows]]
        if not len(ref_rows) or not len(cand):
            continue
        a = ref_segments[ref_rows][:, None]  # (R, 1, 2, 2)
        b = other_segments[cand][None]  # (1, C, 2, 2)
        direct = np.sum((a - b) ** 2, axis=(2, 3))
        swapped = np.sum((a - b[:, :, ::-1]) ** 2, axis=(2, 3))
        i, j = linear_sum_assignment(np.minimum(direct, swapped))
        for r, c in zip(i, j):
            segment = other_segments[cand[c]]
            out[ref_rows[r]] = segment if direct[r, c] <= swapped[r, c] else segment[::-1]
    return out


# Median of a chi-square variable with one degree of freedom: median(d^2) = 0.4549 var(d).
_CHI2_1_MEDIAN = 0.45494


def still_frames_noise_px(frames: tuple[ImageFeatures, ...]) -> float:
    """The detector's noise per coordinate (px), estimated from consecutive frames.

    The second difference ``f_k - 2 f_k+1 + f_k+2`` of a point seen in three
    consecutive frames cancels a constant image velocity; its noise part has
    variance 6 sigma^2 for independent frame noise sigma. The median over the
    points and triples (robust to a frame where motion starts or stops, and to
    outliers) gives ``sigma^2 = median(d^2) / (6 * 0.4549)``. 0 with fewer than
    three frames or no point valid in three consecutive ones.
    """
    if len(frames) < 3 or any(f.num_points != frames[0].num_points for f in frames):
        return 0.0
    pts = np.stack([np.where(f.point_valid[:, None], f.points, np.nan) for f in frames])
    d = pts[:-2] - 2.0 * pts[1:-1] + pts[2:]
    d = d[np.isfinite(d)]
    if d.size == 0:
        return 0.0
    return float(np.sqrt(np.median(d**2) / (6.0 * _CHI2_1_MEDIAN)))


def _stood_still(a: ImageFeatures, b: ImageFeatures, noise_px: float, still_rms_px: float) -> bool:
    """Whether the points valid in both frames moved by at most ``still_rms_px`` (RMS),
    beyond what noise ``noise_px`` per coordinate explains.

    Noise alone puts two frames' points ``d^2 = 4 sigma^2`` apart on average (mean
    squared 2-D distance), with a spread of ``4 sigma^2 / sqrt(n)`` over n points;
    a frame stood still while ``d^2 <= still_rms_px^2 + 4 sigma^2 (1 + 3 / sqrt(n))``
    (three spreads: of 1000 still windows of ten frames of 8 points, 3 broke at
    1 px of noise and 63 at 2 px). Without noise that is ``d <= still_rms_px``.
    """
    both = a.point_valid & b.point_valid
    n = int(both.sum())
    if n == 0:
        return False
    d2 = float(np.mean(np.sum((a.points[both] - b.points[both]) ** 2, axis=1)))
    return d2 <= still_rms_px**2 + 4.0 * noise_px**2 * (1.0 + 3.0 / math.sqrt(n))


def average_still_frames(current: ImageFeatures, previous: tuple[ImageFeatures, ...], config: FeatureAveragerConfig
                         ) -> tuple[ImageFeatures, int]:
    """The current frame averaged with the trailing previous frames that stood still.

    An older frame stood still while its points' RMS distance to the current
    frame's, beyond what the detector's noise explains (sigma from
    :func:`still_frames_noise_px` over the candidate frames; see
    :func:`_stood_still`), is within ``config.still_rms_px``; the window ends at
    the first frame that moved. Under strong noise a frame that moved a little
    more than that may count as still: the noise hides it (at 1 px of noise, one
    frame of the planner's top speed, 3 px, is within the spread).

    Args:
        current: the newest frame.
        previous: older frames, newest first.
        config: window length and stillness threshold.

    Returns:
        (averaged features, number of frames averaged). Validity is the current
        frame's: a feature lost now stays lost; one lost in an older frame is
        averaged over the frames that saw it.
    """
    window = [current]
    candidates = tuple(previous[: config.max_frames - 1])
    noise = still_frames_noise_px((current,) + candidates)
    for frame in candidates:
        if frame.num_points != current.num_points or not _stood_still(frame, current, noise, config.still_rms_px):
            break
        window.append(frame)
    if len(window) == 1:
        return current, 1
    pts = np.stack([np.where(f.point_valid[:, None], f.points, np.nan) for f in window])
    segs = np.stack([current.segments] + [align_segments(current, f) for f in window[1:]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: features lost in every frame
        points = np.nanmean(pts, axis=0)
        segments = np.nanmean(segs, axis=0)
    averaged = replace(
        current,
        points=np.where(current.point_valid[:, None], points, np.nan),
        segments=np.where(current.segment_valid[:, None, None], segments, np.nan),
    )
    return averaged, len(window)


class FeatureAverager(LeafSystem):
    """Averages the features over the trailing frames in which they stood still.

    .. pydrake_system::

        name: FeatureAverager
        input_ports:
        - features
        output_ports:
        - averaged_features
        - num_frames

    Every ``period_s`` a periodic update samples the input frame (the last
    ``max_frames`` samples are kept in the Context); the output averages the
    latest sample with the older ones that stood still (see
    :func:`average_still_frames`), so in motion it is the latest sample, without
    lag. Before the first sample it passes the input through. ``num_frames``
    says how many frames the output averages.
    """

    def __init__(self, period_s: float, config: FeatureAveragerConfig | None = None,
                 features_model: ImageFeatures | None = None) -> None:
        """
        Args:
            period_s: the frame (control) period.
            config: window settings.
            features_model: an ImageFeatures with the right sizes (for the ports' model values).
        """
        super().__init__()
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be positive, got {period_s!r}")
        self._config = config or FeatureAveragerConfig()
        model = features_model or empty_features(0)
        self._input = TypedInputPort(self, "features", model)
        self._state = self.DeclareAbstractState(AbstractValue.Make(()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._store)
        # The input is a prerequisite only for the pass-through before the first sample.
        self._average = self.DeclareCacheEntry(
            "average",
            ValueProducer(allocate=lambda: AbstractValue.Make((model, 1)), calc=self._calc_average),
            prerequisites_of_calc={self._input.ticket(), self.abstract_state_ticket(self._state)},
        )
        deps = {self._average.ticket()}
        self.DeclareAbstractOutputPort("averaged_features", lambda: AbstractValue.Make(model),
                                       lambda c, out: out.set_value(self._average.Eval(c)[0]), deps)
        self.DeclareVectorOutputPort("num_frames", 1,
                                     lambda c, out: out.SetAtIndex(0, float(self._average.Eval(c)[1])), deps)

    @property
    def config(self) -> FeatureAveragerConfig:
        return self._config

    def _calc_average(self, context, value) -> None:
        frames = context.get_abstract_state(self._state).get_value()
        if not frames:
            value.set_value((self._input.Eval(context), 1))
            return
        value.set_value(average_still_frames(frames[0], tuple(frames[1:]), self._config))

    def _store(self, context, state) -> None:
        frames = (self._input.Eval(context),) + tuple(context.get_abstract_state(self._state).get_value())
        state.get_mutable_abstract_state(self._state).set_value(frames[: self._config.max_frames])
