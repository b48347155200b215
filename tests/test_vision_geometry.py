"""Vision geometry and the homography planner against ground truth.

Every expected value comes from synthetic cameras and poses (tests/synthetic.py:
pinhole projection of true straight-line + geodesic motions), never from the
code under test.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

import synthetic as syn
from uvs.systems import vision_geometry as vg

S = np.linspace(0.0, 1.0, 21)
AXES_2 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.3]])


def estimate(case: syn.Case) -> tuple[np.ndarray, np.ndarray, syn.View, syn.View]:
    v0, v1 = syn.view(case.scene, case.X_WC0), syn.view(case.scene, case.X_WC1)
    H, H_inf = syn.estimate_pair(vg, case.scene, v1, v0)
    return H, H_inf, v0, v1


def calibration(case: syn.Case, v0: syn.View, axes: np.ndarray, angle: float = 30.0) -> list:
    views = [syn.view(case.scene, X) for X in syn.calibration_poses(case.X_WF0, case.scene, axes, angle)]
    return [syn.estimate_pair(vg, case.scene, v0, vr) for vr in views]


def random_cases(seed: int, n: int) -> list[syn.Case]:
    rng = np.random.default_rng(seed)
    return [syn.random_case(rng) for _ in range(n)]


CASES = random_cases(11, 30)
LARGE = [syn.random_large_rotation_case(np.random.default_rng(int(a)), a) for a in (120.0, 150.0, 165.0, 170.0)]


def test_random_cases_cover_large_rotations() -> None:
    angles = [c.angle_deg for c in CASES + LARGE]
    assert max(angles) >= 169.9 and min(angles) < 60


# --------------------------------------------------------------------------
# Noise-free: eq. 12 and eq. 20 match the true image trajectories.


@pytest.mark.parametrize("case", CASES + LARGE, ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_camera_plan_matches_true_camera_motion(case: syn.Case) -> None:
    H, H_inf, v0, v1 = estimate(case)
    P = vg.plan_camera_trajectory(H, H_inf, v1.points, S)
    P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, S)
    assert P.shape == (S.size, 8, 2)
    assert np.abs(P - P_true).max() <= 1e-6


@pytest.mark.parametrize("case", CASES + LARGE, ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_tool_plan_matches_true_tool_motion(case: syn.Case) -> None:
    H, H_inf, v0, v1 = estimate(case)
    x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
    x_true = syn.true_hand_eye_term(case.scene, case.X_WC1)
    assert np.linalg.norm(x - x_true) <= 1e-8 * np.linalg.norm(x_true)
    P = vg.plan_tool_trajectory(H, H_inf, v1.points, x, S)
    P_true, _ = syn.true_tool_trajectory(case.scene, case.X_WF0, case.X_WF1, S)
    assert np.abs(P - P_true).max() <= 1e-6


def test_the_two_frames_give_different_trajectories() -> None:
    # The tool plan is not the camera plan with a new name: with a hand-eye
    # offset the images of the two shortest motions differ.
    case = CASES[0]
    H, H_inf, v0, v1 = estimate(case)
    x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
    diff = vg.plan_tool_trajectory(H, H_inf, v1.points, x, S) - vg.plan_camera_trajectory(H, H_inf, v1.points, S)
    assert np.abs(diff).max() > 1.0


@pytest.mark.parametrize("case", CASES[:8] + LARGE[-1:], ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_endpoints_are_exact(case: syn.Case) -> None:
    H, H_inf, v0, v1 = estimate(case)
    x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
    for plan in (vg.make_trajectory_plan(H, H_inf, v1.points), vg.make_trajectory_plan(H, H_inf, v1.points, x)):
        assert np.abs(plan.evaluate_at(0.0) - v0.points).max() <= 1e-9
        assert np.abs(plan.evaluate_at(1.0) - v1.points).max() <= 1e-9


def test_end_point_is_the_desired_image_even_with_bad_estimates() -> None:
    # s = 1 gives P1 for any H, H_inf, x (algebraically), not only exact ones.
    rng = np.random.default_rng(5)
    case = CASES[1]
    H, H_inf, v0, v1 = estimate(case)
    for _ in range(5):
        Hn = H @ (np.eye(3) + rng.normal(scale=1e-3, size=(3, 3)))
        Hin = H_inf @ (np.eye(3) + rng.normal(scale=1e-3, size=(3, 3)))
        x = syn.true_hand_eye_term(case.scene, case.X_WC1) + rng.normal(scale=[5.0, 5.0, 0.01], size=(8, 3))
        assert np.abs(vg.plan_tool_trajectory(Hn, Hin, v1.points, x, 1.0)[0] - v1.points).max() <= 1e-9
        assert np.abs(vg.plan_camera_trajectory(Hn, Hin, v1.points, 1.0)[0] - v1.points).max() <= 1e-9


@pytest.mark.parametrize("frame", ["camera", "tool"])
def test_plan_derivative_matches_the_true_image_velocity(frame: str) -> None:
    case = LARGE[1]
    H, H_inf, v0, v1 = estimate(case)
    if frame == "camera":
        plan = vg.make_trajectory_plan(H, H_inf, v1.points)
        true = lambda s: syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, s)[0]  # noqa: E731
    else:
        x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
        plan = vg.make_trajectory_plan(H, H_inf, v1.points, x)
        true = lambda s: syn.true_tool_trajectory(case.scene, case.X_WF0, case.X_WF1, s)[0]  # noqa: E731
    s = np.linspace(0.05, 0.95, 10)
    h = 1e-5
    dP_true = (true(s + h) - true(s - h)) / (2 * h)
    dP = plan.derivative(s)
    assert np.abs(dP - dP_true).max() <= 1e-4 * max(1.0, np.abs(dP_true).max())
    for k, sk in enumerate(s):
        p, dp = plan.evaluate_with_derivative_at(sk)
        assert np.allclose(dp, dP[k], rtol=1e-12, atol=1e-9)
        assert np.allclose(plan.derivative_at(sk), dP[k], rtol=1e-12, atol=1e-9)
        assert np.allclose(p, plan.evaluate(sk)[0], rtol=1e-12, atol=1e-9)


def test_max_image_speed_matches_a_dense_true_trajectory() -> None:
    case = LARGE[0]
    H, H_inf, v0, v1 = estimate(case)
    plan = vg.make_trajectory_plan(H, H_inf, v1.points)
    s = np.linspace(0.0, 1.0, 2001)
    P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, s)
    speed_true = (np.linalg.norm(np.diff(P_true, axis=0), axis=2) / np.diff(s)[:, None]).max()
    assert vg.max_image_speed(plan) == pytest.approx(speed_true, rel=1e-4)


# --------------------------------------------------------------------------
# The pieces.


def test_homographies_match_their_physical_definition() -> None:
    for case in CASES[:10]:
        H, H_inf, v0, v1 = estimate(case)
        H_true, H_inf_true = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
        assert np.linalg.det(H_inf) == pytest.approx(1.0, abs=1e-12)
        assert np.abs(H_inf - H_inf_true).max() <= 1e-9 * np.abs(H_inf_true).max()
        # The scaled H is the metric K (R - t n^T / d) K^-1, sign and scale.
        assert np.abs(H - H_true).max() <= 1e-9 * np.abs(H_true).max()
        assert np.linalg.matrix_rank(H - H_inf, tol=1e-9 * np.abs(H).max()) == 1


def test_scale_homography_ignores_the_input_scales() -> None:
    case = CASES[2]
    H_true, H_inf_true = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    p1 = syn.view(case.scene, case.X_WC1).points
    for a, b in ((1.0, 1.0), (-3.0, 0.2), (1e-4, -7.0)):
        for p in (None, p1):
            H = vg.scale_homography(a * H_true, b * H_inf_true, p)
            assert np.abs(H - H_true).max() <= 1e-9 * np.abs(H_true).max()


def test_scale_homography_is_idempotent_under_noise() -> None:
    # The plan rescales what the estimator already scaled: that must be a no-op.
    rng = np.random.default_rng(12)
    case = CASES[3]
    v0 = syn.view(case.scene, case.X_WC0, 0.5, rng)
    v1 = syn.view(case.scene, case.X_WC1, 0.5, rng)
    H, H_inf = syn.estimate_pair(vg, case.scene, v1, v0)
    assert np.abs(vg.scale_homography(H, H_inf, v1.points) - H).max() <= 1e-12 * np.abs(H).max()
    assert np.abs(vg.make_trajectory_plan(H, H_inf, v1.points).H - H).max() <= 1e-12 * np.abs(H).max()


def test_scale_refinement_lowers_the_plan_error_under_noise() -> None:
    # The least-squares rank-1 scale (with p_desired) against the plain mean
    # of the two closest eigenvalues, both from the same noisy H, H_inf.
    rng = np.random.default_rng(77)
    plain, refined = [], []
    for _ in range(60):
        case = syn.random_case(rng, max_angle_deg=150.0, visible=True, **syn.NOISE_SCENE)
        v0 = syn.view(case.scene, case.X_WC0, 0.5, rng)
        v1 = syn.view(case.scene, case.X_WC1, 0.5, rng)
        H, H_inf = syn.estimate_pair(vg, case.scene, v1, v0)
        P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, S)
        for p, out in ((None, plain), (v1.points, refined)):
            Hs = vg.scale_homography(H, H_inf, p)
            plan = vg._PrincipalPower.of(H_inf, 179.0)
            P1 = np.c_[v1.points, np.ones(8)].T
            q = np.array([np.linalg.solve(plan.power(s), ((1 - s) * Hs + s * H_inf) @ P1) for s in S])
            out.append(np.linalg.norm((q[:, :2] / q[:, 2:3]).transpose(0, 2, 1) - P_true, axis=2).max())
    assert np.median(refined) < 0.8 * np.median(plain)


def test_vanishing_point_matches_the_true_one() -> None:
    case = CASES[3]
    v = syn.view(case.scene, case.X_WC0)
    for d in range(case.scene.directions_W.shape[0]):
        est = vg.vanishing_point(v.segments[case.scene.segment_direction == d])
        assert np.linalg.norm(np.cross(est, v.vanishing[d])) <= 1e-9
        assert np.linalg.norm(est) == pytest.approx(1.0)


def test_vanishing_points_at_infinity_stay_homogeneous() -> None:
    # Directions parallel to the image plane of the desired camera have their
    # vanishing points at infinity (w = 0); H_inf must still be exact.
    rng = np.random.default_rng(3)
    K = syn.random_K(rng)
    R_C0C1 = syn.rot([0.2, -0.4, 0.9])
    dirs_C1 = np.array([[1, 0, 0], [0, 1, 0], [1, 1, 0], [0.3, -0.2, 1], [-0.5, 0.4, 1], [0.2, 0.9, 0.5]], float)
    v1 = dirs_C1 @ K.T
    v0 = dirs_C1 @ R_C0C1.T @ K.T
    # Parallel image segments for direction 0: two lines, vanishing point (1,0,0)-like.
    segs = np.array([[[10, 20], [300, 20]], [[15, 200], [400, 200]]], float)
    vp = vg.vanishing_point(segs)
    assert abs(vp[2]) <= 1e-12 and abs(vp[1]) <= 1e-12
    H_inf = vg.estimate_infinite_homography(v1, v0)
    truth = K @ R_C0C1 @ np.linalg.inv(K)
    assert np.abs(H_inf - truth).max() <= 1e-9 * np.abs(truth).max()


@pytest.mark.parametrize("angle", [0.0, 1e-6, 3.0, 90.0, 170.0])
def test_principal_power_is_the_interpolated_rotation(angle: float) -> None:
    rng = np.random.default_rng(int(angle * 10) + 1)
    K = syn.random_K(rng)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    K_inv = np.linalg.inv(K)
    H_inf = 5.0 * K @ syn.rot(np.radians(angle) * axis) @ K_inv  # any scale
    s = np.array([0.0, 0.25, 0.5, 1.0])
    out = vg.infinite_homography_power(H_inf, s)
    for k, sk in enumerate(s):
        truth = K @ syn.rot(sk * np.radians(angle) * axis) @ K_inv
        assert np.abs(out[k] - truth).max() <= 1e-9 * np.abs(truth).max()
    assert vg.infinite_homography_power(H_inf, 0.5).shape == (3, 3)
    assert vg.rotation_angle_deg(H_inf) == pytest.approx(angle, abs=1e-6)


def test_principal_power_of_a_defective_matrix() -> None:
    # A Jordan block (what a noisy near-identity H_inf can be close to): the
    # eigendecomposition is useless, the logm/expm fallback is exact.
    J = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    out = vg.infinite_homography_power(J, 0.5)
    assert np.allclose(out, [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], atol=1e-12)
    # And a plan through it still evaluates (with a derivative).
    plan = vg.make_trajectory_plan(np.eye(3) + 0.1 * np.outer([1, 0, 0], [0, 0, 1]), J, [[1, 2], [3, 1], [0, 0]])
    assert np.all(np.isfinite(plan.evaluate(S))) and np.all(np.isfinite(plan.derivative_at(0.3)))
    # Retimed through the same fallback: P ~ H_inf^-v (H P1 + u (H_inf - H) P1) at (u, v) of
    # plan_timing (computed here with scipy's expm / logm), and the derivative is the numerical one.
    import scipy.linalg

    lagged = vg.make_trajectory_plan(plan.H, J, [[1, 2], [3, 1], [0, 0]], rotation_lag=0.6)
    u, _, v, _ = vg.plan_timing(np.array([0.4]), 0.6)
    P1 = np.array([[1.0, 3.0, 0.0], [2.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    h = lagged.H @ P1
    q = scipy.linalg.expm(-v[0] * np.real(scipy.linalg.logm(lagged.H_inf))) @ (h + u[0] * (lagged.H_inf @ P1 - h))
    np.testing.assert_allclose(lagged.evaluate(0.4)[0], (q[:2] / q[2]).T, atol=1e-9)
    d = 1e-6
    numeric = (lagged.evaluate(0.4 + d)[0] - lagged.evaluate(0.4 - d)[0]) / (2 * d)
    np.testing.assert_allclose(lagged.derivative_at(0.4), numeric, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lagged.derivative(0.4)[0], lagged.derivative_at(0.4), atol=1e-12)


# --------------------------------------------------------------------------
# The hand-eye term: one rotation loses the axis component, two recover it.


def test_single_rotation_error_lies_along_the_rotation_axis_and_two_remove_it() -> None:
    case = CASES[4]
    H, H_inf, v0, v1 = estimate(case)
    x_true = syn.true_hand_eye_term(case.scene, case.X_WC1)
    axis_F = np.array([0.3, -0.5, 0.8])
    axis_F /= np.linalg.norm(axis_F)
    with pytest.warns(vg.HandEyeRankWarning):
        x1 = vg.estimate_hand_eye_term(H, calibration(case, v0, axis_F[None]), v1.points)
    est = vg.solve_hand_eye_term(H, calibration(case, v0, axis_F[None]), v1.points)
    assert est.truncated and est.rank == 2 and est.num_rotations == 1
    # The lost direction is the image of the rotation axis, K R_CF k.
    axis_img = case.scene.K @ case.scene.X_CF.R @ axis_F
    axis_img /= np.linalg.norm(axis_img)
    assert np.linalg.norm(np.cross(est.unresolved_direction, axis_img)) <= 1e-8
    err = x_true - x1
    assert np.linalg.norm(err) > 1e-3 * np.linalg.norm(x_true)
    assert np.all(np.linalg.norm(np.cross(err, axis_img), axis=1) <= 1e-8 * np.linalg.norm(x_true))
    # That error shows in the plan; a second rotation removes both.
    P_true, _ = syn.true_tool_trajectory(case.scene, case.X_WF0, case.X_WF1, S)
    assert np.abs(vg.plan_tool_trajectory(H, H_inf, v1.points, x1, S) - P_true).max() > 1.0
    axes = np.vstack([axis_F, [1.0, 0.2, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est2 = vg.solve_hand_eye_term(H, calibration(case, v0, axes), v1.points)
    assert not est2.truncated and est2.rank == 3 and est2.unresolved_direction is None
    assert np.linalg.norm(est2.x - x_true) <= 1e-8 * np.linalg.norm(x_true)
    assert np.abs(vg.plan_tool_trajectory(H, H_inf, v1.points, est2.x, S) - P_true).max() <= 1e-6


def test_single_rotation_is_exact_when_its_axis_is_the_task_axis() -> None:
    # A lucky calibration axis equal to the task's rotation axis
    # hides the rank loss (unknowable in practice, hence two rotations).
    case = CASES[5]
    H, H_inf, v0, v1 = estimate(case)
    from scipy.spatial.transform import Rotation

    w = Rotation.from_matrix(case.X_WF0.R.T @ case.X_WF1.R).as_rotvec()
    with pytest.warns(vg.HandEyeRankWarning):
        x1 = vg.estimate_hand_eye_term(H, calibration(case, v0, (w / np.linalg.norm(w))[None]), v1.points)
    P_true, _ = syn.true_tool_trajectory(case.scene, case.X_WF0, case.X_WF1, S)
    assert np.abs(vg.plan_tool_trajectory(H, H_inf, v1.points, x1, S) - P_true).max() <= 1e-6


def test_parallel_calibration_axes_are_rank_two() -> None:
    case = CASES[6]
    H, H_inf, v0, v1 = estimate(case)
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    rots = calibration(case, v0, axes[:1], 20.0) + calibration(case, v0, axes[1:], 35.0)
    with pytest.warns(vg.HandEyeRankWarning):
        vg.estimate_hand_eye_term(H, rots, v1.points)


def test_hand_eye_accepts_unscaled_h_with_its_h_inf() -> None:
    case = CASES[7]
    H, H_inf, v0, v1 = estimate(case)
    rots = [(3.0 * a, -2.0 * b) for a, b in calibration(case, v0, AXES_2)]
    x = vg.estimate_hand_eye_term(-5.0 * H, rots, v1.points, H_inf=H_inf)
    x_true = syn.true_hand_eye_term(case.scene, case.X_WC1)
    assert np.linalg.norm(x - x_true) <= 1e-8 * np.linalg.norm(x_true)


# --------------------------------------------------------------------------
# Noise statistics (sigma = 0.5 px, 200 trials), kept as regression bounds.
# Measured with seed 20240603 (python -m uvs.bench_geometry --noise): camera
# median 7.4 px / p95 31.3 px, tool median 12.7 px / p95 46.2 px, none refused.


@pytest.mark.slow
def test_noise_statistics_stay_within_their_regression_bounds() -> None:
    r = syn.run_noise_trials(num_trials=200, sigma=0.5)
    summary = r.summary()
    assert summary["camera_refused"] + summary["tool_refused"] <= 4, r.failures
    assert summary["camera_median_px"] <= 1.3 * 7.4
    assert summary["camera_p95_px"] <= 1.3 * 31.3
    assert summary["tool_median_px"] <= 1.3 * 12.7
    assert summary["tool_p95_px"] <= 1.3 * 46.2
    # Noise does reach the plan (the bound is not vacuous).
    assert summary["camera_median_px"] > 1.0


# --------------------------------------------------------------------------
# Every documented ValueError.

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])


def test_too_few_points() -> None:
    with pytest.raises(ValueError, match="at least 4 point pairs"):
        vg.estimate_homography(SQUARE[:3], SQUARE[:3])


def test_three_of_four_points_collinear() -> None:
    bad = SQUARE.copy()
    bad[2] = [50.0, 0.0]  # on the line through points 0 and 1
    with pytest.raises(ValueError, match=r"\(0, 1, 2\) are collinear"):
        vg.estimate_homography(bad, SQUARE + 3.0)


def test_coincident_points() -> None:
    pts = np.vstack([SQUARE, SQUARE[1]])
    with pytest.raises(ValueError, match="points 1 and 4 coincide"):
        vg.estimate_homography(pts, pts * 1.1)


def test_all_points_on_one_line_among_many() -> None:
    pts = np.c_[np.arange(6.0), 2.0 * np.arange(6.0)]
    with pytest.raises(ValueError, match="collinear|general position"):
        vg.estimate_homography(pts, pts + 1.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input(bad: float) -> None:
    pts = SQUARE.copy()
    pts[1, 0] = bad
    with pytest.raises(ValueError, match="non-finite"):
        vg.estimate_homography(pts, SQUARE)
    with pytest.raises(ValueError, match="non-finite"):
        vg.estimate_infinite_homography(np.c_[pts, np.ones(4)], np.c_[SQUARE, np.ones(4)])
    segs = np.array([[[0, 0], [1, 1]], [[0, 1], [bad, 2]]], float)
    with pytest.raises(ValueError, match="non-finite"):
        vg.vanishing_point(segs)
    M = np.eye(3)
    M[0, 1] = bad
    with pytest.raises(ValueError, match="non-finite"):
        vg.plan_camera_trajectory(M, np.eye(3), SQUARE, S)
    with pytest.raises(ValueError, match="non-finite"):
        vg.plan_camera_trajectory(np.eye(3), M, SQUARE, S)
    with pytest.raises(ValueError, match="non-finite"):
        vg.infinite_homography_power(M, 0.5)
    with pytest.raises(ValueError, match="non-finite"):
        vg.scale_homography(M, np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        vg.plan_tool_trajectory(np.eye(3), np.eye(3), SQUARE, np.full((4, 3), bad), S)
    with pytest.raises(ValueError, match="non-finite"):
        vg.estimate_hand_eye_term(M, [(np.eye(3), np.eye(3))], SQUARE)
    with pytest.raises(ValueError, match="non-finite"):
        vg.plan_camera_trajectory(np.eye(3), np.eye(3), SQUARE, [0.0, bad])


def _directions_to_vanishing(K: np.ndarray, R: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    return dirs @ R.T @ K.T


def test_too_few_vanishing_points() -> None:
    v = np.eye(3)
    with pytest.raises(ValueError, match="at least 4 vanishing-point pairs"):
        vg.estimate_infinite_homography(v, v)


def test_three_coplanar_vanishing_directions() -> None:
    K = syn.random_K(np.random.default_rng(0))
    dirs = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, 0.2], [1.0, 1.0, 0.4], [0.1, 0.2, 1.0]])  # 2 = 0 + 1
    v1 = _directions_to_vanishing(K, np.eye(3), dirs)
    v0 = _directions_to_vanishing(K, syn.rot([0.1, 0.2, 0.3]), dirs)
    with pytest.raises(ValueError, match=r"\(0, 1, 2\) are collinear.*coplanar"):
        vg.estimate_infinite_homography(v1, v0)


def test_coincident_vanishing_points() -> None:
    K = syn.random_K(np.random.default_rng(1))
    dirs = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, 0.2], [0.3, 0.1, 1.0], [-2.0, 0.0, -0.4], [1.0, 1.0, 1.0]])
    v = _directions_to_vanishing(K, np.eye(3), dirs)  # direction 3 = -direction 0
    with pytest.raises(ValueError, match="vanishing points 0 and 3 coincide"):
        vg.estimate_infinite_homography(v, v)


def test_zero_vanishing_point() -> None:
    v = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]])
    with pytest.raises(ValueError, match="zero vector"):
        vg.estimate_infinite_homography(v, v)


def test_vanishing_point_degenerate_segments() -> None:
    with pytest.raises(ValueError, match="at least 2 segments"):
        vg.vanishing_point(np.array([[[0, 0], [1, 1]]], float))
    with pytest.raises(ValueError, match="segment 1 has coincident end points"):
        vg.vanishing_point(np.array([[[0, 0], [10, 1]], [[5, 5], [5, 5]]], float))
    with pytest.raises(ValueError, match="one image line"):
        vg.vanishing_point(np.array([[[0, 0], [10, 10]], [[20, 20], [30, 30]], [[-5, -5], [-1, -1]]], float))
    with pytest.raises(ValueError, match=r"shape \(M, 2, 2\)"):
        vg.vanishing_point(np.zeros((3, 2)))


@pytest.mark.parametrize("angle", [176.0, 179.9, 180.0])
def test_rotation_too_close_to_180_degrees(angle: float) -> None:
    rng = np.random.default_rng(2)
    K = syn.random_K(rng)
    H_inf = K @ syn.rot(np.radians(angle) * np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])) @ np.linalg.inv(K)
    with pytest.raises(ValueError, match="180 deg"):
        vg.infinite_homography_power(H_inf, 0.5)
    with pytest.raises(ValueError, match="180 deg"):
        vg.plan_camera_trajectory(H_inf, H_inf, SQUARE, S)


def test_negative_real_eigenvalues_are_refused() -> None:
    # What noise does to a rotation near 180 deg: the complex pair splits
    # into two negative reals and the principal power is complex.
    K = syn.random_K(np.random.default_rng(4))
    H_inf = K @ np.diag([-1.02, -0.98, 1.0 / (1.02 * 0.98)]) @ np.linalg.inv(K)
    with pytest.raises(ValueError, match="negative real eigenvalues"):
        vg.infinite_homography_power(H_inf, 0.3)


def test_the_rotation_limit_is_configurable() -> None:
    K = syn.random_K(np.random.default_rng(6))
    H_inf = K @ syn.rot([0.0, 0.0, np.radians(120.0)]) @ np.linalg.inv(K)
    with pytest.raises(ValueError, match="limit 100.0 deg"):
        vg.infinite_homography_power(H_inf, 0.5, max_rotation_deg=100.0)


def test_s_outside_the_unit_interval() -> None:
    with pytest.raises(ValueError, match=r"s must lie in \[0, 1\]"):
        vg.plan_camera_trajectory(np.eye(3), np.eye(3), SQUARE, [0.0, 1.5])
    plan = vg.make_trajectory_plan(np.eye(3), np.eye(3), SQUARE)
    with pytest.raises(ValueError, match=r"s must lie in \[0, 1\]"):
        plan.evaluate_at(-0.1)


def test_singular_matrices() -> None:
    with pytest.raises(ValueError, match="singular"):
        vg.infinite_homography_power(np.diag([1.0, 1.0, 0.0]), 0.5)
    with pytest.raises(ValueError, match="zero matrix"):
        vg.scale_homography(np.zeros((3, 3)), np.eye(3))
    with pytest.raises(ValueError, match="3x3"):
        vg.scale_homography(np.eye(2), np.eye(3))


def test_point_behind_the_camera_along_the_plan() -> None:
    # Camera translating through the plane of a point: the true path puts it
    # behind the camera, the plan must say so rather than return garbage.
    rng = np.random.default_rng(8)
    K = syn.random_K(rng)
    scene = syn.random_scene(rng)
    X_WC1 = syn.look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    X_WC0 = syn.Pose(X_WC1.R @ syn.rot([0.0, np.radians(100.0), 0.0]), np.array([0.1, 0.0, 0.6]))
    scene = syn.Scene(K, scene.X_FC, scene.plane_W, scene.directions_W, scene.segments_W, scene.segment_direction)
    H, H_inf = syn.true_homographies(scene, X_WC0, X_WC1)
    _, z = syn.true_camera_trajectory(scene, X_WC0, X_WC1, np.linspace(0, 1, 101))
    assert z.min() < 0  # ground truth agrees
    with pytest.raises(ValueError, match="behind the camera"):
        vg.make_trajectory_plan(H, H_inf, syn.project(K, X_WC1, scene.plane_W)[0])


def test_hand_eye_degenerate_inputs() -> None:
    case = CASES[8]
    H, H_inf, v0, v1 = estimate(case)
    with pytest.raises(ValueError, match="at least one calibration rotation"):
        vg.estimate_hand_eye_term(H, [], v1.points)
    with pytest.raises(ValueError, match="too small"):
        vg.estimate_hand_eye_term(H, [(np.eye(3), np.eye(3)), (np.eye(3), np.eye(3))], v1.points)
    with pytest.raises(ValueError, match="pair"):
        vg.estimate_hand_eye_term(H, [np.eye(3)], v1.points)
    with pytest.raises(ValueError, match=r"x must have shape \(8, 3\)"):
        vg.plan_tool_trajectory(H, H_inf, v1.points, np.zeros((7, 3)), S)


def test_shapes_and_point_formats() -> None:
    case = CASES[9]
    H, H_inf, v0, v1 = estimate(case)
    P2 = vg.plan_camera_trajectory(H, H_inf, v1.points, S)
    P3 = vg.plan_camera_trajectory(H, H_inf, 2.0 * np.c_[v1.points, np.ones(8)], S)  # homogeneous, w = 2
    assert np.allclose(P2, P3, atol=1e-9)
    assert vg.plan_camera_trajectory(H, H_inf, v1.points, 0.5).shape == (1, 8, 2)
    H2 = vg.estimate_homography(np.c_[v1.points, np.ones(8)], v0.points)
    assert np.allclose(vg.scale_homography(H2, H_inf), H, atol=1e-9 * np.abs(H).max())
    with pytest.raises(ValueError, match="point at infinity"):
        vg.estimate_homography(np.c_[v1.points, np.r_[np.zeros(1), np.ones(7)]], v0.points)
    with pytest.raises(ValueError, match="p_from has 8 points but p_to has 7"):
        vg.estimate_homography(v1.points, v0.points[:7])


def test_fit_reports_conditioning_and_residuals() -> None:
    case = CASES[10]
    v0, v1 = syn.view(case.scene, case.X_WC0), syn.view(case.scene, case.X_WC1)
    fit = vg.fit_homography(v1.points, v0.points)
    assert fit.num_points == 8 and fit.residual_max_px <= 1e-9 and 1.0 <= fit.condition < 1e4
    rng = np.random.default_rng(0)
    noisy = vg.fit_homography(v1.points, v0.points + rng.normal(scale=0.5, size=(8, 2)))
    assert 0.05 < noisy.residual_rms_px < 1.0


# --------------------------------------------------------------------------
# Property tests. Every example carries a valid input, built so by
# construction (well-conditioned, in range) and with its true answer known
# from the synthetic geometry, which must be accepted and answered correctly;
# and an arbitrary input (NaN, inf, overflow, coincident points, wrong sizes,
# random matrices) which may be refused, but only with ValueError, and is
# never answered with NaN or inf. A function that refused everything (or
# answered wrongly) fails on the valid half. Where valid geometry can still be
# near-degenerate (parallel edges seen almost end-on or almost coplanar with
# the camera centre), the test measures the conditioning itself and allows a
# refusal only there, and requires at least 80 % well-conditioned examples.

_coord = st.one_of(
    st.floats(-1e3, 1e3, allow_nan=False),
    st.sampled_from([0.0, 1.0, 2.0, 100.0, np.nan, np.inf, 1e200, -1e-300]),
)


def _pixels(n_max: int = 9, cols: int = 2):
    return st.integers(0, n_max).flatmap(lambda n: hnp.arrays(float, (n, cols), elements=_coord))


_matrix = st.one_of(
    hnp.arrays(float, (3, 3), elements=_coord),
    hnp.arrays(float, (3, 3), elements=st.floats(-2, 2)).map(lambda m: np.eye(3) + 0.3 * m),
)


def _finite(out) -> bool:
    if isinstance(out, np.ndarray):
        return bool(np.all(np.isfinite(out)))
    return True


def _refused_or_finite(call) -> None:
    """Arbitrary input: refused with ValueError (any other exception fails), or a finite answer."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", vg.HandEyeRankWarning)
            out = call()
    except ValueError:
        return
    assert _finite(out)


