"""Plane + parallax extension of eq. 12 / 20: off-plane points planned too, against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic import geodesic_path, project, random_case, true_hand_eye_term, view
from uvs.systems.vision_geometry import (
    estimate_homography,
    estimate_infinite_homography,
    make_trajectory_plan,
    off_plane_parallax,
)

S = np.linspace(0.0, 1.0, 21)


def _off_plane_points(case) -> np.ndarray:
    """The rig's segment midpoints: 3-D points off the plane of the marks."""
    return case.scene.segments_W.mean(axis=1)


def _homographies(case):
    v0, v1 = view(case.scene, case.X_WC0), view(case.scene, case.X_WC1)
    H = estimate_homography(v1.points, v0.points)
    H_inf = estimate_infinite_homography(v1.vanishing, v0.vanishing)
    return v0, v1, H, H_inf


@pytest.mark.parametrize("seed", range(12))
def test_off_plane_points_follow_the_true_camera_and_tool_paths(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    case = random_case(rng, max_angle_deg=150.0)
    off_W = _off_plane_points(case)
    v0, v1, H, H_inf = _homographies(case)
    q0, z0 = project(case.scene.K, case.X_WC0, off_W)
    q1, z1 = project(case.scene.K, case.X_WC1, off_W)
    if min(z0.min(), z1.min()) < 0.1:
        pytest.skip("rig behind the camera in this random case")

    # Camera frame: straight line + geodesic of C; every point, on or off the plane.
    plan = make_trajectory_plan(H, H_inf, v1.points, p_desired_off_plane=q1, p_current_off_plane=q0)
    truth = np.array([project(case.scene.K, X, np.vstack([case.scene.plane_W, off_W]))[0]
                      for X in geodesic_path(case.X_WC0, case.X_WC1, S)])
    if np.min([project(case.scene.K, X, off_W)[1].min() for X in geodesic_path(case.X_WC0, case.X_WC1, S)]) < 0.1:
        pytest.skip("rig passes behind the camera along the camera path")
    np.testing.assert_allclose(plan.evaluate(S), truth, atol=1e-6)

    # Tool frame: straight line + geodesic of F, camera attached, x for the plane points only.
    x = true_hand_eye_term(case.scene, case.X_WC1)
    plan_r = make_trajectory_plan(H, H_inf, v1.points, x, p_desired_off_plane=q1, p_current_off_plane=q0)
    paths = geodesic_path(case.X_WF0, case.X_WF1, S)
    if np.min([project(case.scene.K, X @ case.scene.X_FC, off_W)[1].min() for X in paths]) < 0.1:
        pytest.skip("rig passes behind the camera along the tool path")
    truth_r = np.array([project(case.scene.K, X @ case.scene.X_FC, np.vstack([case.scene.plane_W, off_W]))[0]
                        for X in paths])
    np.testing.assert_allclose(plan_r.evaluate(S), truth_r, atol=1e-6)
    # Endpoints hold exactly: s = 1 is the desired image, s = 0 the current one.
    np.testing.assert_allclose(plan_r.evaluate(1.0)[0, 8:], q1, atol=1e-9)
    np.testing.assert_allclose(plan_r.evaluate(0.0)[0, 8:], q0, atol=1e-6)


def test_parallax_is_the_inverse_depth_in_epipole_units() -> None:
    rng = np.random.default_rng(7)
    case = random_case(rng, max_angle_deg=60.0)
    v0, v1, H, H_inf = _homographies(case)
    plan = make_trajectory_plan(H, H_inf, v1.points)
    D = plan.H - plan.H_inf
    U, Sv, Vt = np.linalg.svd(D)
    e = U[:, 0] * Sv[0]
    # For plane points the coefficient is w^T P1_i; it must equal the off-plane estimate.
    P1 = np.column_stack([v1.points, np.ones(len(v1.points))])
    np.testing.assert_allclose(off_plane_parallax(plan.H_inf, e, v1.points, v0.points), P1 @ Vt[0], rtol=1e-8)


def test_off_plane_inputs_must_come_in_pairs() -> None:
    rng = np.random.default_rng(3)
    case = random_case(rng, max_angle_deg=60.0)
    _, v1, H, H_inf = _homographies(case)
    with pytest.raises(ValueError, match="both"):
        make_trajectory_plan(H, H_inf, v1.points, p_desired_off_plane=v1.points)
    with pytest.raises(ValueError, match="off-plane points"):
        make_trajectory_plan(H, H_inf, v1.points, p_desired_off_plane=v1.points, p_current_off_plane=v1.points[:3])
