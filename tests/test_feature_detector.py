"""FeatureDetector against ground truth.

Rendered images: the detected centres are compared with a numpy pinhole
projection of the mark centres at the true camera pose (issue 2: <= 0.3 px RMS
and <= 1 px max at 640x480 over several poses), the edge lines with the
projected bar axes. Synthetic images: marks drawn with known sub-pixel geometry
by supersampled coverage, so the exact answer is known.

Identity of edges: an edge's row says which 3-D direction it follows; the two
edges of one direction share a colour, so which of them lands in which of the
direction's rows (and the order of a segment's end points) is not defined.
The tests compare edges per direction accordingly.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import ImageRgba8U

from uvs.diagrams.arm_kinematics import UnreachablePoseError
from uvs.diagrams.scenario import load_scenario
from uvs.diagrams.simulation import ArmCameraSimulation, build_simulation
from uvs.diagrams.views import ground_truth_features, view_report
from uvs.models.target_model import TargetModel, load_target_model
from uvs.systems.feature_detector import DetectorConfig, FeatureDetector, FeatureExtractor, add_feature_noise

SIZE = (640, 480)
GREY = np.array([0.5, 0.5, 0.5])


# ------------------------------------------------------------------ ground truth


def project(K: np.ndarray, X_WC: np.ndarray, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_C = (np.asarray(p_W) - X_WC[:3, 3]) @ X_WC[:3, :3]
    return (p_C[..., :2] / p_C[..., 2:3]) * np.diag(K)[:2] + K[:2, 2], p_C[..., 2]


def rim(centre: np.ndarray, normal: np.ndarray, radius: float, count: int = 90) -> np.ndarray:
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    t = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return centre + radius * (np.outer(np.cos(t), a) + np.outer(np.sin(t), b))


def mark_margins(K, X_WC, X_WT, target: TargetModel, size=SIZE) -> dict[str, float]:
    """Distance (px) of each mark's outline to the image border; negative when cut."""
    out = {}
    outlines = {m.name: rim(m.p_TM, np.array([0.0, 0.0, 1.0]), m.radius_m) for m in target.plane_marks}
    for e in target.edge_marks:
        outlines[e.name] = np.vstack([rim(e.p_TA, e.direction_T, e.radius_m), rim(e.p_TB, e.direction_T, e.radius_m)])
    for name, p_T in outlines.items():
        uv, _ = project(K, X_WC, p_T @ X_WT[:3, :3].T + X_WT[:3, 3])
        out[name] = float(min(uv[:, 0].min(), size[0] - uv[:, 0].max(), uv[:, 1].min(), size[1] - uv[:, 1].max()))
    return out


class View:
    """One rendered frame and the truth about it."""

    def __init__(self, name: str, sim: ArmCameraSimulation, q: np.ndarray) -> None:
        context = sim.diagram.CreateDefaultContext()
        sim.set_arm_positions(context, q)
        self.name = name
        self.image = np.asarray(sim.diagram.GetOutputPort("color_image").Eval(context).data).copy()
        self.X_WC = sim.diagram.GetOutputPort("X_WC").Eval(context)
        scenario, target = sim.scenario, sim.target
        K, X_WC, X_WT = scenario.camera.intrinsics(), self.X_WC.GetAsMatrix4(), scenario.X_WT().GetAsMatrix4()
        self.points, _ = project(K, X_WC, target.plane_points_T() @ X_WT[:3, :3].T + X_WT[:3, 3])
        ends_T = target.edge_endpoints_T()
        self.segments, depth = project(K, X_WC, ends_T @ X_WT[:3, :3].T + X_WT[:3, 3])
        self.bar_radius_px = K[0, 0] * np.array([e.radius_m for e in target.edge_marks]) / depth.min(axis=1)
        self.directions = target.segment_directions()
        self.margins = mark_margins(K, X_WC, X_WT, target)
        # The simulator-side truth (views.py) agrees with this independent projection.
        gt = ground_truth_features(K, self.X_WC, scenario.X_WT(), target, SIZE)
        np.testing.assert_allclose(gt.points, self.points, atol=1e-9)
        np.testing.assert_allclose(gt.segments, self.segments, atol=1e-9)


@pytest.fixture(scope="module")
def sims() -> dict[str, ArmCameraSimulation]:
    return {name: build_simulation(load_scenario(name)) for name in ("case1", "case2")}


@pytest.fixture(scope="module")
def extractor(sims) -> FeatureExtractor:
    return FeatureExtractor(sims["case1"].target.appearance(), SIZE)