def _transfer(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:3]


_PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_nonzero_scale = st.floats(0.1, 10.0) | st.floats(-10.0, -0.1)
# Relative tolerance of the peak image speed (against _true_peak_image_speed).
SPEED_TOL = 1e-5


@st.composite
def _point_pairs(draw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """4-9 points in general position and their images under a known homography G.

    The points lie on a circle (no three collinear; a conic is no degeneracy for
    H), at angles jittered by at most a fifth of their spacing, so no two come
    close. G = similarity x a perspective about the circle's centre with
    w = 1 + g.(p - c) / r in [0.71, 1.29] on the circle: finite, positive depths,
    det G > 0.
    """
    n = draw(st.integers(4, 9))
    jitter = draw(hnp.arrays(float, n, elements=st.floats(-0.2, 0.2)))
    theta = draw(st.floats(-np.pi, np.pi)) + 2.0 * np.pi * (np.arange(n) + jitter) / n
    r = draw(st.floats(5.0, 500.0))
    c = draw(hnp.arrays(float, 2, elements=st.floats(-1000.0, 1000.0)))
    p = c + r * np.c_[np.cos(theta), np.sin(theta)]
    g = draw(hnp.arrays(float, 2, elements=st.floats(-0.2, 0.2)))
    T_c = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
    persp = np.eye(3)
    persp[2, :2] = g / r
    phi, k = draw(st.floats(-np.pi, np.pi)), draw(st.floats(0.3, 3.0))
    t = draw(hnp.arrays(float, 2, elements=st.floats(-500.0, 500.0)))
    S = np.array([[k * np.cos(phi), -k * np.sin(phi), t[0]], [k * np.sin(phi), k * np.cos(phi), t[1]], [0, 0, 1.0]])
    G = S @ np.linalg.inv(T_c) @ persp @ T_c
    q = np.c_[p, np.ones(n)] @ G.T
    assert np.all(q[:, 2] > 0.7)  # the construction, not the code under test
    return p, q[:, :2] / q[:, 2:3], G


@_PROPERTY
@given(
    pair=_point_pairs(),
    w=hnp.arrays(float, (2, 9), elements=st.floats(0.5, 2.0) | st.floats(-2.0, -0.5)),
    a=_pixels(),
    b=_pixels(),
    homogeneous=st.booleans(),
)
def test_property_homography_estimators(pair, w, a, b, homogeneous) -> None:
    # Valid: exact correspondences in general position are accepted and H maps
    # one set onto the other; as homogeneous rows (any nonzero w) too, and read
    # as vanishing points they give H_inf = G at det 1.
    p_from, p_to, G = pair
    n = len(p_from)
    tol = 1e-9 * (1.0 + np.abs(p_to).max())
    H = vg.estimate_homography(p_from, p_to)
    assert H.shape == (3, 3) and _finite(H)
    assert np.abs(_transfer(H, p_from) - p_to).max() <= tol
    h_from = w[0, :n, None] * np.c_[p_from, np.ones(n)]
    h_to = w[1, :n, None] * np.c_[p_to, np.ones(n)]
    H = vg.estimate_homography(h_from, h_to)
    assert np.abs(_transfer(H, p_from) - p_to).max() <= tol
    H_inf = vg.estimate_infinite_homography(h_from, h_to)
    assert np.linalg.det(H_inf) == pytest.approx(1.0, abs=1e-9)
    assert np.abs(_transfer(H_inf, p_from) - p_to).max() <= tol
    G1 = G / np.cbrt(np.linalg.det(G))
    assert np.abs(H_inf - G1).max() <= 1e-7 * np.abs(G1).max()
    # Arbitrary.
    if homogeneous:
        a, b = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
        fns = [vg.estimate_infinite_homography, vg.estimate_homography]
    else:
        fns = [vg.estimate_homography]
    for fn in fns:
        _refused_or_finite(lambda: fn(a, b))


@st.composite
def _parallel_edges(draw) -> tuple[np.ndarray, np.ndarray, float]:
    """Image segments of 2-5 parallel 3-D edges, the true vanishing point K d and
    an independent measure of how well the segments determine it.

    Camera at the origin looking along +z (C = W); the edges' centres spread round
    the optical axis at depths 1-3 m, so every end point is in front (z >= 0.7).
    The measure: each edge and the camera centre span a plane with unit normal
    n_j ~ c_j x d; the vanishing direction is the null vector of the stacked n_j,
    well determined when their second singular value is not small and no edge is
    seen end-on (|c_j x d| / |c_j| not small).
    """
    fx = draw(st.floats(200.0, 1500.0))
    K = np.array([[fx, draw(st.floats(-0.05, 0.05)) * fx, draw(st.floats(0.0, 640.0))],
                  [0.0, fx * draw(st.floats(0.9, 1.1)), draw(st.floats(0.0, 480.0))],
                  [0.0, 0.0, 1.0]])
    az, el = draw(st.floats(-np.pi, np.pi)), draw(st.floats(-np.pi / 2, np.pi / 2))
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    m = draw(st.integers(2, 5))
    phase = draw(st.floats(-np.pi, np.pi))
    jit = draw(hnp.arrays(float, (m, 2), elements=st.floats(-0.1, 0.1)))
    ang = phase + 2.0 * np.pi * np.arange(m) / (m + 1)
    uv = 0.4 * np.c_[np.cos(ang), np.sin(ang)] + jit
    z = draw(hnp.arrays(float, m, elements=st.floats(1.0, 3.0)))
    centres = z[:, None] * np.c_[uv, np.ones(m)]
    half = draw(hnp.arrays(float, m, elements=st.floats(0.05, 0.3)))
    ends = np.stack([centres - half[:, None] * d, centres + half[:, None] * d], axis=1)  # (m, 2, 3)
    pix = ends @ K.T
    segs = pix[..., :2] / pix[..., 2:3]
    normals = np.cross(centres, d)
    end_on = np.linalg.norm(normals, axis=1) / np.linalg.norm(centres, axis=1)
    spread = np.linalg.svd(normals / np.linalg.norm(normals, axis=1, keepdims=True), compute_uv=False)[1]
    v_true = K @ d
    return segs, v_true / np.linalg.norm(v_true), float(min(end_on.min(), spread))


def test_property_vanishing_point() -> None:
    tally = {"examples": 0, "well_conditioned": 0, "refused": 0}

    @_PROPERTY
    @given(edges=_parallel_edges(), seg=st.integers(0, 5).flatmap(lambda m: hnp.arrays(float, (m, 2, 2), elements=_coord)))
    def check(edges, seg) -> None:
        segs, v_true, quality = edges
        tally["examples"] += 1
        try:
            v = vg.vanishing_point(segs)
        except ValueError:
            # Refusal is legitimate only where the geometry itself is (near) degenerate.
            assert quality < 0.05, f"well-conditioned edges refused (quality {quality:.3f})"
            tally["refused"] += 1
        else:
            assert v.shape == (3,) and _finite(v) and np.linalg.norm(v) == pytest.approx(1.0)
            if quality >= 0.05:
                assert np.linalg.norm(np.cross(v, v_true)) <= 1e-9
        tally["well_conditioned"] += quality >= 0.05
        # Arbitrary.
        _refused_or_finite(lambda: vg.vanishing_point(seg))

    check()
    assert tally["well_conditioned"] >= 0.8 * tally["examples"], tally
    assert tally["refused"] <= 0.2 * tally["examples"], tally


def _dense_camera_path(scene: syn.Scene, X_WC0: syn.Pose, X_WC1: syn.Pose, s: np.ndarray) -> np.ndarray:
    """syn.true_camera_trajectory's pixels, vectorized over s (for dense paths):
    R(s) = R0 exp(s w), p(s) = (1 - s) p0 + s p1, pixels K R(s)^T (p_W - p(s))."""
    w = Rotation.from_matrix(X_WC0.R.T @ X_WC1.R).as_rotvec()
    R = X_WC0.R @ Rotation.from_rotvec(s[:, None] * w).as_matrix()  # (S, 3, 3)
    p = (1.0 - s)[:, None] * X_WC0.p + s[:, None] * X_WC1.p  # (S, 3)
    p_C = np.einsum("sji,snj->sni", R, scene.plane_W[None] - p[:, None])  # (S, N, 3)
    uvw = p_C @ scene.K.T
    return uvw[..., :2] / uvw[..., 2:3]


def test_dense_camera_path_is_the_true_camera_trajectory() -> None:
    case = CASES[0]
    s = np.linspace(0.0, 1.0, 7)
    P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, s)
    assert np.abs(_dense_camera_path(case.scene, case.X_WC0, case.X_WC1, s) - P_true).max() <= 1e-9


