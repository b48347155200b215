"""HomographyEstimator: features made from ground truth in, exact H / H_inf out;
lack of features is reported, never raised."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import synthetic as syn
import uvs.systems.homography_estimator as he_module
from uvs.systems import HomographyEstimator, HomographyQuality, estimate_homographies
from uvs.systems.features import ImageFeatures


def features(case: syn.Case, v: syn.View, point_valid=None, segment_valid=None) -> ImageFeatures:
    n, m = v.points.shape[0], v.segments.shape[0]
    pv = np.ones(n, bool) if point_valid is None else np.asarray(point_valid, bool)
    sv = np.ones(m, bool) if segment_valid is None else np.asarray(segment_valid, bool)
    pts = np.where(pv[:, None], v.points, np.nan)  # invalid features carry NaN, as documented
    segs = np.where(sv[:, None, None], v.segments, np.nan)
    return ImageFeatures(
        points=pts, point_valid=pv, segments=segs, segment_valid=sv, segment_direction=case.scene.segment_direction
    )


@pytest.fixture(scope="module")
def case() -> syn.Case:
    return syn.random_case(np.random.default_rng(21), min_angle_deg=60.0)


@pytest.fixture(scope="module")
def views(case):
    return syn.view(case.scene, case.X_WC0), syn.view(case.scene, case.X_WC1)


def evaluate(current: ImageFeatures, desired: ImageFeatures):
    system = HomographyEstimator()
    context = system.CreateDefaultContext()
    system.GetInputPort("current_features").FixValue(context, current)
    system.GetInputPort("desired_features").FixValue(context, desired)
    H = system.GetOutputPort("homography").Eval(context)
    H_inf = system.GetOutputPort("infinite_homography").Eval(context)
    quality = system.GetOutputPort("quality").Eval(context)
    return H, H_inf, quality


def test_ports_are_named() -> None:
    system = HomographyEstimator()
    assert [system.get_input_port(i).get_name() for i in range(system.num_input_ports())] == [
        "current_features",
        "desired_features",
    ]
    assert [system.get_output_port(i).get_name() for i in range(system.num_output_ports())] == [
        "homography",
        "infinite_homography",
        "quality",
    ]


def test_outputs_match_the_true_homographies(case, views) -> None:
    v0, v1 = views
    H, H_inf, quality = evaluate(features(case, v0), features(case, v1))
    H_true, H_inf_true = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    assert quality.ok and quality.reason == ""
    assert np.abs(H_inf - H_inf_true).max() <= 1e-9 * np.abs(H_inf_true).max()
    assert np.abs(H - H_true).max() <= 1e-9 * np.abs(H_true).max()
    assert quality.num_points == 8 and quality.num_directions == 6
    assert quality.residual_max_px <= 1e-9 and quality.residual_rms_px <= quality.residual_max_px
    assert 1.0 <= quality.homography_condition < 1e6 and 1.0 <= quality.infinite_homography_condition < 1e8
    assert quality.rotation_angle_deg == pytest.approx(case.angle_deg, abs=1e-6)


def test_only_valid_features_are_used(case, views) -> None:
    v0, v1 = views
    pv0 = np.ones(8, bool)
    pv0[[1, 5]] = False
    pv1 = np.ones(8, bool)
    pv1[2] = False
    sv = np.ones(case.scene.segments_W.shape[0], bool)
    sv[np.flatnonzero(case.scene.segment_direction == 0)[:1]] = False  # one edge of direction 0 missing
    sv[np.flatnonzero(case.scene.segment_direction == 3)[:2]] = False  # direction 3 down to 1 edge
    H, H_inf, quality = evaluate(features(case, v0, pv0, sv), features(case, v1, pv1))
    H_true, H_inf_true = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    assert quality.ok
    assert quality.num_points == 5 and quality.num_directions == 5
    assert np.abs(H - H_true).max() <= 1e-9 * np.abs(H_true).max()
    assert np.abs(H_inf - H_inf_true).max() <= 1e-9 * np.abs(H_inf_true).max()


def test_too_few_points_is_reported_not_raised(case, views) -> None:
    v0, v1 = views
    pv = np.zeros(8, bool)
    pv[:3] = True
    H, H_inf, quality = evaluate(features(case, v0, pv), features(case, v1))
    assert not quality.ok and "too few valid plane marks" in quality.reason and quality.num_points == 3
    assert np.all(np.isnan(H)) and np.all(np.isnan(H_inf))


def test_too_few_directions_is_reported_not_raised(case, views) -> None:
    v0, v1 = views
    sv = np.isin(case.scene.segment_direction, [0, 1, 2])
    H, H_inf, quality = evaluate(features(case, v0, segment_valid=sv), features(case, v1))
    assert not quality.ok and "too few vanishing directions" in quality.reason and quality.num_directions == 3
    assert quality.residual_max_px <= 1e-9  # H itself was fine: its report is kept
    assert np.all(np.isnan(H)) and np.all(np.isnan(H_inf))


def test_degenerate_marks_are_reported_not_raised(case, views) -> None:
    v0, v1 = views
    bad = dataclasses.replace(features(case, v0))
    pts = np.array(bad.points)
    pts[:4] = np.array([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0], [30.0, 0.0]])  # 0, 1, 2 collinear
    pv = np.zeros(8, bool)
    pv[:4] = True
    cur = ImageFeatures(pts, pv, bad.segments, bad.segment_valid, bad.segment_direction)
    _, _, quality = evaluate(cur, features(case, v1))
    assert not quality.ok and quality.reason.startswith("H:") and "collinear" in quality.reason


def test_unconnected_input_is_reported() -> None:
    system = HomographyEstimator()
    context = system.CreateDefaultContext()
    quality = system.GetOutputPort("quality").Eval(context)
    assert not quality.ok and "not connected" in quality.reason


def test_the_estimate_is_computed_once_per_input_change(case, views, monkeypatch) -> None:
    calls = []
    original = he_module.estimate_homographies

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(he_module, "estimate_homographies", counting)
    v0, v1 = views
    system = HomographyEstimator()
    context = system.CreateDefaultContext()
    system.GetInputPort("current_features").FixValue(context, features(case, v0))
    system.GetInputPort("desired_features").FixValue(context, features(case, v1))
    for _ in range(3):
        for name in ("homography", "infinite_homography", "quality"):
            system.GetOutputPort(name).Eval(context)
    assert len(calls) == 1
    system.GetInputPort("current_features").FixValue(context, features(case, v1))
    H = system.GetOutputPort("homography").Eval(context)
    assert len(calls) == 2
    assert np.allclose(H, np.eye(3), atol=1e-9)  # identical images


def test_noisy_features_residual_is_the_noise_level(case) -> None:
    rng = np.random.default_rng(4)
    v0 = syn.view(case.scene, case.X_WC0, 0.5, rng)
    v1 = syn.view(case.scene, case.X_WC1, 0.5, rng)
    H, H_inf, quality = evaluate(features(case, v0), features(case, v1))
    assert quality.ok
    assert 0.1 < quality.residual_rms_px < 1.5
    assert np.linalg.det(H_inf) == pytest.approx(1.0)


def test_mismatched_feature_sets_are_a_wiring_error(case, views) -> None:
    v0, v1 = views
    short = ImageFeatures(points=v0.points[:5], point_valid=np.ones(5, bool))
    with pytest.raises(ValueError, match="differ in size"):
        estimate_homographies(short, features(case, v1))


def test_quality_is_a_frozen_dataclass() -> None:
    q = HomographyQuality(ok=False, reason="x", num_points=0, num_directions=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        q.ok = True  # type: ignore[misc]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(
    point_mask=st.lists(st.booleans(), min_size=8, max_size=8),
    segment_mask=st.lists(st.booleans(), min_size=18, max_size=18),
    noise=st.sampled_from([0.0, 0.5, 20.0]),
    seed=st.integers(0, 1000),
)
def test_property_never_raises_and_nan_only_when_not_ok(case, point_mask, segment_mask, noise, seed) -> None:
    rng = np.random.default_rng(seed)
    v0 = syn.view(case.scene, case.X_WC0, noise, rng)
    v1 = syn.view(case.scene, case.X_WC1)
    H, H_inf, quality = evaluate(features(case, v0, point_mask, segment_mask), features(case, v1))
    assert quality.ok == bool(np.all(np.isfinite(H)) and np.all(np.isfinite(H_inf)))
    if quality.ok:
        assert quality.num_points >= 4 and quality.num_directions >= 4
    else:
        assert quality.reason


# ------------------------------------------------ H_inf from an estimated camera model


def _true_H_inf(world, q_current, q_desired) -> np.ndarray:
    R = world.X_WC(q_current).rotation().matrix().T @ world.X_WC(q_desired).rotation().matrix()
    H = world.K @ R @ np.linalg.inv(world.K)
    return H / np.cbrt(np.linalg.det(H))


@pytest.fixture(scope="module")
def world_views():
    from kinematic_world import KinematicWorld

    world = KinematicWorld.of("case2")
    q_desired = world.desired_q
    q_current = world.start_q
    return world, world.features(q_current), world.features(q_desired), _true_H_inf(world, q_current, q_desired)


def test_the_exact_camera_model_gives_the_true_infinite_homography(world_views) -> None:
    """Ground truth: the camera's rotation between the two poses the simulator knows."""
    from test_supervision import _true_camera_model

    world, current, desired, truth = world_views
    est = estimate_homographies(current, desired, camera_model=_true_camera_model(world))
    assert est.quality.ok and est.quality.infinite_homography_source == "camera model", est.quality
    np.testing.assert_allclose(est.H_inf, truth, atol=1e-6 * np.abs(truth).max())
    # H is scaled to it: H - H_inf has rank one.
    assert np.linalg.svd(est.H - est.H_inf, compute_uv=False)[1] < 1e-6 * np.linalg.norm(est.H)
    # Without a model: from the vanishing points, the same matrix (exact features).
    free = estimate_homographies(current, desired)
    assert free.quality.infinite_homography_source == "vanishing points" and free.quality.model_reason == ""
    np.testing.assert_allclose(free.H_inf, truth, atol=1e-6 * np.abs(truth).max())


