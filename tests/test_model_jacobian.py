"""The model-based image Jacobian (systems/camera_model.py, JacobianEstimator
method "model") against a ground truth built here: a random pinhole camera
with skew on a random hand-eye mount of the real arm, looking at a plate of
marks ~1.15 m away plus a few points a few cm off it (the real target's
geometry, whose tilt / sideways-shift directions are weak), probed like the
Supervisor probes. The truth is only used to make pixels and to judge: the
fit is built from pixels and joint data alone, and the true J_q comes from
central differences of the true projection (a different computation)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from scipy.spatial.transform import Rotation

import synthetic as syn
from uvs.systems.camera_model import (
    CameraModel,
    ModelSamples,
    fit_camera_model,
    hand_eye_term,
    initial_camera_model,
    point_tool_jacobian,
    solve_tool_pose,
)
from uvs.systems.features import ImageFeatures
from uvs.systems.jacobian_estimator import (
    JacobianEstimator,
    JacobianEstimatorConfig,
    add_model_sample,
    batch_jacobian,
    refit_wanted,
)
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import RobotKinematics, twist_between
from uvs.systems.supervision import SupervisorConfig

Q0 = np.radians([114.0, -87.0, -108.0, -85.0, 88.0, 189.0])
RATE_HZ = 20.0
# Probe like the Supervisor's defaults.
PROBE_LEG_S = SupervisorConfig().probe_leg_s
PROBE_DEG = SupervisorConfig().probe_step_deg
NUM_PLANE, NUM_OFF = 8, 12


@pytest.fixture(scope="module")
def kinematics() -> RobotKinematics:
    return RobotKinematics()


class PlateWorld:
    """Ground truth: camera K (with skew) on mount X_FC, points fixed in the world.

    8 marks on a ~0.4 m plate 1.0-1.3 m in front of the camera at Q0 (tilted
    up to 20 deg) and 12 points 2-5 cm off it, all inside the 640 x 480 image.
    """

    def __init__(self, kinematics: RobotKinematics, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.kin = kinematics
        self.K = syn.random_K(rng, (250.0, 600.0))
        self.X_FC = syn.random_mount(rng)
        # The plate in the camera at Q0: centre on a ray inside the image, normal tilted.
        Kinv = np.linalg.inv(self.K)
        centre = Kinv @ np.array([rng.uniform(260, 380), rng.uniform(200, 280), 1.0]) * rng.uniform(1.0, 1.3)
        normal = syn.rot(np.append(rng.normal(size=2), 0.0) * np.radians(10.0)) @ np.array([0.0, 0.0, -1.0])
        e1 = np.cross(normal, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        pts = []
        while len(pts) < NUM_PLANE + NUM_OFF:
            a, b = rng.uniform(-0.2, 0.2, size=2)
            h = 0.0 if len(pts) < NUM_PLANE else rng.uniform(0.02, 0.05)
            p = centre + a * e1 + b * e2 + h * normal
            uv = (self.K @ p)[:2] / p[2]
            if 40 < uv[0] < 600 and 40 < uv[1] < 440:
                pts.append(p)
        self.p_W = self.pose_WC(Q0).transform(np.array(pts))

    @property
    def num_points(self) -> int:
        return self.p_W.shape[0]

    def pose_WC(self, q: np.ndarray) -> syn.Pose:
        X_WF = self.kin.tool_pose(q)
        return syn.Pose(X_WF.rotation().matrix(), X_WF.translation()) @ self.X_FC

    def pixels(self, q: np.ndarray) -> np.ndarray:
        px, z = syn.project(self.K, self.pose_WC(q), self.p_W)
        assert z.min() > 0.05, "a point went behind the camera"
        return px

    def J(self, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
        """True J_q by central differences of the projection."""
        cols = []
        for i in range(q.shape[0]):
            e = np.zeros(q.shape[0])
            e[i] = h
            cols.append((self.pixels(q + e) - self.pixels(q - e)).reshape(-1) / (2.0 * h))
        return np.column_stack(cols)


@pytest.fixture(scope="module")
def world(kinematics) -> PlateWorld:
    return PlateWorld(kinematics, seed=3)


def probe_path(q0: np.ndarray = Q0) -> list[np.ndarray]:
    """The Supervisor's probe sampled at the control rate: each joint out by
    PROBE_DEG and back (q0 + a sin^2(pi tau)) over PROBE_LEG_S."""
    steps = int(round(PROBE_LEG_S * RATE_HZ))
    qs = [q0.copy()]
    for j in range(6):
        for k in range(1, steps + 1):
            q = q0.copy()
            q[j] += np.radians(PROBE_DEG) * math.sin(math.pi * k / steps) ** 2
            qs.append(q)
    return qs


def rotation_path(kin: RobotKinematics, q0: np.ndarray, axis: np.ndarray, angle_deg: float, steps: int = 20):
    """Joint positions of a pure tool rotation about its own origin (calibration-like), out and back."""
    qs, q = [], q0.copy()
    X0 = kin.tool_pose(q0)
    for a in list(np.linspace(0.0, 1.0, steps + 1)[1:]) + list(np.linspace(1.0, 0.0, steps + 1)[1:]):
        target = kin.rotate_tool(q0, axis, np.radians(angle_deg) * a)
        for _ in range(3):  # a few Newton steps of IK from the previous sample
            dq = kin.joint_velocity_for_tool_twist(q, twist_between(kin.tool_pose(q), target))
            q = q + dq
        qs.append(q.copy())
    assert np.allclose(kin.tool_pose(qs[-1]).GetAsMatrix4(), X0.GetAsMatrix4(), atol=1e-6)
    return qs


def observe(world: PlateWorld, qs: list[np.ndarray], noise_px: float, seed: int = 0) -> ModelSamples:
    """What the servo side gets: tool poses from the arm's kinematics, and pixels."""
    rng = np.random.default_rng(seed)
    uv = np.array([world.pixels(q) for q in qs])
    uv = uv + rng.normal(scale=noise_px, size=uv.shape) if noise_px > 0 else uv
    X = np.array([world.kin.tool_pose(q).GetAsMatrix4() for q in qs])
    return ModelSamples(X, uv, np.ones(uv.shape[:2], dtype=bool))