def _true_peak_image_speed(scene: syn.Scene, X_WC0: syn.Pose, X_WC1: syn.Pose) -> float:
    """max over s and points of |dP/ds| on the true camera path, by differences
    (h = 1e-6, one-sided at the ends) of the true path: on 1001 samples to locate
    the peak, then on a fine grid around it to measure it. (Chord speeds would
    not do: on a steep flank at an end of [0, 1] a chord averages the peak away,
    and they can point at the wrong end.)"""

    def speed(s: np.ndarray) -> np.ndarray:
        lo, hi = np.maximum(s - 1e-6, 0.0), np.minimum(s + 1e-6, 1.0)
        v = (_dense_camera_path(scene, X_WC0, X_WC1, hi) - _dense_camera_path(scene, X_WC0, X_WC1, lo)) / (hi - lo)[:, None, None]
        return np.linalg.norm(v, axis=2).max(axis=1)

    dense = np.linspace(0.0, 1.0, 1001)
    k = int(np.argmax(speed(dense)))
    fine = np.linspace(dense[max(k - 2, 0)], dense[min(k + 2, dense.size - 1)], 201)
    return float(speed(fine).max())


def _case_from(seed_angle: tuple[int, float | None]) -> syn.Case:
    seed, angle = seed_angle
    rng = np.random.default_rng(seed)
    return syn.random_case(rng) if angle is None else syn.random_large_rotation_case(rng, angle)