def test_under_noise_the_models_infinite_homography_beats_the_vanishing_points(world_views) -> None:
    """0.3 px of noise on the current view (what 10 averaged frames leave at 1 px): the
    rotation H_inf stands for, against the truth, from the model's two poses and from
    the rig's vanishing points (short bars). Measured (Case II's start, 30 draws): median
    0.85 deg against 1.48 deg."""
    from test_supervision import _true_camera_model

    world, current, desired, truth = world_views
    model = _true_camera_model(world)
    rng = np.random.default_rng(11)
    K, Kinv = world.K, np.linalg.inv(world.K)

    def angle_deg(H: np.ndarray) -> float:
        U, _, Vt = np.linalg.svd(Kinv @ H @ K @ np.linalg.inv(Kinv @ truth @ K))
        R = U @ Vt
        return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))

    by_model, by_vanishing = [], []
    for _ in range(30):
        noisy = dataclasses.replace(current, points=current.points + rng.normal(0, 0.3, current.points.shape),
                                    segments=current.segments + rng.normal(0, 0.3, current.segments.shape))
        m = estimate_homographies(noisy, desired, camera_model=model)
        v = estimate_homographies(noisy, desired)
        assert m.quality.infinite_homography_source == "camera model"
        by_model.append(angle_deg(m.H_inf))
        by_vanishing.append(angle_deg(v.H_inf))
    print(f"\nH_inf rotation error at 0.3 px: model median {np.median(by_model):.3f} deg, "
          f"vanishing points {np.median(by_vanishing):.3f} deg")
    assert np.median(by_model) < 0.75 * np.median(by_vanishing)