def probe_jacobian(kin: RobotKinematics, samples: ModelSamples) -> tuple[np.ndarray, np.ndarray]:
    """The probe's batch L (tool space), as the estimator computes it."""
    X = samples.X_WF
    du = np.array([twist_between(_rt(a), _rt(b)) for a, b in zip(X[:-1], X[1:])])
    dy = np.diff(samples.uv.reshape(samples.num_samples, -1), axis=0)
    return batch_jacobian(du, dy, np.ones(dy.shape, dtype=bool), min_step=1e-3)


def _rt(X: np.ndarray):
    from pydrake.math import RigidTransform

    return RigidTransform(X)


def fit_from_probe(world: PlateWorld, noise_px: float, seed: int = 0, extra: list[np.ndarray] = ()):
    kin = world.kin
    probe = observe(world, probe_path(), noise_px, seed)
    L, ok = probe_jacobian(kin, probe)
    initial, reason = initial_camera_model(L, probe.uv[0], ok, probe.X_WF[0], syn.IMAGE_SIZE)
    assert initial is not None, reason
    samples = observe(world, probe_path() + list(extra), noise_px, seed)
    return fit_camera_model(samples, initial), L


def model_J(model: CameraModel, kin: RobotKinematics, q: np.ndarray, uv: np.ndarray) -> np.ndarray:
    L, rows = model.tool_jacobian(kin.tool_pose(q).GetAsMatrix4(), uv)
    assert rows.all()
    return L @ kin.tool_jacobian(q)


def rel(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.linalg.norm(A - B) / np.linalg.norm(B))


def weak_subspace_angle_deg(A: np.ndarray, B: np.ndarray, k: int = 2) -> float:
    """Largest principal angle between the k weakest right singular subspaces
    (the joint motions that change the image least)."""
    Va = np.linalg.svd(A)[2][-k:].T
    Vb = np.linalg.svd(B)[2][-k:].T
    s = np.linalg.svd(Va.T @ Vb, compute_uv=False)
    return float(np.degrees(np.arccos(np.clip(s.min(), -1.0, 1.0))))


Q_AWAY = Q0 + np.radians([10.0, -8.0, 6.0, 12.0, -10.0, 15.0])


# --------------------------------------------------------------------------
# The analytic Jacobian of the model


def test_point_tool_jacobian_is_the_derivative_of_the_projection(world):
    """With the true K and mount, L(p, z) J_F(q) equals central differences
    of the projection (the formula and its frames are right)."""
    K = world.K
    intrinsics = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]])
    X_FC = np.eye(4)
    X_FC[:3, :3], X_FC[:3, 3] = world.X_FC.R, world.X_FC.p
    for q in (Q0, Q_AWAY):
        uv, z = syn.project(K, world.pose_WC(q), world.p_W)
        J = point_tool_jacobian(intrinsics, X_FC, uv, z) @ world.kin.tool_jacobian(q)
        assert rel(J, world.J(q)) < 1e-6


def test_point_tool_jacobian_marks_points_behind_the_camera():
    L = point_tool_jacobian(np.array([300.0, 300.0, 320.0, 240.0, 0.0]), np.eye(4),
                            np.array([[100.0, 100.0], [200.0, 200.0]]), np.array([1.0, -1.0]))
    assert np.all(np.isfinite(L[:2])) and np.all(np.isnan(L[2:]))


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-7, 1e-3, 0.5, 2.0, math.pi - 1e-6])
def test_rotation_vectors_give_scipys_rotation(angle):
    """The fit's own exp map (Rodrigues) against scipy's, on random axes, tiny angles included."""
    from uvs.systems.camera_model import _so3_exp

    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(20):
        axis = rng.normal(size=3)
        phi = angle * axis / np.linalg.norm(axis)
        np.testing.assert_allclose(_so3_exp(phi), Rotation.from_rotvec(phi).as_matrix(), rtol=0, atol=1e-14)