# A valid task by construction: random scene and start/desired poses whose true
# camera- and tool-frame paths keep the target at least 0.1 m in front of the
# camera, rotations up to 170 deg (the planner's limit is 175).
_task = st.tuples(st.integers(0, 2**32 - 1), st.none() | st.floats(100.0, 170.0)).map(_case_from)
_s = st.floats(0.0, 1.0) | hnp.arrays(float, st.integers(1, 6), elements=st.floats(0.0, 1.0))


# Shrinking a seed gives an unrelated task, not a simpler one: report the first failure.
@settings(_PROPERTY, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(
    case=_task,
    scales=st.tuples(_nonzero_scale, _nonzero_scale),
    s_valid=_s,
    calibration_deg=st.floats(15.0, 40.0),
    H=_matrix,
    H_inf=_matrix,
    p=_pixels(6),
    x=st.none() | hnp.arrays(float, (4, 3), elements=_coord),
    s=st.one_of(st.floats(-0.5, 1.5), st.just(np.nan), hnp.arrays(float, (3,), elements=st.floats(0, 1))),
)
def test_property_planner(case, scales, s_valid, calibration_deg, H, H_inf, p, x, s) -> None:
    # Valid: the exact homographies of a feasible task, at arbitrary nonzero
    # scales, give the true scale, rotation power, image paths, hand-eye term
    # and peak image speed.
    sc = case.scene
    H_true, H_inf_true = syn.true_homographies(sc, case.X_WC0, case.X_WC1)
    a, b = scales
    p1 = syn.view(sc, case.X_WC1).points
    ss = np.atleast_1d(s_valid)

    Hs = vg.scale_homography(a * H_true, b * H_inf_true, p1)
    assert np.abs(Hs - H_true).max() <= 1e-9 * np.abs(H_true).max()

    rotvec = Rotation.from_matrix(case.X_WC0.R.T @ case.X_WC1.R).as_rotvec()
    K, K_inv = sc.K, np.linalg.inv(sc.K)
    power = vg.infinite_homography_power(b * H_inf_true, ss)
    truth = np.array([K @ syn.rot(sk * rotvec) @ K_inv for sk in ss])
    assert np.abs(power - truth).max() <= 1e-9 * np.abs(truth).max()

    P = vg.plan_camera_trajectory(a * H_true, b * H_inf_true, p1, s_valid)
    assert P.shape == (ss.size, 8, 2)
    assert np.abs(P - syn.true_camera_trajectory(sc, case.X_WC0, case.X_WC1, ss)[0]).max() <= 1e-6

    x_true = syn.true_hand_eye_term(sc, case.X_WC1)
    rotations = [syn.true_homographies(sc, X_WCr, case.X_WC0)
                 for X_WCr in syn.calibration_poses(case.X_WF0, sc, AXES_2, calibration_deg)]
    with warnings.catch_warnings():
        warnings.simplefilter("error", vg.HandEyeRankWarning)  # two axes: full rank
        x_est = vg.estimate_hand_eye_term(H_true, rotations, p1)
    assert np.linalg.norm(x_est - x_true) <= 1e-8 * np.linalg.norm(x_true)

    P = vg.plan_tool_trajectory(a * H_true, b * H_inf_true, p1, x_true, s_valid)
    assert np.abs(P - syn.true_tool_trajectory(sc, case.X_WF0, case.X_WF1, ss)[0]).max() <= 1e-6

    speed = vg.max_image_speed(vg.make_trajectory_plan(a * H_true, b * H_inf_true, p1))
    assert speed == pytest.approx(_true_peak_image_speed(sc, case.X_WC0, case.X_WC1), rel=SPEED_TOL)

    # Arbitrary.
    for call in (
        lambda: vg.scale_homography(H, H_inf),
        lambda: vg.infinite_homography_power(H_inf, s),
        lambda: vg.plan_camera_trajectory(H, H_inf, p, s),
        lambda: vg.plan_tool_trajectory(H, H_inf, p, x, s),
        lambda: vg.estimate_hand_eye_term(H, [(H, H_inf), (H_inf, H)], p),
        lambda: vg.max_image_speed(vg.make_trajectory_plan(H, H_inf, p)),
    ):
        _refused_or_finite(call)



# --------------------------------------------------------------------------
# The simulator's ground-truth projection (uvs.diagrams.views, what the
# IdealFeatureCamera-free tests and `uvs render` compare against) checked
# against the independent pinhole truth of tests/ground_truth.py.


def test_independent_projection_by_hand() -> None:
    import ground_truth as gt
    from pydrake.math import RigidTransform, RollPitchYaw

    K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
    # Camera at the origin looking along +z: u = 500 * 0.1 / 2 + 320, v = 480 * -0.2 / 2 + 240.
    uv, z = gt.project(K, RigidTransform(), np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 5.0]]))
    assert np.allclose(uv, [[345.0, 192.0], [320.0, 240.0]], atol=1e-12) and np.allclose(z, [2.0, 5.0])
    # Camera at (1, 2, 3) turned 90 deg about its z axis: world +x is camera -y.
    X_WC = RigidTransform(RollPitchYaw(0.0, 0.0, np.pi / 2), [1.0, 2.0, 3.0])
    uv, z = gt.project(K, X_WC, np.array([[1.5, 2.0, 5.0]]))
    assert np.allclose(uv, [[320.0, 240.0 - 480.0 * 0.5 / 2.0]], atol=1e-9) and np.allclose(z, [2.0])