def random_offsets(rng: np.random.Generator, max_m: float, max_deg: float):
    while True:
        axis = rng.normal(size=3)
        t = rng.normal(size=3)
        yield RigidTransform(
            RotationMatrix(AngleAxis(np.radians(rng.uniform(0.0, max_deg)), axis / np.linalg.norm(axis))),
            t / np.linalg.norm(t) * rng.uniform(0.0, max_m),
        )


@pytest.fixture(scope="module")
def case_views(sims) -> list[View]:
    return [
        View("case1 desired", sims["case1"], sims["case1"].desired_positions()),
        View("case1 start", sims["case1"], sims["case1"].start_positions()),
        View("case2 desired", sims["case2"], sims["case2"].desired_positions()),
        View("case2 start", sims["case2"], sims["case2"].start_positions()),
    ]


@pytest.fixture(scope="module")
def perturbed_views(sims) -> list[View]:
    """Random tool poses within 15 cm / 20 deg of the desired one, every mark >= 10 px inside."""
    sim = sims["case1"]
    scenario, K = sim.scenario, sim.scenario.camera.intrinsics()
    views = []
    for dX in random_offsets(np.random.default_rng(2024), 0.15, 20.0):
        X_WF = scenario.X_WF_desired() @ dX
        report = view_report("p", K, SIZE, X_WF @ scenario.X_FC(), scenario.X_WT(), sim.target, margin_px=10.0)
        if report.out_of_view:
            continue
        try:
            q = sim.solve_tool_ik(X_WF, sim.desired_positions())
        except UnreachablePoseError:
            continue
        views.append(View(f"perturbed {len(views)}", sim, q))
        if len(views) == 8:
            return views


def point_errors(extractor: FeatureExtractor, views: list[View]) -> np.ndarray:
    errors = []
    for view in views:
        f = extractor.detect(view.image)
        assert f.point_valid.all() and f.segment_valid.all(), view.name
        errors.append(np.linalg.norm(f.points - view.points, axis=1))
    return np.array(errors)


def match_edges(f, view: View) -> list[tuple[int, int, float, float]]:
    """(detected row, true edge, max distance of the true end points to the line, end point error)."""
    out = []
    for d in np.unique(view.directions):
        rows = [j for j in np.flatnonzero(view.directions == d) if f.segment_valid[j]]
        truth = list(np.flatnonzero(view.directions == d))
        best = None
        for perm in itertools.permutations(truth, len(rows)):
            pairs = []
            for j, i in zip(rows, perm):
                a, b = f.segments[j]
                n = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a)
                perp = float(np.abs((view.segments[i] - a) @ n).max())
                ends = float(min(np.linalg.norm(f.segments[j] - view.segments[i], axis=1).max(),
                                 np.linalg.norm(f.segments[j][::-1] - view.segments[i], axis=1).max()))
                pairs.append((j, i, perp, ends))
            if best is None or sum(p[2] for p in pairs) < sum(p[2] for p in best):
                best = pairs
        out.extend(best or [])
    return out


# --------------------------------------------------------------- rendered images


def test_point_centres_match_the_projection_at_the_case_views(extractor, case_views) -> None:
    err = point_errors(extractor, case_views)
    rms, worst = float(np.sqrt(np.mean(err**2))), float(err.max())
    print(f"\ncase views (desired/start of case1, case2): point error RMS {rms:.3f} px, max {worst:.3f} px")
    for view, e in zip(case_views, err):
        print(f"  {view.name:>14}: RMS {np.sqrt(np.mean(e ** 2)):.3f} px, max {e.max():.3f} px")
    assert rms <= 0.3 and worst <= 1.0


def test_point_centres_match_the_projection_at_perturbed_poses(extractor, perturbed_views) -> None:
    assert len(perturbed_views) == 8
    err = point_errors(extractor, perturbed_views)
    rms, worst = float(np.sqrt(np.mean(err**2))), float(err.max())
    margin = min(min(v.margins.values()) for v in perturbed_views)
    print(f"\n8 perturbed poses (<= 15 cm, 20 deg; margin >= {margin:.0f} px): RMS {rms:.3f} px, max {worst:.3f} px")
    assert rms <= 0.3 and worst <= 1.0