def test_fit_jacobian_is_the_derivative_of_the_reprojection_residuals(world):
    """The fit's analytic blocks equal central differences of its residuals, away
    from the initial guess (a turned mount, a skew, points unseen in some samples)."""
    from uvs.systems.camera_model import _Problem

    samples = observe(world, probe_path(), 0.0)
    valid = samples.valid.copy()
    valid[3, 1] = valid[5, 4] = False
    samples = ModelSamples(samples.X_WF, samples.uv, valid)
    points = np.ones(samples.num_points, dtype=bool)
    problem = _Problem(samples, points, Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix())
    rng = np.random.default_rng(7)
    P = problem.P
    x = np.concatenate([
        [310.0, 295.0, 322.0, 238.0, 1.5], [0.3, -0.2, 0.4], [0.01, -0.02, 0.05],
        rng.uniform(200, 440, P), rng.uniform(150, 330, P), rng.uniform(1.5, 3.0, P),
    ])
    Jg, Jp = problem.jacobian(x)
    h = 1e-6 * np.maximum(np.abs(x), 1e-2)
    numeric = np.zeros(problem.residuals(x).shape + (x.size,))
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h[j]
        numeric[..., j] = (problem.residuals(x + e) - problem.residuals(x - e)) / (2 * h[j])
    np.testing.assert_allclose(Jg, numeric[..., :11], rtol=1e-5, atol=1e-4)
    for g in range(3):
        own = numeric[..., 11 + g * P: 11 + (g + 1) * P]  # (S, P, 2, P): d r_i / d param_j
        np.testing.assert_allclose(Jp[..., g], np.einsum("spap->spa", own), rtol=1e-5, atol=1e-4)
        off_diagonal = own * (1 - np.eye(P))[None, :, None, :]
        assert np.abs(off_diagonal).max() == 0.0
    assert np.all(Jg[3, 1] == 0.0) and np.all(Jp[5, 4] == 0.0)
    # A step that holds the shared parameters needs only the points' blocks: the same ones.
    none, Jp_only = problem.jacobian(x, shared=False)
    assert none is None
    np.testing.assert_array_equal(Jp_only, Jp)
    r = problem.residuals(x)
    w = rng.uniform(0.5, 1.0, r.shape[:2])
    A, g = problem.normal_equations(Jg, Jp, r, w)
    A_points, g_points = problem.normal_equations(None, Jp, r, w)
    # ... and the normal equations' point rows and columns are those of the full ones, from
    # the central differences above (J^T W J, J^T W r over the points' parameters).
    Jn = numeric.reshape(-1, x.size)[:, 11:]
    wn = np.repeat(w.reshape(-1), 2)
    np.testing.assert_allclose(A_points[11:, 11:], (Jn.T * wn) @ Jn, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(g_points[11:], (Jn.T * wn) @ r.reshape(-1), rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(A_points[11:, 11:], A[11:, 11:])
    np.testing.assert_array_equal(g_points[11:], g[11:])
    assert not A_points[:11].any() and not A_points[:, :11].any() and not g_points[:11].any()


# --------------------------------------------------------------------------
# Initialisation and fit, pure


def test_initial_model_from_the_probe_is_in_the_basin(world):
    """No ground truth: the batch Jacobian of the probe and the image size give
    f within ~15 %, R_CF within a few degrees, depths to ~20 %."""
    probe = observe(world, probe_path(), 0.0)
    L, ok = probe_jacobian(world.kin, probe)
    model, reason = initial_camera_model(L, probe.uv[0], ok, probe.X_WF[0], syn.IMAGE_SIZE)
    assert model is not None, reason
    f_true = math.sqrt(world.K[0, 0] * world.K[1, 1])
    assert model.intrinsics[0] == pytest.approx(f_true, rel=0.15)
    R_err = np.degrees(np.linalg.norm(Rotation.from_matrix(model.X_FC[:3, :3].T @ world.X_FC.R).as_rotvec()))
    assert R_err < 6.0, R_err
    z_true = syn.project(world.K, world.pose_WC(Q0), world.p_W)[1]
    z_init = model.project(probe.X_WF[0])[1]
    np.testing.assert_allclose(z_init, z_true, rtol=0.25)


@pytest.mark.parametrize("noise_px", [0.0, 0.05])
def test_model_from_the_probe_gets_the_weak_directions_right(world, noise_px):
    """The fitted model's J_q, at the probe's pose and at one far from it,
    matches the truth to ~1 %, and so do its two weakest singular values and
    their subspace, which the probe's batch Jacobian (2N x 6 free entries)
    gets several degrees wrong."""
    fit, L_batch = fit_from_probe(world, noise_px)
    assert fit.ok, fit.reason
    # Noise-free: a pinhole explains the pixels exactly; noisy: the RMS of
    # 2-D errors of sigma = 0.05 px per axis is 0.07 px.
    assert fit.rms_px < (1e-6 if noise_px == 0 else 0.09), fit.rms_px
    assert fit.num_samples == len(probe_path()) and fit.num_observations == fit.num_samples * world.num_points
    assert 1.0 < fit.condition_number < 1e7
    angles = []
    for q in (Q0, Q_AWAY):
        J_true = world.J(q)
        J_model = model_J(fit.model, world.kin, q, world.pixels(q))
        s_true = np.linalg.svd(J_true, compute_uv=False)
        s_model = np.linalg.svd(J_model, compute_uv=False)
        # Measured (noise-free / 0.05 px): Frobenius 0.0 / 0.2-0.4 %, weakest
        # two singular values 0.0 / 1-3 %, their subspace 0.0 / 0.5 deg.
        assert rel(J_model, J_true) < 0.01, rel(J_model, J_true)
        np.testing.assert_allclose(s_model[-2:], s_true[-2:], rtol=1e-6 if noise_px == 0 else 0.08)
        angles.append(weak_subspace_angle_deg(J_model, J_true))
    assert max(angles) < (1e-3 if noise_px == 0 else 1.0), angles
    # The batch Jacobian of the same probe: weak subspace 3.5 / 5.3 deg off.
    batch_angle = weak_subspace_angle_deg(L_batch @ world.kin.tool_jacobian(Q0), world.J(Q0))
    assert angles[0] < 0.25 * batch_angle, (angles, batch_angle)


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_the_fit_stops_at_its_minimum(world, noise_px):
    """From the probe's initial model (K ~15 % off) the fit stops where a second fit, started
    from its result, finds nothing more to gain: its stopping rule is not fooled by a step that a
    raised damping shortened."""
    from uvs.systems.camera_model import _Problem

    fit, _ = fit_from_probe(world, noise_px, seed=3)
    assert fit.ok, fit.reason
    samples = observe(world, probe_path(), noise_px, 3)
    again = fit_camera_model(samples, fit.model, max_iterations=200)
    assert again.ok, again.reason

    def cost(model):
        problem = _Problem(samples, np.ones(samples.num_points, dtype=bool), model.X_FC[:3, :3])
        return float(np.sum(problem.residuals(problem.pack(model)) ** 2))

    floor = 1e-20 * samples.num_samples * world.num_points  # exact features: round-off
    assert cost(fit.model) - cost(again.model) <= 1e-6 * cost(fit.model) + floor
    np.testing.assert_allclose(fit.model.intrinsics, again.model.intrinsics, atol=1e-3 + 0.05 * noise_px)


def test_calibration_rotations_sharpen_the_model(world, kinematics):
    """Adding two 25 deg pure tool rotations (IBUVS-R's calibration) to the
    noisy probe improves the intrinsics and the far-away Jacobian."""
    rot = rotation_path(kinematics, Q0, np.array([0.0, 0.0, 1.0]), 25.0) + rotation_path(
        kinematics, Q0, np.array([1.0, 0.0, 0.0]), 12.0
    )
    probe_only, _ = fit_from_probe(world, 0.05, seed=1)
    with_rot, _ = fit_from_probe(world, 0.05, seed=1, extra=rot)
    assert probe_only.ok and with_rot.ok

    def k_err(fit):
        K = world.K
        return np.abs(fit.model.intrinsics - [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]).max()

    def j_err(fit):
        return rel(model_J(fit.model, kinematics, Q_AWAY, world.pixels(Q_AWAY)), world.J(Q_AWAY))

    assert k_err(with_rot) < k_err(probe_only)
    assert j_err(with_rot) < 0.01, j_err(with_rot)


@pytest.mark.parametrize("noise_px", [0.0, 0.05])
def test_taught_pose_and_hand_eye_term_from_the_model(world, kinematics, noise_px):
    """The model locates an image it never moved to (a 'taught' image 15-35
    deg away) and gives the IBUVS-R hand-eye term x_i = K R_CF p_FCo / z1_i
    there: exact without noise; with 0.05 px within a few px (measured
    0.5-2.5 px, the pose within 5 mm and 0.25 deg)."""
    rot = rotation_path(kinematics, Q0, np.array([0.0, 0.0, 1.0]), 25.0) + rotation_path(
        kinematics, Q0, np.array([1.0, 0.0, 0.0]), 12.0
    )
    fit, _ = fit_from_probe(world, noise_px, seed=1, extra=rot)
    assert fit.ok
    for q1 in (Q_AWAY, Q0 + np.radians([25.0, -10.0, 15.0, 20.0, -30.0, 40.0])):
        uv1 = world.pixels(q1) + np.random.default_rng(5).normal(scale=noise_px, size=(world.num_points, 2))
        X_WF1, rms, reason = solve_tool_pose(fit.model, uv1)
        assert X_WF1 is not None, reason
        X_true = kinematics.tool_pose(q1).GetAsMatrix4()
        t_err = np.linalg.norm(X_WF1[:3, 3] - X_true[:3, 3])
        r_err = np.degrees(np.linalg.norm(Rotation.from_matrix(X_WF1[:3, :3].T @ X_true[:3, :3]).as_rotvec()))
        X_WC1 = world.pose_WC(q1)
        z1 = (world.p_W - X_WC1.p) @ X_WC1.R[:, 2]
        x_true = np.outer(1.0 / z1, world.K @ world.X_FC.R.T @ world.X_FC.p)
        x_err = np.sqrt(np.mean(np.sum((hand_eye_term(fit.model, X_WF1) - x_true)[:, :2] ** 2, axis=1)))
        if noise_px == 0:
            assert rms < 1e-6 and t_err < 1e-6 and r_err < 1e-5 and x_err < 1e-5
        else:
            assert rms < 0.3 and t_err < 1e-2 and r_err < 0.5 and x_err < 3.5, (rms, t_err, r_err, x_err)


def test_solve_tool_pose_needs_four_points(world):
    fit, _ = fit_from_probe(world, 0.0)
    uv = world.pixels(Q0)
    uv[3:] = np.nan
    X, _, reason = solve_tool_pose(fit.model, uv)
    assert X is None and "3 modelled points" in reason


def test_same_code_other_camera_and_mount(kinematics):
    """A different K, mount and plate, no change: the model follows that truth
    (the fit has no other source of information than pixels and joints)."""
    other = PlateWorld(kinematics, seed=8)
    fit, _ = fit_from_probe(other, 0.05)
    assert fit.ok
    assert rel(model_J(fit.model, kinematics, Q_AWAY, other.pixels(Q_AWAY)), other.J(Q_AWAY)) < 0.02


def test_a_non_rigid_scene_gives_a_poor_fit_that_says_so(world):
    """Pixels no pinhole can explain (points drifting on their own, 3 px):
    the fit is not ok and says why (a large reprojection RMS, or a point it
    had to put behind the camera)."""
    samples = observe(world, probe_path(), 0.0)
    drift = 3.0 * np.sin(np.arange(samples.num_samples)[:, None, None] * np.array([0.3, 0.7])
                         + np.arange(world.num_points)[None, :, None])
    bad = ModelSamples(samples.X_WF, samples.uv + drift, samples.valid)
    L, ok = probe_jacobian(world.kin, bad)
    initial, reason = initial_camera_model(L, bad.uv[0], ok, bad.X_WF[0], syn.IMAGE_SIZE)
    fit = fit_camera_model(bad, initial, max_rms_px=1.0) if initial is not None else None
    if fit is not None:
        assert not fit.ok and fit.rms_px > 1.0
        assert "reprojection RMS" in fit.reason or "behind the camera" in fit.reason, fit.reason
    else:
        assert reason


def test_too_few_points_fail_with_a_reason(world):
    samples = observe(world, probe_path(), 0.0)
    L, ok = probe_jacobian(world.kin, samples)
    ok[6:] = False  # only 3 points fitted by the probe
    model, reason = initial_camera_model(L, samples.uv[0], ok, samples.X_WF[0], syn.IMAGE_SIZE)
    assert model is None and "3 points" in reason


def test_refit_is_wanted_when_the_set_grew_or_the_model_no_longer_explains_it(world):
    """No refit while the model reprojects the new samples within tolerance; one
    when the set has grown by half, or when the camera moved on its mount (the
    model is wrong, however few the new samples)."""
    samples = observe(world, probe_path(), 0.0)
    L, ok = probe_jacobian(world.kin, samples)
    initial, _ = initial_camera_model(L, samples.uv[0], ok, samples.X_WF[0], syn.IMAGE_SIZE)
    fit = fit_camera_model(samples, initial)
    assert fit.ok
    S = samples.num_samples
    kw = dict(growth=0.5, tolerance_px=0.1)
    assert not refit_wanted(fit.model, samples, 5, S - 5, fit.rms_px, **kw)
    assert not refit_wanted(fit.model, samples, 0, S, fit.rms_px, **kw)
    assert refit_wanted(fit.model, samples, S // 3 + 1, S - S // 3 - 1, fit.rms_px, **kw)  # grew by half
    moved = np.array(fit.model.X_FC)
    moved[:3, 3] += [0.01, 0.0, 0.0]  # 1 cm off: pixels move by several px
    wrong = CameraModel(fit.model.intrinsics, moved, fit.model.p_W, fit.model.point_ok)
    assert refit_wanted(wrong, samples, 5, S - 5, fit.rms_px, **kw)


def test_add_model_sample_skips_small_steps_and_thins_keeping_the_probe():
    N = 2
    empty = ModelSamples(np.zeros((0, 4, 4)), np.zeros((0, N, 2)), np.zeros((0, N), bool))
    samples, perm = empty, np.zeros(0, bool)

    def pose(x: float) -> np.ndarray:
        X = np.eye(4)
        X[0, 3] = x
        return X

    uv, valid = np.zeros((N, 2)), np.ones(N, bool)
    samples, perm, added = add_model_sample(samples, perm, pose(0.0), uv, valid, True, min_step=1e-3, max_samples=20)
    assert added
    samples, perm, added = add_model_sample(samples, perm, pose(5e-4), uv, valid, True, min_step=1e-3, max_samples=20)
    assert not added and samples.num_samples == 1
    for i in range(1, 5):
        samples, perm, _ = add_model_sample(samples, perm, pose(0.01 * i), uv, valid, True, min_step=1e-3,
                                            max_samples=20)
    for i in range(5, 40):
        samples, perm, _ = add_model_sample(samples, perm, pose(0.01 * i), uv, valid, False, min_step=1e-3,
                                            max_samples=20)
        assert samples.num_samples <= 20
    x = samples.X_WF[:, 0, 3]
    assert perm.sum() == 5 and np.allclose(x[:5], 0.01 * np.arange(5))  # the probe is kept
    assert x[-1] == pytest.approx(0.39)  # the newest is kept
    assert np.all(np.diff(x) > 0) and x[5] < 0.2  # thinned, still spread over the motion


# --------------------------------------------------------------------------
# The LeafSystem, method "model"


class ScriptedWorld(LeafSystem):
    """Test source: joint_state, features and phase as functions of time."""

    def __init__(self, world: PlateWorld, q_of_t, phase_of_t, noise_px: float = 0.0, drift_px: float = 0.0):
        super().__init__()
        self._world, self._q, self._phase, self._noise, self._drift = world, q_of_t, phase_of_t, noise_px, drift_px
        model = ImageFeatures(points=np.zeros((world.num_points, 2)), point_valid=np.ones(world.num_points, bool))
        self.DeclareAbstractOutputPort("features", lambda: AbstractValue.Make(model), self._calc_features)
        self.DeclareVectorOutputPort("joint_state", BasicVector(12), self._calc_state)
        self.DeclareVectorOutputPort("phase", BasicVector(1), self._calc_phase)

    def _calc_features(self, context, output):
        t = context.get_time()
        p = self._world.pixels(self._q(t))
        if self._noise > 0:  # the same noise whenever time t is evaluated again
            p = p + np.random.default_rng(int(round(t * 1e6))).normal(scale=self._noise, size=p.shape)
        if self._drift > 0:  # a non-rigid scene
            p = p + self._drift * np.sin(t * np.array([3.0, 5.0]) + np.arange(p.shape[0])[:, None])
        output.set_value(ImageFeatures(points=p, point_valid=np.ones(p.shape[0], bool), image_size=syn.IMAGE_SIZE))

    def _calc_state(self, context, output):
        t, h = context.get_time(), 1e-6
        v = (self._q(t + h) - self._q(t - h)) / (2.0 * h)  # the script's own joint velocity
        output.SetFromVector(np.concatenate([self._q(t), v]))

    def _calc_phase(self, context, output):
        output.SetAtIndex(0, float(self._phase(context.get_time())))


PROBE_START = 0.1
PROBE_END = PROBE_START + 6 * PROBE_LEG_S


def scripted_q(t: float) -> np.ndarray:
    """The Supervisor's probe, a short hold, then a 2 s sweep towards Q_AWAY."""
    q = Q0.copy()
    if t < PROBE_START:
        return q
    k = int(math.floor((t - PROBE_START) / PROBE_LEG_S))
    if k < 6:
        tau = (t - PROBE_START - k * PROBE_LEG_S) / PROBE_LEG_S
        q[k] += np.radians(PROBE_DEG) * math.sin(math.pi * tau) ** 2
        return q
    s = min(max((t - PROBE_END - 0.2) / 2.0, 0.0), 1.0)
    return Q0 + (Q_AWAY - Q0) * (3 * s**2 - 2 * s**3)


def scripted_phase(t: float) -> Phase:
    if t < PROBE_START - 1e-9:
        return Phase.TEACH
    if t < PROBE_END + 0.05 - 1e-9:
        return Phase.PROBE
    if t < PROBE_END + 0.2 - 1e-9:
        return Phase.PLAN
    return Phase.TRACK


def build(world: PlateWorld, config: JacobianEstimatorConfig, **source):
    builder = DiagramBuilder()
    src = builder.AddSystem(ScriptedWorld(world, scripted_q, scripted_phase, **source))
    est = builder.AddSystem(JacobianEstimator(world.kin, world.num_points, config, 1.0 / RATE_HZ))
    for name in ("features", "joint_state", "phase"):
        builder.Connect(src.GetOutputPort(name), est.GetInputPort(name))
    return builder.Build(), est


def estimate(simulator: Simulator, est: JacobianEstimator):
    return est.GetOutputPort("jacobian").Eval(est.GetMyContextFromRoot(simulator.get_context()))


@pytest.mark.parametrize("space", ["tool", "joint"])
def test_estimator_model_method_in_a_loop(world, space):
    """The LeafSystem: Broyden until the probe ends, then the fitted model,
    refitted while the arm sweeps; J_q follows the truth along the way (the
    fallback's space does not matter: the model starts from its probe
    Jacobian either way)."""
    diagram, est = build(world, JacobianEstimatorConfig(method="model", space=space), noise_px=0.05)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_END - 0.5)
    during = estimate(simulator, est)
    assert not during.initialized and during.source == "" and "not fitted" in during.model_status
    rms_port = est.GetOutputPort("model_rms_px")
    assert np.isnan(rms_port.Eval(est.GetMyContextFromRoot(simulator.get_context()))[0])  # no fit yet
    intrinsics_port = est.GetOutputPort("model_intrinsics")
    assert np.all(np.isnan(intrinsics_port.Eval(est.GetMyContextFromRoot(simulator.get_context()))))

    simulator.AdvanceTo(PROBE_END + 0.1)
    after = estimate(simulator, est)
    q = scripted_q(simulator.get_context().get_time())
    assert after.initialized and after.source == "model" and after.model_status == ""
    assert after.model_fits == 1 and after.model_samples > 40 and after.model_rms_px < 0.09
    # The planner's noise measure: the fit's RMS, ~1.2 x the 0.05 px of noise per coordinate.
    assert rms_port.Eval(est.GetMyContextFromRoot(simulator.get_context()))[0] == after.model_rms_px
    assert 0.04 < after.model_rms_px
    assert after.method == "model" and after.space == space and after.row_valid.all()
    assert rel(after.J, world.J(q)) < 0.02

    simulator.AdvanceTo(PROBE_END + 2.4)  # the sweep done
    late = estimate(simulator, est)
    q = scripted_q(simulator.get_context().get_time())
    # Refits as the set grows by half (40+ -> 60+ -> 90+ samples), not every period.
    assert late.source == "model" and 2 <= late.model_fits <= 6 and late.model_samples > after.model_samples
    J_true = world.J(q)
    assert rel(late.J, J_true) < 0.01, rel(late.J, J_true)
    np.testing.assert_allclose(late.singular_values[-2:], np.linalg.svd(J_true, compute_uv=False)[-2:], rtol=0.03)
    K = world.K
    np.testing.assert_allclose(late.model_intrinsics[:4], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=0.01)
    # The planner's K (a visibility turn is drawn with it): the same fit's, against the truth.
    out = intrinsics_port.Eval(est.GetMyContextFromRoot(simulator.get_context()))
    np.testing.assert_allclose(out[:4], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=0.01)


def test_j_ahead_predicts_the_image_motion_of_a_command_held_over_the_period(world):
    """Mid-sweep, the joints moving at v: holding q̇ = v over the control period T moves
    the true image by J_ahead v T (J half a period ahead) far better than by J v T (J
    now), whose error is the first-order T^2 J' v / 2; J_ahead is the true J there."""
    diagram, est = build(world, JacobianEstimatorConfig(method="model"))
    simulator = Simulator(diagram)
    t = PROBE_END + 0.2 + 1.0  # the middle of the sweep, its fastest
    simulator.AdvanceTo(t)
    estimate_now = estimate(simulator, est)
    assert estimate_now.source == "model"
    T, h = 1.0 / RATE_HZ, 1e-6
    q = scripted_q(t)
    v = (scripted_q(t + h) - scripted_q(t - h)) / (2.0 * h)
    moved = (world.pixels(q + v * T) - world.pixels(q)).reshape(-1)  # the true image motion, v held
    error_now = np.abs(estimate_now.J @ v * T - moved).max()
    error_ahead = np.abs(estimate_now.J_ahead @ v * T - moved).max()
    assert np.abs(moved).max() > 3.0  # a real motion: px per period
    assert error_ahead < 0.02 * error_now, (error_ahead, error_now)  # measured 6e-5 against 0.054 px
    assert rel(estimate_now.J_ahead, world.J(q + 0.5 * T * v)) < 0.01
    # At rest there is nothing to look ahead to: J_ahead is None (J itself), and stays
    # None through a replace of J (no stale value).
    simulator.AdvanceTo(PROBE_END + 2.6)
    at_rest = estimate(simulator, est)
    assert at_rest.J_ahead is None
    assert dataclasses.replace(at_rest, J=2.0 * at_rest.J).J_ahead is None
    # A hand-made estimate: J_ahead is checked and frozen.
    with pytest.raises(ValueError, match="J_ahead"):
        dataclasses.replace(estimate_now, J_ahead=estimate_now.J[:, :5])
    assert not estimate_now.J_ahead.flags.writeable


def test_the_model_jacobian_of_fixed_points_does_not_move_with_the_detector_noise(world):
    """Under 0.5 px of noise, the arm at rest after its sweep: J of the (rigid) marks is the
    model's at its own projections, the same for every frame whatever its noise draw; at
    the noisy measured pixels it moved J's weak directions from frame to frame."""
    diagram, est = build(world, JacobianEstimatorConfig(method="model"), noise_px=0.5)
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_END + 2.6)  # the sweep done, the arm still at Q_AWAY
    first = estimate(simulator, est)
    simulator.AdvanceTo(PROBE_END + 2.9)  # other frames, other noise; no new sample at rest
    later = estimate(simulator, est)
    assert first.source == later.source == "model" and later.model_fits == first.model_fits
    np.testing.assert_array_equal(later.J, first.J)
    assert rel(later.J, world.J(Q_AWAY)) < 0.05


def test_estimator_falls_back_on_broyden_and_says_so(world):
    """A scene no pinhole explains: the fit is poor, and J is exactly what
    method "broyden" gives, with the reason in the estimate."""
    outs = {}
    for method in ("model", "broyden"):
        diagram, est = build(world, JacobianEstimatorConfig(method=method, model_max_rms_px=0.5), drift_px=2.0)
        simulator = Simulator(diagram)
        simulator.AdvanceTo(PROBE_END + 1.5)
        outs[method] = estimate(simulator, est)
    model, broyden = outs["model"], outs["broyden"]
    assert model.initialized and model.source == "broyden"
    assert model.model_status.startswith("model fallback") and model.model_rms_px > 0.5
    np.testing.assert_array_equal(model.J, broyden.J)
    assert broyden.source == "broyden" and broyden.model_status == "" and broyden.model_fits == 0


def test_estimator_model_contexts_are_independent(world):
    diagram, est = build(world, JacobianEstimatorConfig(method="model", model_refit_period_s=0.0))
    simulator = Simulator(diagram)
    simulator.AdvanceTo(PROBE_END + 0.1)
    fresh = diagram.CreateDefaultContext()
    out = est.GetOutputPort("jacobian").Eval(est.GetMyContextFromRoot(fresh))
    assert not out.initialized and out.model_fits == 0
    assert estimate(simulator, est).model_fits == 1


@pytest.mark.parametrize(
    "field,value",
    [
        ("model_refit_period_s", -1.0),
        ("model_max_rms_px", 0.0),
        ("model_loss_scale_px", math.inf),
        ("model_sample_step", math.nan),
        ("model_max_samples", 5),
        ("model_iterations", 0),
        ("model_refit_iterations", 1.5),
    ],
)
def test_config_rejects_bad_model_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        JacobianEstimatorConfig(method="model", **{field: value})


def test_points_that_slide_on_the_scene_do_not_bend_the_shared_parameters(world, kinematics):
    """The image midpoint of an edge is not the image of a fixed point (the midpoint of the
    projected ends slides along the edge as the perspective changes). Fitted as if it were,
    such points pulled the intrinsics and the mount off by mm with exact features; with
    ``rigid`` only the fixed points set K and X_FC (exact here) and each sliding point is fitted
    on its own, close to its pixels."""
    rng = np.random.default_rng(11)
    ends = world.p_W[:NUM_PLANE, None, :] + rng.normal(scale=0.15, size=(NUM_PLANE, 2, 3))[:, :, :] * [1, 1, 0.3]
    qs = probe_path() + rotation_path(kinematics, Q0, np.array([0.0, 0.0, 1.0]), 25.0) + rotation_path(
        kinematics, Q0, np.array([1.0, 0.0, 0.0]), 12.0)

    def pixels(q):
        X = world.pose_WC(q)
        mid = np.mean(syn.project(world.K, X, ends.reshape(-1, 3))[0].reshape(NUM_PLANE, 2, 2), axis=1)
        return np.vstack([syn.project(world.K, X, world.p_W[:NUM_PLANE])[0], mid])

    uv = np.array([pixels(q) for q in qs])
    samples = ModelSamples(np.array([kinematics.tool_pose(q).GetAsMatrix4() for q in qs]), uv,
                           np.ones(uv.shape[:2], dtype=bool))
    n_probe = len(probe_path())
    L, ok = probe_jacobian(kinematics, ModelSamples(samples.X_WF[:n_probe], uv[:n_probe], samples.valid[:n_probe]))
    initial, reason = initial_camera_model(L, uv[0], ok, samples.X_WF[0], syn.IMAGE_SIZE)
    assert initial is not None, reason
    rigid = np.arange(2 * NUM_PLANE) < NUM_PLANE
    K = world.K
    k_true = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]])

    split = fit_camera_model(samples, initial, rigid=rigid)
    assert split.ok, split.reason
    m = split.model
    # Ground truth: K, the mount (position and rotation) and the marks, exactly (measured
    # with all 16 points setting them: 3.7 px and 12 mm off).
    assert np.abs(m.intrinsics - k_true).max() < 1e-4
    assert np.linalg.norm(m.X_FC[:3, 3] - world.X_FC.p) < 1e-6
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(m.X_FC[:3, :3].T @ world.X_FC.R).as_rotvec())) < 1e-6
    assert np.abs(m.p_W[:NUM_PLANE] - world.p_W[:NUM_PLANE]).max() < 1e-6
    # The sliding points are still modelled (their Jacobian rows), close to their pixels.
    assert split.model.point_ok.all()
    predicted, _ = split.model.project(samples.X_WF[-1])
    assert np.abs(predicted[NUM_PLANE:] - uv[-1, NUM_PLANE:]).max() < 0.5
    with pytest.raises(ValueError, match="rigid"):
        fit_camera_model(samples, initial, rigid=rigid[:5])
    with pytest.raises(ValueError, match="rigid"):
        fit_camera_model(samples, initial, rigid=np.arange(NUM_PLANE))  # indices, not a mask
    # A sliding point whose first guess lies behind the fitted camera is left out, not the fit.
    X_WC0 = world.pose_WC(Q0)  # the first sample's camera
    p_W = np.array(initial.p_W, dtype=float)
    p_W[NUM_PLANE] = X_WC0.p - 0.5 * X_WC0.R[:, 2]  # half a metre behind it
    behind = CameraModel(initial.intrinsics, initial.X_FC, p_W, initial.point_ok)
    fit = fit_camera_model(samples, behind, rigid=rigid)
    assert fit.ok, fit.reason
    assert not fit.model.point_ok[NUM_PLANE] and fit.model.point_ok[NUM_PLANE + 1:].all()
    assert np.linalg.norm(fit.model.X_FC[:3, 3] - world.X_FC.p) < 1e-6


@pytest.mark.parametrize("bad", [3, 21, 4.5])
def test_the_estimator_names_a_bad_number_of_rigid_points(kinematics, bad):
    with pytest.raises(ValueError, match="num_rigid_points"):
        JacobianEstimator(kinematics, 20, JacobianEstimatorConfig(), 0.05, num_rigid_points=bad)