# The third camera has fx != fy (300, 292 px) and another mount.
_OTHER_SCENARIO = str(Path(__file__).parent / "scenarios" / "other_camera_and_mount.yaml")


@pytest.mark.parametrize("name", ["case1", "case2", _OTHER_SCENARIO], ids=["case1", "case2", "other"])
def test_views_ground_truth_matches_the_independent_projection(name: str) -> None:
    import ground_truth as gt
    from pydrake.math import RigidTransform, RollPitchYaw

    from uvs.diagrams import views
    from uvs.diagrams.scenario import load_scenario
    from uvs.models.target_model import load_target_model

    scenario = load_scenario(name)
    target = load_target_model(scenario.target.model)
    K = scenario.camera.intrinsics()
    size = (scenario.camera.width, scenario.camera.height)
    X_WT = scenario.X_WT()
    assert name != _OTHER_SCENARIO or K[0, 0] != K[1, 1]
    rng = np.random.default_rng(sum(map(ord, scenario.name)))
    poses = [scenario.X_WC_desired(), scenario.X_WC_start()]
    for _ in range(3):  # the desired view, moved by a few cm and degrees
        X_delta = RigidTransform(RollPitchYaw(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.03, size=3))
        poses.append(scenario.X_WC_desired() @ X_delta)
    for X_WC in poses:
        want = gt.target_features(K, X_WC, X_WT, target, size)
        got = views.ground_truth_features(K, X_WC, X_WT, target, size)
        assert got.points.shape == want.points.shape and got.segments.shape == want.segments.shape
        assert want.num_points >= 4 and want.num_segments >= 8 and np.all(np.isfinite(want.points))
        assert np.abs(got.points - want.points).max() <= 1e-9
        assert np.abs(got.segments - want.segments).max() <= 1e-9
        assert np.array_equal(got.point_valid, want.point_valid)
        assert np.array_equal(got.segment_valid, want.segment_valid)
        assert np.array_equal(got.segment_direction, want.segment_direction)
        assert got.image_size == want.image_size == size
        # And views.project itself, depths included, on points around the target.
        p_W = gt.to_frame(X_WT, rng.uniform(-0.2, 0.2, size=(20, 3)))
        (uv, z), (uv_gt, z_gt) = views.project(K, X_WC, p_W), gt.project(K, X_WC, p_W)
        assert np.abs(uv - uv_gt).max() <= 1e-9 and np.abs(z - z_gt).max() <= 1e-12