def test_edges_lie_on_the_projected_bar_axes(extractor, case_views, perturbed_views) -> None:
    perps, ends = [], []
    for view in case_views + perturbed_views:
        f = extractor.detect(view.image)
        matches = match_edges(f, view)
        assert len(matches) == f.num_segments, view.name
        # Each true edge is matched once.
        assert sorted(i for _, i, _, _ in matches) == list(range(f.num_segments)), view.name
        for j, i, perp, end in matches:
            perps.append(perp)
            ends.append(end)
            # The visible bar reaches past its axis end points by at most its radius (the caps);
            # the half-length from the blob's spread adds up to 0.6 px for the 14 mm bars
            # (measured: 2.40 px for a 1.83 px radius, 41 px long bar).
            assert end <= view.bar_radius_px[i] + 0.6, (view.name, j, i, end, view.bar_radius_px[i])
        assert f.segment_direction.tolist() == view.directions.tolist()
    print(f"\nedges: true axis end points off the detected line max {max(perps):.3f} px, "
          f"end point error max {max(ends):.3f} px")
    assert max(perps) <= 0.5


def test_marks_leaving_the_image_are_reported_invalid_not_dropped(sims, extractor) -> None:
    sim = sims["case1"]
    scenario, K = sim.scenario, sim.scenario.camera.intrinsics()
    X_WT = scenario.X_WT().GetAsMatrix4()
    # Slide the camera until the target is cut by the image border, with no mark
    # ambiguously close to it (-1.5 .. 2.5 px: partly cut by less than a pixel).
    rng = np.random.default_rng(5)
    for dX in random_offsets(rng, 0.25, 15.0):
        X_WF = scenario.X_WF_desired() @ dX
        margins = mark_margins(K, (X_WF @ scenario.X_FC()).GetAsMatrix4(), X_WT, sim.target)
        out = [n for n, m in margins.items() if m < -1.5]
        ambiguous = [n for n, m in margins.items() if -1.5 <= m <= 2.5]
        points_out = [n for n in out if n.startswith("dot_")]
        if ambiguous or not points_out or len(points_out) > 5 or len(out) == len(margins):
            continue
        try:
            view = View("cut", sim, sim.solve_tool_ik(X_WF, sim.desired_positions()))
            break
        except UnreachablePoseError:
            continue
    f = extractor.detect(view.image)
    print(f"\ncut view: marks out {out}")
    assert f.points.shape == (8, 2) and f.segments.shape == (12, 2, 2)
    expected_invalid = sorted(int(n.split("_")[1]) for n in points_out)
    assert np.flatnonzero(~f.point_valid).tolist() == expected_invalid
    assert np.all(np.isnan(f.points[~f.point_valid]))
    err = np.linalg.norm(f.points[f.point_valid] - view.points[f.point_valid], axis=1)
    assert err.max() <= 1.0
    # Edges: per direction, as many valid rows as edges wholly inside the image.
    for d in range(6):
        inside = sum(view.margins[f"edge_{d}_{j}"] > 2.5 for j in range(2))
        assert int(f.segment_valid[f.segment_direction == d].sum()) == inside, d
    assert np.all(np.isnan(f.segments[~f.segment_valid]))


# --------------------------------------------------------------- synthetic images


def supersampled_coverage(inside, box: tuple[float, float, float, float], size=SIZE, ss: int = 16) -> np.ndarray:
    """Fraction of each pixel (i, j), covering [i, i+1) x [j, j+1), where inside(u, v) holds.

    Only pixels meeting ``box`` = (u0, v0, u1, v1) are sampled (the shape lies in it).
    """
    w, h = size
    i0, j0 = max(0, int(np.floor(box[0])) - 1), max(0, int(np.floor(box[1])) - 1)
    i1, j1 = min(w, int(np.ceil(box[2])) + 1), min(h, int(np.ceil(box[3])) + 1)
    offsets = (np.arange(ss) + 0.5) / ss
    cover = np.zeros((h, w))
    if i1 <= i0 or j1 <= j0:
        return cover
    u = (np.arange(i0, i1)[:, None] + offsets[None, :]).ravel()
    v = (np.arange(j0, j1)[:, None] + offsets[None, :]).ravel()
    hits = inside(u[None, :], v[:, None]).astype(float)  # (rows of samples, cols of samples)
    cover[j0:j1, i0:i1] = hits.reshape(j1 - j0, ss, i1 - i0, ss).mean(axis=(1, 3))
    return cover


def paint(image: np.ndarray, coverage: np.ndarray, rgb) -> None:
    image[...] = image * (1.0 - coverage[..., None]) + np.asarray(rgb[:3])[None, None, :] * coverage[..., None]


def disc(cu: float, cv: float, r: float):
    """(inside test, bounding box) of a disc."""
    return (lambda u, v: (u - cu) ** 2 + (v - cv) ** 2 <= r * r), (cu - r, cv - r, cu + r, cv + r)


def to_uint8(image: np.ndarray) -> np.ndarray:
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