def test_a_model_that_does_not_reproject_the_views_is_not_used(world_views) -> None:
    from test_supervision import _true_camera_model

    world, current, desired, truth = world_views
    bent = _true_camera_model(world, plane_shift_m=0.05)  # every other mark 5 cm off the plate
    est = estimate_homographies(current, desired, camera_model=bent, model_max_rms_px=0.5)
    assert est.quality.ok and est.quality.infinite_homography_source == "vanishing points"
    assert "reprojects at" in est.quality.model_reason and "> 0.5" in est.quality.model_reason
    np.testing.assert_allclose(est.H_inf, truth, atol=1e-6 * np.abs(truth).max())


def test_the_system_takes_the_model_from_its_jacobian_input(world_views) -> None:
    from test_supervision import TrueJacobianWithModel, _true_camera_model

    world, current, desired, truth = world_views
    n = world.kinematics.num_joints
    jac = TrueJacobianWithModel(world.image_jacobian(world.start_q), model=_true_camera_model(world))
    system = HomographyEstimator(jacobian_model=jac)
    context = system.CreateDefaultContext()
    system.GetInputPort("current_features").FixValue(context, current)
    system.GetInputPort("desired_features").FixValue(context, desired)
    system.GetInputPort("jacobian").FixValue(context, jac)
    q = system.GetOutputPort("quality").Eval(context)
    assert q.infinite_homography_source == "camera model", q
    np.testing.assert_allclose(system.GetOutputPort("infinite_homography").Eval(context), truth,
                               atol=1e-6 * np.abs(truth).max())
    assert n > 0 and HomographyEstimator().num_input_ports() == 2 and system.num_input_ports() == 3
    with pytest.raises(ValueError, match="model_max_rms_px"):
        HomographyEstimator(model_max_rms_px=0.0)


def test_with_the_model_no_rig_edge_is_needed(world_views) -> None:
    """The rig out of view (every edge invalid): no vanishing point, yet the model's poses
    of the marks still give H_inf (the true one)."""
    from test_supervision import _true_camera_model

    world, current, desired, truth = world_views
    no_rig = dataclasses.replace(current, segment_valid=np.zeros_like(current.segment_valid),
                                 segments=np.full_like(current.segments, np.nan))
    assert not estimate_homographies(no_rig, desired).quality.ok
    est = estimate_homographies(no_rig, desired, camera_model=_true_camera_model(world))
    assert est.quality.ok and est.quality.num_directions == 0
    np.testing.assert_allclose(est.H_inf, truth, atol=1e-6 * np.abs(truth).max())