# --------------------------------------------------------------------------
# Visibility: the retreat detour (beyond the paper)


def _assert_ends_and_fast_path(plan: vg.ImageTrajectoryPlan, v0: syn.View, v1: syn.View) -> None:
    """The plan starts at the current image and ends at the taught one, and its fast path and
    analytic derivative agree with the vectorised evaluation and with differences."""
    np.testing.assert_allclose(plan.evaluate(0.0)[0], v0.points, atol=1e-7)
    np.testing.assert_allclose(plan.evaluate(1.0)[0], v1.points, atol=1e-9)
    np.testing.assert_allclose(plan.evaluate_at(0.37), plan.evaluate(0.37)[0], atol=1e-9)
    h = 1e-6
    numeric = (plan.evaluate(0.37 + h)[0] - plan.evaluate(0.37 - h)[0]) / (2 * h)
    np.testing.assert_allclose(plan.derivative_at(0.37), numeric, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(plan.derivative(0.37)[0], plan.derivative_at(0.37), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("case", LARGE[:2] + CASES[:3], ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_a_retreat_plan_is_the_image_of_the_camera_backing_away_along_its_axis(case: syn.Case) -> None:
    """With the true principal point, the planned pixels are exactly the projections from
    the straight-line + geodesic pose backed off along its own optical axis by
    retreat x (harmonic mean depth at the taught pose) x sin(pi s)."""
    H, H_inf, v0, v1 = estimate(case)
    K = case.scene.K
    retreat = 0.3
    plan = vg.make_trajectory_plan(H, H_inf, v1.points, retreat=retreat, principal_guess=(K[0, 2], K[1, 2]))
    z1 = syn.project(K, case.X_WC1, case.scene.plane_W)[1]
    delta = retreat / np.mean(1.0 / z1)
    truth = []
    for s, X in zip(S, syn.geodesic_path(case.X_WC0, case.X_WC1, S)):
        backed = X @ syn.Pose(np.eye(3), np.array([0.0, 0.0, -delta * np.sin(np.pi * s)]))
        truth.append(syn.project(K, backed, case.scene.plane_W)[0])
    assert np.abs(plan.evaluate(S) - np.array(truth)).max() <= 1e-6
    _assert_ends_and_fast_path(plan, v0, v1)


def _retimed_path(X0: syn.Pose, X1: syn.Pose, s: np.ndarray, lag: float) -> list[syn.Pose]:
    """The frame u(s) along its straight line and v(s) along its geodesic (ground truth)."""
    u, _, v, _ = vg.plan_timing(s, lag)
    w = Rotation.from_matrix(X0.R.T @ X1.R).as_rotvec()
    return [syn.Pose(X0.R @ syn.rot(float(vi) * w), (1 - ui) * X0.p + ui * X1.p) for ui, vi in zip(u, v)]


@pytest.mark.parametrize("lag", [0.0, 0.3, -0.5, 0.99, -0.99])
def test_plan_timing_keeps_the_ends_and_holds_back_the_lagging_motion(lag: float) -> None:
    """u and v run from 0 to 1, monotone, derivatives bounded by 3 and equal to the
    numerical ones; a positive lag keeps the rotation behind the translation all the way."""
    s = np.linspace(0.0, 1.0, 2001)
    u, du, v, dv = vg.plan_timing(s, lag)
    for w, dw in ((u, du), (v, dv)):
        assert w[0] == 0.0 and w[-1] == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.diff(w) >= -1e-15) and np.all(dw >= 0) and dw.max() <= 3.75
        np.testing.assert_allclose(np.gradient(w, s)[5:-5], dw[5:-5], atol=5e-3)  # (one sample at a window edge)
    if lag == 0.0:
        np.testing.assert_array_equal(u, s)
        np.testing.assert_array_equal(v, s)
    else:
        behind, ahead = (v, u) if lag > 0 else (u, v)
        assert np.all(behind <= ahead + 1e-15) and np.max(ahead - behind) > 0.2 * abs(lag)


@pytest.mark.parametrize("lag", [0.6, -0.6, 0.99])
@pytest.mark.parametrize("case", LARGE[:2] + CASES[:3], ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_a_retimed_plan_is_the_image_of_the_same_line_and_geodesic_out_of_step(case: syn.Case, lag: float) -> None:
    """rotation_lag L: the planned pixels are the projections from the frame u(s) along the
    very straight line and v(s) along the very geodesic of the shortest plan (``plan_timing``;
    L > 0: the rotation lags, L < 0: the translation), camera frame and tool frame."""
    H, H_inf, v0, v1 = estimate(case)
    x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
    camera = vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=lag)
    truth = [syn.project(case.scene.K, X, case.scene.plane_W)[0] for X in _retimed_path(case.X_WC0, case.X_WC1, S, lag)]
    assert np.abs(camera.evaluate(S) - np.array(truth)).max() <= 1e-6
    tool = vg.make_trajectory_plan(H, H_inf, v1.points, x, rotation_lag=lag)
    truth = [syn.project(case.scene.K, X @ case.scene.X_FC, case.scene.plane_W)[0]
             for X in _retimed_path(case.X_WF0, case.X_WF1, S, lag)]
    assert np.abs(tool.evaluate(S) - np.array(truth)).max() <= 1e-6
    assert tool.rotation_lag == lag and tool.rotation_angle_deg == pytest.approx(
        vg.make_trajectory_plan(H, H_inf, v1.points, x).rotation_angle_deg)
    for plan in (camera, tool):
        _assert_ends_and_fast_path(plan, v0, v1)
    with pytest.raises(ValueError, match="rotation_lag"):
        vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=1.0)


def _turned_path(X0: syn.Pose, X1: syn.Pose, s: np.ndarray, lag: float, turn: np.ndarray,
                 R_FC: np.ndarray | None = None) -> list[syn.Pose]:
    """Ground truth of a turned plan: the frame on its straight line and geodesic (retimed by
    ``lag``), its camera turned by exp(sin(pi s) [turn]x) in the camera's own frame; for a
    tool frame (R_FC given) the tool turns with its camera, so by R_FC R_c R_FC^T."""
    out = []
    for si, X in zip(s, _retimed_path(X0, X1, s, lag)):
        R_c = syn.rot(float(np.sin(np.pi * si)) * np.asarray(turn))
        out.append(syn.Pose(X.R @ (R_c if R_FC is None else R_FC @ R_c @ R_FC.T), X.p))
    return out


@pytest.mark.parametrize("lag", [0.0, -0.6])
@pytest.mark.parametrize("case", LARGE[:2] + CASES[:3], ids=lambda c: f"{c.angle_deg:.0f}deg")
def test_a_turned_plan_is_the_image_of_the_same_line_with_the_camera_turned_off_its_geodesic(
        case: syn.Case, lag: float) -> None:
    """turn w with the true K: the planned pixels are the projections from the frame on the
    very straight line of the shortest plan, its camera turned by exp(sin(pi s) [w]x) off the
    geodesic (none at either end); camera frame and tool frame (the tool turns with it)."""
    H, H_inf, v0, v1 = estimate(case)
    K = case.scene.K
    x = vg.estimate_hand_eye_term(H, calibration(case, v0, AXES_2), v1.points)
    w = np.array([0.12, -0.07, 0.05])
    camera = vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=lag, turn=w, intrinsics_guess=K)
    truth = [syn.project(K, X, case.scene.plane_W)[0] for X in _turned_path(case.X_WC0, case.X_WC1, S, lag, w)]
    assert np.abs(camera.evaluate(S) - np.array(truth)).max() <= 1e-6
    R_FC = case.scene.X_FC.R
    tool = vg.make_trajectory_plan(H, H_inf, v1.points, x, rotation_lag=lag, turn=w, intrinsics_guess=K)
    truth = [syn.project(K, X @ case.scene.X_FC, case.scene.plane_W)[0]
             for X in _turned_path(case.X_WF0, case.X_WF1, S, lag, w, R_FC)]
    assert np.abs(tool.evaluate(S) - np.array(truth)).max() <= 1e-6
    for plan in (camera, tool):
        assert plan.turn == tuple(w) and plan.turn_deg == pytest.approx(np.degrees(np.linalg.norm(w)))
        _assert_ends_and_fast_path(plan, v0, v1)
    # A guessed K moves only the turn's image, not the ends: f 10 % off, the centre 10 px off
    # move the planned pixels at mid-path by about the turn's angle times f's error.
    guess = K @ np.diag([1.1, 1.1, 1.0]) + np.array([[0, 0, 10.0], [0, 0, -10.0], [0, 0, 0]])
    rough = vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=lag, turn=w, intrinsics_guess=guess)
    np.testing.assert_allclose(rough.evaluate(0.0)[0], v0.points, atol=1e-7)
    np.testing.assert_allclose(rough.evaluate(1.0)[0], v1.points, atol=1e-9)
    off = np.abs(rough.evaluate(0.5)[0] - camera.evaluate(0.5)[0]).max()
    assert 0.05 < off <= 3.0 * np.linalg.norm(w) * (0.1 * K[0, 0] + 10.0), off
    with pytest.raises(ValueError, match="intrinsics_guess"):
        vg.make_trajectory_plan(H, H_inf, v1.points, turn=w)
    with pytest.raises(ValueError, match="turn"):
        vg.make_trajectory_plan(H, H_inf, v1.points, turn=[0.1, np.nan, 0.0], intrinsics_guess=K)