@pytest.fixture(scope="module")
def target() -> TargetModel:
    return load_target_model()


def grey_image() -> np.ndarray:
    return np.tile(GREY, (SIZE[1], SIZE[0], 1))


def test_a_grey_image_has_no_valid_features(extractor) -> None:
    for value in (0, 128, 255):
        f = extractor.detect(np.full((480, 640, 3), value, dtype=np.uint8))
        assert not f.point_valid.any() and not f.segment_valid.any()
        assert f.points.shape == (8, 2) and f.segments.shape == (12, 2, 2)
        assert np.all(np.isnan(f.points)) and np.all(np.isnan(f.segments))


def plane_law_radius(centres: np.ndarray) -> np.ndarray:
    """Radii (4.6-9 px over the image) of equal discs on a slanted plane: the cube root of
    the imaged area affine in the image position, as a plane's homography makes it."""
    w = 1.0 + 0.0008 * (centres[:, 0] - 320.0) - 0.0005 * (centres[:, 1] - 240.0)
    return 6.5 * w**1.5


def test_discs_with_known_subpixel_centres_are_found_to_5_hundredths(extractor, target) -> None:
    rng = np.random.default_rng(17)
    image = grey_image()
    centres = np.column_stack([60.0 + 70.0 * np.arange(8) + rng.uniform(0, 1, 8), rng.uniform(100.0, 380.0, 8)])
    for mark, (cu, cv), r in zip(target.plane_marks, centres, plane_law_radius(centres)):
        paint(image, supersampled_coverage(*disc(cu, cv, r)), mark.rgba)
    f = extractor.detect(to_uint8(image))
    assert f.point_valid.all()
    err = np.linalg.norm(f.points - centres, axis=1)
    assert err.max() < 0.05, err
    assert not f.segment_valid.any()


def test_a_dim_disc_on_a_bright_plate_is_found_too(extractor, target) -> None:
    # Shading scales the whole image: the hue (and so the identity) survives.
    image = np.tile([0.8, 0.8, 0.8], (480, 640, 1))
    paint(image, supersampled_coverage(*disc(200.37, 150.81, 6.0)), np.asarray(target.plane_marks[4].rgba[:3]))
    f = extractor.detect(to_uint8(image * 0.6))
    assert f.point_valid.tolist() == [i == 4 for i in range(8)]
    assert np.linalg.norm(f.points[4] - [200.37, 150.81]) < 0.05


def test_a_disc_cut_by_the_border_is_invalid(extractor, target) -> None:
    image = grey_image()
    paint(image, supersampled_coverage(*disc(-2.3, 200.6, 7.0)), target.plane_marks[2].rgba)  # cut on the left
    paint(image, supersampled_coverage(*disc(300.4, 478.5, 7.0)), target.plane_marks[5].rgba)  # cut at the bottom
    paint(image, supersampled_coverage(*disc(9.5, 300.2, 7.0)), target.plane_marks[6].rgba)  # 2.5 px inside: fine
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(f.point_valid).tolist() == [6]
    assert np.linalg.norm(f.points[6] - [9.5, 300.2]) < 0.05


def test_two_blobs_of_one_point_colour_make_that_point_invalid(extractor, target) -> None:
    image = grey_image()
    paint(image, supersampled_coverage(*disc(100.2, 100.7, 6.0)), target.plane_marks[3].rgba)
    paint(image, supersampled_coverage(*disc(300.6, 250.1, 6.0)), target.plane_marks[3].rgba)
    paint(image, supersampled_coverage(*disc(500.5, 300.5, 6.0)), target.plane_marks[0].rgba)
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(f.point_valid).tolist() == [0]
    assert np.all(np.isnan(f.points[3]))


def test_a_speck_of_a_point_colour_does_not_hide_the_mark(extractor, target) -> None:
    # Documented rule: only a second blob of >= 10 % of the first makes the identity ambiguous.
    image = grey_image()
    paint(image, supersampled_coverage(*disc(100.2, 100.7, 8.0)), target.plane_marks[3].rgba)
    speck = lambda u, v: (u >= 300) & (u < 302) & (v >= 250) & (v < 252)  # noqa: E731
    paint(image, supersampled_coverage(speck, (300, 250, 302, 252)), target.plane_marks[3].rgba)
    f = extractor.detect(to_uint8(image))
    assert f.point_valid[3] and np.linalg.norm(f.points[3] - [100.2, 100.7]) < 0.05


