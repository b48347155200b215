"""FeatureAverager: averaging at rest divides the detector noise, motion passes through unlagged."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator

from kinematic_world import KinematicWorld
from uvs.systems.feature_averager import (
    FeatureAverager,
    FeatureAveragerConfig,
    align_segments,
    average_still_frames,
    still_frames_noise_px,
)
from uvs.systems.features import ImageFeatures

CONFIG = FeatureAveragerConfig(max_frames=10, still_rms_px=2.0)


@pytest.fixture(scope="module")
def truth() -> ImageFeatures:
    world = KinematicWorld.of("case2")
    return world.features(world.desired_q)


def noisy(f: ImageFeatures, rng: np.random.Generator, sigma: float = 0.5, shift=(0.0, 0.0)) -> ImageFeatures:
    return replace(
        f,
        points=f.points + shift + rng.normal(scale=sigma, size=f.points.shape),
        segments=f.segments + shift + rng.normal(scale=sigma, size=f.segments.shape),
    )


def scrambled(f: ImageFeatures, rng: np.random.Generator) -> ImageFeatures:
    """The same frame with the rows of each direction permuted and end points reversed (a legal detection)."""
    segs = f.segments.copy()
    for d in np.unique(f.segment_direction):
        rows = np.flatnonzero(f.segment_direction == d)
        segs[rows] = segs[rng.permutation(rows)][:, ::-1]
    return replace(f, segments=segs)


def rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


def test_still_frames_average_the_noise_down_by_sqrt_k(truth):
    rng = np.random.default_rng(0)
    single, averaged = [], []
    for _ in range(40):
        frames = [scrambled(noisy(truth, rng), rng) if i else noisy(truth, rng) for i in range(10)]
        out, k = average_still_frames(frames[0], tuple(frames[1:]), CONFIG)
        assert k == 10
        single.append(rms(frames[0].points, truth.points))
        averaged.append(rms(out.points, truth.points))
        # The older frames' segments were scrambled: alignment makes them average anyway.
        assert rms(out.segments, truth.segments) < 0.5 * rms(frames[0].segments, truth.segments)
    assert np.median(averaged) < 0.45 * np.median(single)  # 1/sqrt(10) = 0.32


@pytest.mark.parametrize("sigma", [1.0, 1.5])
def test_still_frames_under_strong_noise_fill_the_window(truth, sigma):
    """Two still frames are 2 sigma apart (RMS, 2-D): at 1 px that is the stillness
    threshold itself, and the window broke at rest (measured: plans from 1-3 frames,
    H_inf 16 deg off on a 74 deg turn). The noise, estimated from the frames, is
    discounted: the whole window is averaged."""
    rng = np.random.default_rng(6)
    sizes, single, averaged = [], [], []
    for _ in range(40):
        frames = [noisy(truth, rng, sigma=sigma) for _ in range(10)]
        out, k = average_still_frames(frames[0], tuple(frames[1:]), CONFIG)
        sizes.append(k)
        single.append(rms(frames[0].points, truth.points))
        averaged.append(rms(out.points, truth.points))
    assert np.mean(np.array(sizes) == 10) >= 0.9 and min(sizes) >= 5, sizes
    assert np.median(averaged) < 0.45 * np.median(single)


@pytest.mark.parametrize("speed", [0.0, 3.0])
def test_the_noise_is_estimated_from_the_frames_at_rest_and_in_steady_motion(truth, speed):
    rng = np.random.default_rng(7)
    for sigma in (0.2, 0.5, 1.0):
        estimates = [still_frames_noise_px(tuple(noisy(truth, rng, sigma=sigma, shift=(speed * i, -0.5 * speed * i))
                                                 for i in range(10))) for _ in range(20)]
        assert np.median(estimates) == pytest.approx(sigma, rel=0.1), (sigma, estimates)
        assert np.all(np.abs(np.array(estimates) / sigma - 1.0) < 0.4), (sigma, estimates)
    assert still_frames_noise_px((truth, truth, truth)) == 0.0 and still_frames_noise_px((truth, truth)) == 0.0


def test_moving_features_pass_through_unlagged(truth):
    rng = np.random.default_rng(1)
    frames = [noisy(truth, rng, sigma=0.3, shift=(3.0 * i, 0.0)) for i in range(10)]  # 3 px per frame
    out, k = average_still_frames(frames[0], tuple(frames[1:]), CONFIG)
    assert k == 1
    np.testing.assert_array_equal(out.points, frames[0].points)


def test_under_strong_noise_motion_lags_by_one_frame_at_most(truth):
    """At 1 px of noise one frame of 3 px motion is within the noise's spread; two are not."""
    rng = np.random.default_rng(8)
    for _ in range(40):
        frames = [noisy(truth, rng, sigma=1.0, shift=(-3.0 * i, 0.0)) for i in range(10)]  # 3 px per frame
        _, k = average_still_frames(frames[0], tuple(frames[1:]), CONFIG)
        assert k <= 2