def test_where_no_retiming_keeps_the_view_a_turn_does_on_the_same_line_before_any_retreat() -> None:
    """Beyond every lag's margin: the camera turns off its geodesic and the line stays the
    shortest one (no retreat); the true camera of that motion keeps the margin. Without
    turns the planner falls back on a retreat, as before."""
    case = LARGE[1]  # 150 deg
    H, H_inf, v0, v1 = estimate(case)
    K, size = case.scene.K, (640, 480)
    shortest = vg.make_trajectory_plan(H, H_inf, v1.points)
    lag_margins = [vg.plan_view_margin(vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=lag), size)
                   for lag in vg.VISIBILITY_LAGS]
    m_start = vg.plan_view_margin(shortest, size, num_samples=1)
    needed = (max(lag_margins) + m_start) / 2.0  # more than any retiming gives
    chosen = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed,
                                             intrinsics_guess=K)
    plan = chosen.plan
    assert chosen.kind == "visibility" and chosen.margin_px >= needed
    assert plan.retreat == 0.0 and 0.0 < plan.turn_deg <= max(vg.VISIBILITY_TURNS_DEG)
    # The plan is the image of the camera on the shortest plan's line, turned off its geodesic.
    s = np.linspace(0, 1, 65)
    seen = np.array([syn.project(K, X, case.scene.plane_W)[0] for X in
                     _turned_path(case.X_WC0, case.X_WC1, s, plan.rotation_lag, np.asarray(plan.turn))])
    np.testing.assert_allclose(plan.evaluate(s), seen, atol=1e-6)
    margin = np.minimum(np.minimum(seen[..., 0], 640 - seen[..., 0]), np.minimum(seen[..., 1], 480 - seen[..., 1]))
    assert margin.min() >= needed - 1e-6
    detour = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed, turns_deg=())
    assert detour.plan.retreat > 0 and detour.plan.turn_deg == 0.0
    with pytest.raises(ValueError, match="intrinsics_guess"):
        vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed,
                                        intrinsics_guess=np.diag([0.0, K[1, 1], 1.0]))