def test_a_partly_hidden_disc_is_no_candidate(extractor, target) -> None:
    # A disc with a bite out of it (solidity well under min_point_solidity): not a whole mark.
    image = grey_image()
    whole, box = disc(200.4, 200.6, 9.0)
    bite, _ = disc(207.0, 200.6, 6.0)
    paint(image, supersampled_coverage(lambda u, v: whole(u, v) & ~bite(u, v), box), target.plane_marks[1].rgba)
    paint(image, supersampled_coverage(*disc(400.3, 300.8, 7.0)), target.plane_marks[2].rgba)
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(f.point_valid).tolist() == [2]


@pytest.mark.parametrize("hidden", [[5], [1, 6]])
def test_a_disc_partly_hidden_behind_a_straight_edge_is_invalid(extractor, target, hidden) -> None:
    # A straight occluder leaves the blob convex (the shape test passes it) and moves its
    # centre: the area the other marks predict at its place gives it away.
    rng = np.random.default_rng(5 + len(hidden))
    centres = np.column_stack([60.0 + 70.0 * np.arange(8) + rng.uniform(0, 1, 8), rng.uniform(100.0, 380.0, 8)])
    radii = plane_law_radius(centres)
    image = grey_image()
    for i, (mark, (cu, cv), r) in enumerate(zip(target.plane_marks, centres, radii)):
        inside, box = disc(cu, cv, r)
        if i in hidden:  # 18 % of the disc behind an edge at 0.52 r from its centre
            inside = (lambda f, cu: lambda u, v: f(u, v) & (u < cu + 0.52 * r))(inside, cu)
        paint(image, supersampled_coverage(inside, box), mark.rgba)
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(~f.point_valid).tolist() == hidden
    assert np.all(np.isnan(f.points[hidden]))
    assert np.linalg.norm(f.points[f.point_valid] - centres[f.point_valid], axis=1).max() < 0.05
    # Without the test the hidden discs pass, their centres off by more than a pixel's tenth of the radius.
    blind = FeatureExtractor(target.appearance(), SIZE, DetectorConfig(min_area_ratio=0.0)).detect(to_uint8(image))
    assert blind.point_valid.all()
    assert np.all(np.linalg.norm(blind.points[hidden] - centres[hidden], axis=1) > 0.1 * radii[hidden])


def test_partly_hidden_marks_follow_the_area_law_of_a_plane(target) -> None:
    """Property, on the target's layout seen from random poses by random cameras (areas
    within 1 %, as rendered): whole marks are never flagged; one mark 15 % smaller (two
    with all 8 seen) is flagged, and only it; fewer than 6 marks are not judged."""
    from uvs.systems.feature_detector import MIN_MARKS_FOR_AREA_TEST, partly_hidden_marks

    rng = np.random.default_rng(11)
    layout = target.plane_points_T()[:, :2]
    radius = target.plane_marks[0].radius_m
    tried = 0
    while tried < 300:
        f = rng.uniform(240.0, 340.0)
        K = np.array([[f, 0.0, 320.0], [0.0, f, 240.0], [0.0, 0.0, 1.0]])
        tilt = RotationMatrix(AngleAxis(np.radians(rng.uniform(0.0, 60.0)), [np.cos(a := rng.uniform(0, 6.3)), np.sin(a), 0.0]))
        R = (tilt @ RotationMatrix.MakeZRotation(rng.uniform(-np.pi, np.pi))).matrix()
        H = K @ np.column_stack([R[:, 0], R[:, 1], [*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.4, 1.5)]])
        w = np.column_stack([layout, np.ones(len(layout))]) @ H.T
        points = w[:, :2] / w[:, 2:]
        if np.any(w[:, 2] <= 0.0) or np.any(points < 10.0) or np.any(points > [630.0, 470.0]):
            continue
        tried += 1
        # The imaged area of a small disc: its area times |det dH/dX| = |det H| / w^3.
        areas = np.pi * radius**2 * abs(np.linalg.det(H)) / w[:, 2] ** 3 * rng.uniform(0.99, 1.01, len(w))
        seen = np.zeros(len(w), bool)
        seen[rng.choice(len(w), size=int(rng.integers(MIN_MARKS_FOR_AREA_TEST, len(w) + 1)), replace=False)] = True
        assert not partly_hidden_marks(points, seen, areas, 0.9).any(), tried
        shrunk = np.sort(rng.choice(np.flatnonzero(seen), size=2 if seen.all() else 1, replace=False))
        cut = areas.copy()
        cut[shrunk] *= 0.85
        assert np.flatnonzero(partly_hidden_marks(points, seen, cut, 0.9)).tolist() == shrunk.tolist(), tried
        assert not partly_hidden_marks(points, seen, cut, 0.0).any()
        few = seen & (np.cumsum(seen) < MIN_MARKS_FOR_AREA_TEST)
        assert not partly_hidden_marks(points, few, cut, 0.9).any()