def test_the_window_stops_at_the_first_frame_that_moved(truth):
    rng = np.random.default_rng(2)
    still = [noisy(truth, rng) for _ in range(4)]
    before = [noisy(truth, rng, shift=(10.0, -5.0)) for _ in range(5)]
    _, k = average_still_frames(still[0], tuple(still[1:] + before), CONFIG)
    assert k == 4


def test_validity_is_the_current_frames(truth):
    rng = np.random.default_rng(3)
    frames = [noisy(truth, rng) for _ in range(6)]
    lost_now = replace(frames[0], points=np.where(np.arange(truth.num_points)[:, None] == 2, np.nan, frames[0].points),
                       point_valid=np.arange(truth.num_points) != 2)
    out, _ = average_still_frames(lost_now, tuple(frames[1:]), CONFIG)
    assert not out.point_valid[2] and np.all(np.isnan(out.points[2]))
    lost_before = replace(frames[3], points=np.where(np.arange(truth.num_points)[:, None] == 5, np.nan, frames[3].points),
                          point_valid=np.arange(truth.num_points) != 5)
    out, k = average_still_frames(frames[0], (frames[1], frames[2], lost_before, frames[4]), CONFIG)
    assert k == 5 and out.point_valid[5]
    np.testing.assert_allclose(out.points[5], np.mean([frames[i].points[5] for i in (0, 1, 2, 4)], axis=0))


def test_align_segments_undoes_a_scramble(truth):
    rng = np.random.default_rng(4)
    np.testing.assert_allclose(align_segments(truth, scrambled(truth, rng)), truth.segments)


def test_align_segments_puts_the_segments_of_a_frame_that_lost_one_on_their_own_rows(truth):
    """A frame that lost the first edge of each direction (and detected the rest in another
    order, end points reversed): each edge it saw lands on its own row, the lost one is NaN."""
    rng = np.random.default_rng(5)
    lost = np.zeros(truth.num_segments, dtype=bool)
    for d in np.unique(truth.segment_direction):
        rows = np.flatnonzero(truth.segment_direction == d)
        if len(rows) >= 2:
            lost[rows[0]] = True
    assert lost.any()  # the rig has directions with several edges
    other = scrambled(noisy(truth, rng, sigma=0.2), rng)
    # The frame's own rows of a direction are interchangeable: lose whichever row holds the true first edge.
    held = align_segments(truth, other)
    segments, valid = other.segments.copy(), other.segment_valid.copy()
    for r in np.flatnonzero(lost):
        j = int(np.argmin(np.sum((other.segments - held[r]) ** 2, axis=(1, 2))))
        segments[j], valid[j] = np.nan, False
    out = align_segments(truth, replace(other, segments=segments, segment_valid=valid))
    assert np.all(np.isnan(out[lost]))
    assert rms(out[~lost].reshape(-1, 2), truth.segments[~lost].reshape(-1, 2)) < 0.5


def test_align_segments_matches_a_reference_that_lacks_an_edge_and_ignores_non_finite_ones(truth):
    """The reference lost the second edge of each direction: the other frame's edges land on
    the reference's remaining rows, the lost row is NaN; a valid but non-finite segment in the
    other frame is no candidate (no error)."""
    rng = np.random.default_rng(6)
    lost = np.zeros(truth.num_segments, dtype=bool)
    for d in np.unique(truth.segment_direction):
        lost[np.flatnonzero(truth.segment_direction == d)[1]] = True
    reference = replace(truth, segments=np.where(lost[:, None, None], np.nan, truth.segments), segment_valid=~lost)
    other = scrambled(noisy(truth, rng, sigma=0.2), rng)
    out = align_segments(reference, other)
    assert np.all(np.isnan(out[lost]))
    assert rms(out[~lost].reshape(-1, 2), truth.segments[~lost].reshape(-1, 2)) < 0.5
    broken = other.segments.copy()
    broken[0, 0, 0] = np.nan  # valid, but not finite
    out = align_segments(truth, replace(other, segments=broken))
    assert np.isfinite(out).all(axis=(1, 2)).sum() == truth.num_segments - 1


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="max_frames"):
        FeatureAveragerConfig(max_frames=0)
    with pytest.raises(ValueError, match="still_rms_px"):
        FeatureAveragerConfig(still_rms_px=-1.0)


def test_the_system_fills_its_window_at_rest_and_empties_it_in_motion(truth):
    period = 0.05
    system = FeatureAverager(period, CONFIG, truth)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    port = system.get_input_port()
    rng = np.random.default_rng(5)
    counts = []
    for i in range(14):
        shift = (0.0, 0.0) if i < 12 else (4.0 * (i - 11), 0.0)  # at rest, then moving
        port.FixValue(context, AbstractValue.Make(noisy(truth, rng, shift=shift)))
        simulator.AdvanceTo(i * period + period / 2)
        counts.append(int(system.GetOutputPort("num_frames").Eval(context)[0]))
    assert counts[0] == 1 and counts[9:12] == [10, 10, 10]
    assert counts[12] == 1 and counts[13] == 1