@pytest.mark.parametrize("frame", ["camera", "tool"])
def test_a_start_no_retiming_keeps_in_view_gets_the_least_turn_and_its_true_camera_keeps_the_view(frame: str) -> None:
    """Domain start 0282 (tests/scenarios/looks_back_at_the_target.yaml), exact features: the
    shortest plan takes plate marks 33 px out of the image and no lag keeps them in. The plan
    turns the camera off its geodesic by the least of the candidate angles about any axis
    (none at the candidate below keeps the margin), no retreat, and the true camera on that
    motion (true K, true mount) keeps every mark 10 px inside the image (to within 0.5 px
    between the planner's samples)."""
    import ground_truth as gt
    from uvs.diagrams.scenario import load_scenario
    from uvs.models.target_model import load_target_model
    from uvs.systems.homography_estimator import estimate_homographies

    sc = load_scenario(str(Path(__file__).parent / "scenarios" / "looks_back_at_the_target.yaml"))
    K, size = sc.camera.intrinsics(), (sc.camera.width, sc.camera.height)
    target, X_WT = load_target_model(sc.target.model), sc.X_WT()
    f0, f1 = (gt.target_features(K, X, X_WT, target, size) for X in (sc.X_WC_start(), sc.X_WC_desired()))
    est = estimate_homographies(f0, f1)
    X_FC = sc.X_FC()
    plane_W = X_WT.multiply(target.plane_points_T().T).T
    x = None
    if frame == "tool":  # the exact hand-eye term x_i = K R_CF p_FC / z1_i
        z1 = sc.X_WC_desired().inverse().multiply(plane_W.T)[2]
        x = (K @ X_FC.rotation().matrix().T @ X_FC.translation())[None, :] / z1[:, None]
    chosen = vg.make_visible_trajectory_plan(est.H, est.H_inf, f1.points, x, image_size=size, margin_px=10.0,
                                             intrinsics_guess=K)
    plan = chosen.plan
    assert chosen.shortest_margin_px < -20.0
    assert chosen.kind == "visibility" and plan.retreat == 0.0 and plan.turn_deg > 0 and chosen.margin_px >= 10.0
    below = [a for a in vg.VISIBILITY_TURNS_DEG if a < plan.turn_deg]
    if below:
        for axis in vg.VISIBILITY_TURN_AXES:
            p = vg.make_trajectory_plan(est.H, est.H_inf, f1.points, x, rotation_lag=plan.rotation_lag,
                                        turn=np.radians(below[-1]) * np.asarray(axis), intrinsics_guess=K)
            assert vg.plan_view_margin(p, size) < 10.0
    s = np.linspace(0.0, 1.0, 129)
    R_FC = X_FC.rotation().matrix()
    if frame == "camera":
        X0, X1 = (syn.Pose(X.rotation().matrix(), X.translation()) for X in (sc.X_WC_start(), sc.X_WC_desired()))
        poses = _turned_path(X0, X1, s, plan.rotation_lag, np.asarray(plan.turn))
    else:
        X0, X1 = (syn.Pose(X.rotation().matrix(), X.translation()) for X in (sc.X_WF_start(), sc.X_WF_desired()))
        C = syn.Pose(R_FC, X_FC.translation())
        poses = [X @ C for X in _turned_path(X0, X1, s, plan.rotation_lag, np.asarray(plan.turn), R_FC)]
    seen = np.array([syn.project(K, X, plane_W)[0] for X in poses])
    np.testing.assert_allclose(plan.evaluate(s)[:, :len(plane_W)], seen, atol=1e-5)
    margin = np.minimum(np.minimum(seen[..., 0], size[0] - seen[..., 0]), np.minimum(seen[..., 1], size[1] - seen[..., 1]))
    assert margin.min() >= 9.5  # (the planner checks 65 samples; between them it may dip a fraction of a px)


def test_the_visible_plan_is_the_shortest_when_it_stays_in_view_and_the_least_detour_otherwise() -> None:
    case = LARGE[1]  # 150 deg
    H, H_inf, v0, v1 = estimate(case)
    size = (640, 480)
    shortest = vg.make_trajectory_plan(H, H_inf, v1.points)
    m0 = vg.plan_view_margin(shortest, size)
    easy = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=m0 - 1.0)
    assert easy.kind == "shortest" and easy.plan.retreat == 0.0 and easy.plan.rotation_lag == 0.0
    needed = m0 + 15.0  # the shortest path misses this margin by 15 px
    # First the same line, the camera turned off its geodesic in step, no retiming, no detour.
    turned = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed,
                                             intrinsics_guess=case.scene.K)
    assert turned.kind == "visibility" and turned.margin_px >= needed
    assert turned.plan.rotation_lag == 0.0 and turned.plan.retreat == 0.0 and turned.plan.turn_deg > 0
    # Without turns, the same line and geodesic retimed: the least lag that keeps the margin.
    retimed = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed, turns_deg=())
    assert retimed.kind == "visibility" and retimed.margin_px >= needed and retimed.shortest_margin_px == m0
    assert retimed.plan.retreat == 0.0 and retimed.plan.rotation_lag in vg.VISIBILITY_LAGS
    margins = {lag: vg.plan_view_margin(vg.make_trajectory_plan(H, H_inf, v1.points, rotation_lag=lag), size)
               for lag in vg.VISIBILITY_LAGS}
    least = abs(retimed.plan.rotation_lag)  # the least retiming that keeps the margin
    assert margins[retimed.plan.rotation_lag] == pytest.approx(retimed.margin_px) and retimed.margin_px >= needed
    assert all(m < needed for lag, m in margins.items() if abs(lag) < least)
    # Without lags: the least retreat that keeps the margin (to the bisection's resolution).
    chosen = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed, lags=(),
                                             turns_deg=())
    assert chosen.kind == "visibility" and chosen.margin_px >= needed and chosen.plan.retreat > 0
    assert chosen.plan.rotation_angle_deg == pytest.approx(shortest.rotation_angle_deg)  # still the geodesic
    for plan in (retimed.plan, chosen.plan):
        np.testing.assert_allclose(plan.evaluate(0.0)[0], v0.points, atol=1e-7)
        np.testing.assert_allclose(plan.evaluate(1.0)[0], v1.points, atol=1e-9)
    less = vg.make_trajectory_plan(H, H_inf, v1.points, retreat=0.9 * chosen.plan.retreat, principal_guess=(320, 240))
    assert vg.plan_view_margin(less, size) < needed  # 10 % less does not keep it
    # Beyond what any lag gives, a retreat (in step or timed with the closest lag) that keeps the margin.
    m_start = vg.plan_view_margin(shortest, size, num_samples=1)  # no plan asks for more than the start has
    assert m_start > max(margins.values())
    hard = (max(margins.values()) + m_start) / 2.0
    both = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=hard, turns_deg=())
    alone = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=hard, lags=(),
                                            turns_deg=())
    assert both.margin_px >= hard and 0 < both.plan.retreat and alone.plan.rotation_lag == 0.0
    none = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=needed, retreats=(),
                                           lags=(), turns_deg=())
    assert none.kind == "shortest" and none.margin_px == m0


def _brute_coincident(u: np.ndarray, tol: float) -> np.ndarray:
    i, j = np.triu_indices(u.shape[0], k=1)
    bad = np.linalg.norm(np.cross(u[i], u[j]), axis=1) <= tol
    return np.column_stack([i[bad], j[bad]])


@pytest.mark.parametrize("seed", range(40))
def test_coincident_pairs_are_exactly_the_pairs_the_cross_product_rule_finds(seed):
    """Planted near-coincident pairs, either sign, just inside and just outside the tolerance."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 60))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for _ in range(int(rng.integers(0, 6))):
        a, b = rng.choice(n, 2, replace=False)
        u[b] = rng.choice([-1.0, 1.0]) * u[a] + rng.normal(scale=rng.choice([0.0, 1e-11, 3e-10, 8e-10, 3e-9]), size=3)
        u[b] /= np.linalg.norm(u[b])
    np.testing.assert_array_equal(vg.coincident_pairs(u, 1e-9), _brute_coincident(u, 1e-9))


def test_the_geometry_memory_grows_with_the_point_count_not_its_square():
    """Defect: the coincidence check built every pair (3 000 points: ~620 MB, 8 000: 4.6 GB)."""
    import tracemalloc

    rng = np.random.default_rng(1)
    p_from = rng.uniform(0, 640, (3000, 2))
    H = np.array([[1.02, 0.03, 5.0], [-0.02, 0.98, -7.0], [1e-5, -2e-5, 1.0]])
    q = np.column_stack([p_from, np.ones(3000)]) @ H.T
    tracemalloc.start()
    fit = vg.fit_homography(p_from, q[:, :2] / q[:, 2:])
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    np.testing.assert_allclose(fit.H / fit.H[2, 2], H, atol=1e-8)
    assert peak < 20 * 2**20, f"peak {peak / 2**20:.0f} MiB"
    twin = p_from.copy()
    twin[2999] = twin[17]
    with pytest.raises(ValueError, match="p_from: points 17 and 2999 coincide"):
        vg.fit_homography(twin, q[:, :2] / q[:, 2:])


def test_a_start_near_the_border_asks_the_visible_plan_for_no_more_margin_than_it_has() -> None:
    """A re-plan from an image where a point is nearer the border than the margin asked
    for: no plan can give that margin at s = 0, so the plan keeps the start's margin
    instead: never nearer the border than the point is now (a retreat when the
    shortest path would go nearer), rather than giving up on visibility."""
    case = LARGE[1]  # 150 deg: the shortest path swings points outwards
    H, H_inf, v0, v1 = estimate(case)
    size = (640, 480)
    shortest = vg.make_trajectory_plan(H, H_inf, v1.points)
    start = shortest.evaluate_at(0.0)
    m_start = float(np.min(np.minimum(np.minimum(start[:, 0], 640 - start[:, 0]), np.minimum(start[:, 1], 480 - start[:, 1]))))
    m0 = vg.plan_view_margin(shortest, size)
    assert m0 < m_start  # the shortest path goes nearer the border than the start
    chosen = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=size, margin_px=m_start + 20.0)
    assert chosen.kind == "visibility" and chosen.margin_px == pytest.approx(m_start, abs=1e-5)
    np.testing.assert_allclose(chosen.plan.evaluate(1.0)[0], v1.points, atol=1e-9)
    # The least retreat that keeps it (not the largest detour on offer): 10 % less does not.
    less = vg.make_trajectory_plan(H, H_inf, v1.points, retreat=0.9 * chosen.plan.retreat, principal_guess=(320, 240))
    assert vg.plan_view_margin(less, size) < m_start - 1e-6