def test_a_region_of_a_mark_colour_touching_the_border_does_not_hide_the_mark(extractor, target) -> None:
    # A backdrop of exactly a plane mark's and a bar's colours, each reaching the image border,
    # far larger than the marks: neither a mark nor a rival of one.
    image = grey_image()
    image[:, :150] = target.plane_marks[5].rgba[:3]
    image[400:, 300:] = target.edge_marks[4].rgba[:3]
    paint(image, supersampled_coverage(*disc(320.3, 200.7, 7.0)), target.plane_marks[5].rgba)
    paint(image, supersampled_coverage(*bar(450.6, 250.2, 0.7, 22.0, 3.0)), target.edge_marks[4].rgba)
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(f.point_valid).tolist() == [5]
    assert np.linalg.norm(f.points[5] - [320.3, 200.7]) < 0.05
    assert np.flatnonzero(f.segment_valid).tolist() == [4]
    truth = bar_ends(450.6, 250.2, 0.7, 22.0)
    assert min(np.abs(f.segments[4] - truth).max(), np.abs(f.segments[4][::-1] - truth).max()) < 0.3


def test_a_huge_blob_of_a_mark_colour_inside_the_image_is_no_mark(extractor, target) -> None:
    # 200 x 150 px (10 % of the image, over max_area_fraction), compact and wholly inside.
    image = grey_image()
    image[250:400, 50:250] = target.plane_marks[3].rgba[:3]
    paint(image, supersampled_coverage(*disc(450.2, 120.9, 6.0)), target.plane_marks[3].rgba)
    f = extractor.detect(to_uint8(image))
    assert np.flatnonzero(f.point_valid).tolist() == [3]
    assert np.linalg.norm(f.points[3] - [450.2, 120.9]) < 0.05


def test_a_point_is_picked_by_shape_not_by_area(extractor, target) -> None:
    # A long thin bar of a point's colour, larger than the disc, is no disc: the disc is the mark.
    image = grey_image()
    paint(image, supersampled_coverage(*bar(200.0, 300.0, 0.3, 60.0, 4.0)), target.plane_marks[6].rgba)
    paint(image, supersampled_coverage(*disc(450.7, 200.1, 5.0)), target.plane_marks[6].rgba)
    f = extractor.detect(to_uint8(image))
    assert f.point_valid.tolist() == [i == 6 for i in range(8)]
    assert np.linalg.norm(f.points[6] - [450.7, 200.1]) < 0.05
    # The bar alone is no point either.
    image = grey_image()
    paint(image, supersampled_coverage(*bar(200.0, 300.0, 0.3, 60.0, 4.0)), target.plane_marks[6].rgba)
    assert not extractor.detect(to_uint8(image)).point_valid.any()


def test_a_pale_background_of_a_mark_hue_is_not_that_mark_colour(extractor, target) -> None:
    # RenderEngineVtk's default clear colour (204, 229, 255): 6.6 deg in hue from dot_5, and chroma
    # above min_chroma, but pale (chroma 0.14 of its brightness, the marks 0.55 or more).
    background = np.array([204, 229, 255]) / 255.0
    image = np.tile(background, (SIZE[1], SIZE[0], 1))
    plate = lambda u, v: (u >= 100) & (u < 540) & (v >= 40) & (v < 440)  # noqa: E731
    paint(image, supersampled_coverage(plate, (100, 40, 540, 440)), [0.8, 0.8, 0.8])
    centres = np.array([[160.4 + 45.0 * i, 120.3 + 30.0 * i] for i in range(8)])
    for mark, (cu, cv) in zip(target.plane_marks, centres):
        paint(image, supersampled_coverage(*disc(cu, cv, 6.0)), mark.rgba)
    f = extractor.detect(to_uint8(image))
    assert f.point_valid.all()
    assert np.linalg.norm(f.points - centres, axis=1).max() < 0.05


def bar(cu: float, cv: float, angle: float, half: float, width: float):
    """(inside test, bounding box) of a bar: a rectangle of half-length ``half`` along ``angle``."""
    axis = np.array([np.cos(angle), np.sin(angle)])
    normal = np.array([-axis[1], axis[0]])

    def inside(u, v):
        du, dv = u - cu, v - cv
        along, across = du * axis[0] + dv * axis[1], du * normal[0] + dv * normal[1]
        return (np.abs(along) <= half) & (np.abs(across) <= width / 2)

    reach = half + width
    return inside, (cu - reach, cv - reach, cu + reach, cv + reach)


def bar_ends(cu: float, cv: float, angle: float, half: float) -> np.ndarray:
    axis = np.array([np.cos(angle), np.sin(angle)])
    return np.array([[cu, cv] - half * axis, [cu, cv] + half * axis])


def test_bars_are_found_on_their_axes(extractor, target) -> None:
    # The two parallel bars of direction 1 (each with its own colour), drawn as thin rectangles.
    image = grey_image()
    truth = []
    for mark, (cu, cv), angle, half, width in (
        (target.edge_marks[2], (200.3, 150.6), 0.4, 20.0, 3.0),
        (target.edge_marks[3], (380.7, 320.2), 0.4, 24.0, 3.5),
    ):
        paint(image, supersampled_coverage(*bar(cu, cv, angle, half, width)), mark.rgba)
        truth.append(bar_ends(cu, cv, angle, half))
    f = extractor.detect(to_uint8(image))
    rows = np.flatnonzero(f.segment_valid).tolist()
    assert rows == [2, 3] and f.segment_direction[2] == f.segment_direction[3] == 1
    for seg in f.segments[rows]:
        # Match the row to its bar (rows within a direction are not ordered).
        errs = [min(np.abs(seg - t).max(), np.abs(seg[::-1] - t).max()) for t in truth]
        assert min(errs) < 0.3, errs
    assert not f.point_valid.any()


def test_a_wrong_image_size_is_refused_naming_both_sizes(extractor) -> None:
    with pytest.raises(ValueError, match=r"640x480.*641x480"):
        extractor.detect(np.zeros((480, 641, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"\(480, 640\)"):
        extractor.detect(np.zeros((480, 640), dtype=np.uint8))


def test_colour_rules_are_enforced_on_the_appearance(target) -> None:
    with pytest.raises(ValueError, match="hue"):
        FeatureExtractor(target.appearance(), SIZE, DetectorConfig(hue_tolerance_deg=15.0))
    twin = list(target.appearance())
    twin[1] = type(twin[1])("point", 1, -1, twin[0].rgba)
    with pytest.raises(ValueError, match="share colour"):
        FeatureExtractor(tuple(twin), SIZE)
    for bad in (dict(min_saturation=0.9), dict(max_area_fraction=0.0), dict(max_point_elongation=0.5)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FeatureExtractor(target.appearance(), SIZE, DetectorConfig(**bad))


# ---------------------------------------------------------------------- noise


def as_drake_image(rgba: np.ndarray) -> ImageRgba8U:
    image = ImageRgba8U(rgba.shape[1], rgba.shape[0])
    image.mutable_data[:] = rgba
    return image


def detector_output(detector: FeatureDetector, image: ImageRgba8U, t: float):
    context = detector.CreateDefaultContext()
    detector.get_input_port(0).FixValue(context, image)
    context.SetTime(t)
    return detector.get_output_port(0).Eval(context)


def test_noise_has_the_configured_standard_deviation(case_views, target) -> None:
    view = case_views[0]
    image = as_drake_image(view.image)
    clean = FeatureExtractor(target.appearance(), SIZE).detect(view.image)
    detector = FeatureDetector(target.appearance(), SIZE, noise_px=0.5, seed=7)
    detections = []
    detect = detector.extractor.detect
    detector.extractor.detect = lambda rgb: detections.append(1) or detect(rgb)
    context = detector.CreateDefaultContext()
    detector.get_input_port(0).FixValue(context, image)
    frames = 100
    points, segments = [], []
    for k in range(frames):
        context.SetTime(0.05 * k)
        f = detector.get_output_port(0).Eval(context)
        points.append(f.points - clean.points)
        segments.append(f.segments - clean.segments)
    # One image held still: detected once, only the noise drawn for each frame's time.
    assert len(detections) == 1
    detector.get_input_port(0).FixValue(context, as_drake_image(case_views[1].image))
    moved = detector.get_output_port(0).Eval(context)
    assert len(detections) == 2 and np.nanmax(np.abs(moved.points - clean.points)) > 5.0
    points, segments = np.array(points), np.array(segments)
    # Per feature: a point's two coordinates, a segment's four, over the frames.
    point_std = points.reshape(frames, 8, 2).transpose(1, 0, 2).reshape(8, -1).std(axis=1)
    segment_std = segments.reshape(frames, 12, 4).transpose(1, 0, 2).reshape(12, -1).std(axis=1)
    print(f"\nnoise 0.5 px over {frames} frames: per-point std {point_std.min():.3f}..{point_std.max():.3f}, "
          f"per-segment std {segment_std.min():.3f}..{segment_std.max():.3f} px")
    assert np.all(np.abs(point_std - 0.5) < 0.1) and np.all(np.abs(segment_std - 0.5) < 0.1)
    pooled = np.concatenate([points.ravel(), segments.ravel()])
    assert abs(pooled.std() - 0.5) < 0.025 and abs(pooled.mean()) < 0.025


def test_noise_is_reproducible_for_a_seed_and_time_and_differs_otherwise(case_views, target) -> None:
    image = as_drake_image(case_views[0].image)
    make = lambda seed: FeatureDetector(target.appearance(), SIZE, noise_px=0.5, seed=seed)  # noqa: E731
    a, b, c = make(3), make(3), make(4)
    f1, f2 = detector_output(a, image, 0.25), detector_output(b, image, 0.25)
    np.testing.assert_array_equal(f1.points, f2.points)
    np.testing.assert_array_equal(f1.segments, f2.segments)
    assert np.all(f1.points != detector_output(c, image, 0.25).points)
    assert np.all(f1.points != detector_output(a, image, 0.30).points)
    # No noise: the output is the pure detection.
    clean = detector_output(FeatureDetector(target.appearance(), SIZE), image, 0.25)
    pure = FeatureExtractor(target.appearance(), SIZE).detect(case_views[0].image)
    np.testing.assert_array_equal(clean.points, pure.points)
    with pytest.raises(ValueError, match="noise_px"):
        FeatureDetector(target.appearance(), SIZE, noise_px=-0.1)


def test_noise_leaves_invalid_features_invalid(extractor) -> None:
    f = extractor.detect(np.full((480, 640, 3), 128, dtype=np.uint8))
    noisy = add_feature_noise(f, 0.5, np.random.default_rng(0))
    assert not noisy.point_valid.any() and np.all(np.isnan(noisy.points))


def _labels_of_every_pixel(extractor: FeatureExtractor, rgb: np.ndarray) -> np.ndarray:
    """The colour classes by the thresholds applied to every pixel (float32, as the
    detector computes them), without the detector's pre-filter on channel spreads."""
    import cv2

    cfg = extractor.config
    opp = cv2.transform(rgb.astype(np.float32), extractor._to_opp[:, : rgb.shape[2]])
    chroma2 = opp[..., 0] ** 2 + opp[..., 1] ** 2
    value = rgb[..., :3].max(axis=2).astype(np.float32)
    value *= cfg.min_saturation / 255.0
    floor = np.maximum(value, np.float32(cfg.min_chroma))
    hue = np.arctan2(opp[..., 1], opp[..., 0])
    diff = np.abs((hue[..., None] - extractor._hues + np.pi) % (2.0 * np.pi) - np.pi)
    best = np.argmin(diff, axis=2)
    ok = (chroma2 > floor * floor) & (np.take_along_axis(diff, best[..., None], axis=2)[..., 0] < extractor._tol)
    return np.where(ok, best, -1).astype(np.int16)


@pytest.mark.parametrize("background", ["pale sky", "beige wall", "grey", "noise"])
def test_the_pixels_skipped_by_the_spread_bound_are_none_a_threshold_would_keep(sims, background) -> None:
    # Any background and any thresholds: the labels equal those of every pixel classified.
    rng = np.random.default_rng(len(background))
    appearance = sims["case1"].target.appearance()
    base = {"pale sky": (204, 229, 255), "beige wall": (150, 130, 110), "grey": (90, 90, 90)}.get(background)
    for trial in range(6):
        config = DetectorConfig(min_chroma=float(rng.uniform(0.02, 0.2)), min_saturation=float(rng.uniform(0.05, 0.6)))
        extractor = FeatureExtractor(appearance, (64, 48), config)
        if base is None:
            image = rng.integers(0, 256, (48, 64, 4), dtype=np.uint8)
        else:
            image = np.clip(np.array(base + (255,)) + rng.integers(-25, 26, (48, 64, 4)), 0, 255).astype(np.uint8)
            for mark in appearance[:6]:  # patches of mark colours, shaded
                y, x = rng.integers(0, 40), rng.integers(0, 56)
                image[y:y + 8, x:x + 8, :3] = np.clip(np.array(mark.rgba[:3]) * 255 * rng.uniform(0.3, 1.0), 0, 255)
        labels, _ = extractor._classify(image)
        np.testing.assert_array_equal(labels, _labels_of_every_pixel(extractor, image))
