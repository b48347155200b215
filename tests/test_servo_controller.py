"""ServoController and its pure functions. The servo law is checked on a
synthetic ground truth (random pinhole camera on a random mount of the real
arm, random 3-D points, true J_q by central differences of y(q)); the
LeafSystem per phase with fixed inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydrake.common.value import AbstractValue

from uvs.systems.features import ImageFeatures
from arm_camera import Q0, ArmCamera
from uvs.systems.jacobian_estimator import JacobianEstimate
from uvs.systems.phase import Phase
from uvs.systems.robot_kinematics import RobotKinematics
from uvs.systems.servo_controller import (
    ServoController,
    ServoControllerConfig,
    damped_pseudoinverse,
    feature_error_rms,
    limit_joint_velocity,
    servo_law,
)

N = 8


@pytest.fixture(scope="module")
def cam() -> ArmCamera:
    return ArmCamera(RobotKinematics(), seed=3)


def with_singular_values(rng: np.random.Generator, s: np.ndarray, rows: int = 16) -> np.ndarray:
    U, _ = np.linalg.qr(rng.normal(size=(rows, s.size)))
    V, _ = np.linalg.qr(rng.normal(size=(s.size, s.size)))
    return (U * s) @ V.T


# --------------------------------------------------------------------------
# Config


@pytest.mark.parametrize(
    "field,value",
    [
        ("gain", 0.0),
        ("gain", math.inf),
        ("settle_gain", -1.0),
        ("sigma_threshold", -1.0),
        ("max_damping", math.nan),
        ("max_feature_speed_px_per_s", 0.0),
        ("min_valid_points", 3),
        ("min_valid_points", 4.5),
        ("noise_gain_px", -0.1),
        ("noise_gain_px", math.inf),
        ("track_noise_gain_px", -0.1),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ServoControllerConfig(**{field: value})


def test_settle_gain_defaults_to_gain():
    assert ServoControllerConfig(gain=2.5).effective_settle_gain == 2.5
    assert ServoControllerConfig(gain=2.5, settle_gain=0.7).effective_settle_gain == 0.7
    assert dataclasses.replace(ServoControllerConfig(), gain=3.0).effective_settle_gain == 3.0


# --------------------------------------------------------------------------
# damped_pseudoinverse


def test_damped_pseudoinverse_is_exact_when_well_conditioned():
    rng = np.random.default_rng(0)
    J = with_singular_values(rng, np.array([900.0, 400.0, 200.0, 80.0, 30.0, 10.0]))
    np.testing.assert_allclose(damped_pseudoinverse(J, 5.0, 3.0), np.linalg.pinv(J), rtol=1e-10, atol=1e-14)


def test_damped_pseudoinverse_is_bounded_near_a_singularity():
    rng = np.random.default_rng(1)
    lam = 3.0
    for s_min in (1e-12, 1e-6, 1e-3):
        J = with_singular_values(rng, np.array([900.0, 400.0, 200.0, 80.0, 30.0, s_min]))
        norm = np.linalg.norm(damped_pseudoinverse(J, 5.0, lam), 2)
        assert norm <= 1.0 / (2.0 * lam) * (1.0 + 1e-6), (s_min, norm)
    # The exact pseudoinverse would be 1 / s_min there.
    assert np.linalg.norm(np.linalg.pinv(J), 2) > 900.0


def test_damping_grows_continuously_below_the_threshold():
    """The damping implied along the weakest direction, lambda^2 = s / gain - s^2,
    is zero above the threshold, continuous at it, and grows to max_damping^2
    as s_min -> 0; the gain is never above the exact 1 / s."""
    rng = np.random.default_rng(2)
    base = np.array([900.0, 400.0, 200.0, 80.0, 30.0])
    U, _, Vt = np.linalg.svd(with_singular_values(rng, np.concatenate([base, [5.0]])), full_matrices=False)
    threshold, lam = 5.0, 3.0
    implied = []
    for s_min in (6.0, 5.0 * (1 + 1e-9), 5.0 * (1 - 1e-9), 4.0, 2.0, 0.5, 1e-4):
        J = (U * np.concatenate([base, [s_min]])) @ Vt
        gain = float(U[:, 5] @ damped_pseudoinverse(J, threshold, lam).T @ Vt[5])
        assert gain <= 1.0 / s_min * (1 + 1e-9)
        implied.append(s_min / gain - s_min**2)
    assert abs(implied[0]) < 1e-6 and abs(implied[1]) < 1e-6 and implied[2] < 1e-6
    assert all(b > a for a, b in zip(implied[2:-1], implied[3:])), implied
    assert implied[-1] == pytest.approx(lam**2, rel=1e-6)
    singular = (U * np.concatenate([base, [0.0]])) @ Vt
    np.testing.assert_allclose(damped_pseudoinverse(singular, threshold, lam) @ U[:, 5], 0.0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    J=hnp.arrays(
        float, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=8), elements=st.floats(-1e4, 1e4)
    ),
    threshold=st.floats(1e-3, 1e3),
    damping=st.floats(1e-3, 1e3),
)
def test_damped_pseudoinverse_is_finite_and_bounded(J, threshold, damping):
    inv = damped_pseudoinverse(J, threshold, damping)
    assert inv.shape == J.T.shape and np.all(np.isfinite(inv))
    # Each gain s / (s^2 + lambda^2) is at most max(1/threshold, 1/damping) here.
    assert np.linalg.norm(inv, 2) <= max(1.0 / threshold, 1.0 / damping) * (1.0 + 1e-6)


def test_damped_pseudoinverse_of_degenerate_input_is_zero():
    assert np.all(damped_pseudoinverse(np.zeros((4, 6)), 1.0, 1.0) == 0.0)
    assert np.all(damped_pseudoinverse(np.full((4, 6), np.nan), 1.0, 1.0) == 0.0)
    assert damped_pseudoinverse(np.zeros((0, 6)), 1.0, 1.0).shape == (6, 0)


# --------------------------------------------------------------------------
# limit_joint_velocity


@settings(max_examples=200, deadline=None)
@given(
    qdot=hnp.arrays(float, 6, elements=st.floats(-1e6, 1e6)),
    v_limit=hnp.arrays(float, 6, elements=st.floats(1e-3, 10.0)),
)
def test_limit_joint_velocity_keeps_direction_and_bounds(qdot, v_limit):
    out = limit_joint_velocity(qdot, v_limit)
    assert np.all(np.abs(out) <= v_limit)
    if np.all(np.abs(qdot) <= v_limit):
        np.testing.assert_array_equal(out, qdot)
    else:
        c = np.max(np.abs(qdot) / v_limit)
        np.testing.assert_allclose(out, qdot / c, rtol=1e-12, atol=1e-12 * np.max(v_limit))
        assert np.max(np.abs(out) / v_limit) == pytest.approx(1.0, rel=1e-12)


def test_limit_joint_velocity_stops_on_non_finite():
    assert np.all(limit_joint_velocity(np.array([1.0, np.nan, 0.0]), np.ones(3)) == 0.0)
    assert np.all(limit_joint_velocity(np.array([1.0, np.inf, 0.0]), np.ones(3)) == 0.0)


# --------------------------------------------------------------------------
# servo_law


def test_one_small_step_reduces_the_error_by_gain_dt(cam):
    q_goal = Q0 + np.radians([0.3, -0.2, 0.25, 0.3, -0.2, 0.3])
    y_ref, y = cam.y(q_goal), cam.y(Q0)
    gain, dt = 1.5, 1e-3
    qdot = servo_law(y, y_ref, np.zeros(16), np.ones(16, bool), cam.J(Q0), gain)
    e0 = np.linalg.norm(y - y_ref)
    e1 = np.linalg.norm(cam.y(Q0 + dt * qdot) - y_ref)
    # First order: |e1| = (1 - gain dt) |e0|.
    assert (e0 - e1) / (gain * dt * e0) == pytest.approx(1.0, abs=0.02)


def test_reference_velocity_alone_is_realised(cam):
    J = cam.J(Q0)
    v = np.radians([2.0, -1.0, 3.0, 1.0, -2.0, 4.0])
    ydot_ref = J @ v  # realisable by construction
    y = cam.y(Q0)
    qdot = servo_law(y, y, ydot_ref, np.ones(16, bool), J, 1.0, sigma_threshold=2.0, max_damping=2.0)
    np.testing.assert_allclose(J @ qdot, ydot_ref, rtol=1e-9, atol=1e-9 * np.abs(ydot_ref).max())
    np.testing.assert_allclose(qdot, v, rtol=1e-9)


def test_feedforward_through_its_own_jacobian_and_feedback_through_j(cam):
    """q̇ = J_ff⁺ ẏ* - gain J⁺ (y - y*): each part realised through its own Jacobian; with
    J_ff = J it is the one-Jacobian law."""
    J, J_ff = cam.J(Q0), cam.J(Q0 + np.radians([3.0, -2.0, 2.0, 4.0, -3.0, 5.0]))
    v = np.radians([2.0, -1.0, 3.0, 1.0, -2.0, 4.0])
    y = cam.y(Q0)
    e = np.random.default_rng(5).normal(scale=1.0, size=y.size)
    rows = np.ones(16, bool)
    feedforward_only = servo_law(y, y, J_ff @ v, rows, J, 1.0, J_feedforward=J_ff)
    np.testing.assert_allclose(feedforward_only, v, rtol=1e-9)
    both = servo_law(y + e, y, J_ff @ v, rows, J, 0.7, J_feedforward=J_ff)
    np.testing.assert_allclose(both - v, -0.7 * np.linalg.pinv(J) @ e, rtol=1e-9, atol=1e-12)
    one = servo_law(y + e, y, J @ v, rows, J, 0.7)
    np.testing.assert_allclose(servo_law(y + e, y, J @ v, rows, J, 0.7, J_feedforward=J), one, rtol=1e-12)
    with pytest.raises(ValueError, match="J_feedforward"):
        servo_law(y, y, J @ v, rows, J, 1.0, J_feedforward=J[:, :5])
    # A row of J_ff that is not finite is J's: the feedback keeps every row.
    partly = J_ff.copy()
    partly[2] = np.nan
    patched = J_ff.copy()
    patched[2] = J[2]
    np.testing.assert_allclose(servo_law(y + e, y, J_ff @ v, rows, J, 0.7, J_feedforward=partly),
                               servo_law(y + e, y, J_ff @ v, rows, J, 0.7, J_feedforward=patched), rtol=1e-12)


def test_classical_regulation_converges_with_the_true_jacobian(cam):
    """Euler steps of q̇ = -λ J(q)⁺ (y - y*) from 3 deg per joint off the goal."""
    q_goal = Q0 + np.radians([3.0, -3.0, 3.0, 3.0, -3.0, 3.0])
    y_ref = cam.y(q_goal)
    q = Q0.copy()
    e0 = np.linalg.norm(cam.y(q) - y_ref)
    for _ in range(250):
        q = q + 0.05 * servo_law(cam.y(q), y_ref, np.zeros(16), np.ones(16, bool), cam.J(q), 1.0)
    assert np.linalg.norm(cam.y(q) - y_ref) < 1e-4 * e0
    np.testing.assert_allclose(q, q_goal, atol=1e-5)


def test_invalid_rows_are_ignored(cam):
    J, y = cam.J(Q0), cam.y(Q0)
    y_ref = y + np.random.default_rng(4).normal(scale=5.0, size=16)
    valid = np.ones(16, bool)
    valid[[2, 3, 12, 13]] = False
    y_nan = y.copy()
    y_nan[[2, 3]] = np.nan
    qdot = servo_law(y_nan, y_ref, np.zeros(16), valid, J, 0.8)
    expected = -0.8 * np.linalg.pinv(J[valid]) @ (y - y_ref)[valid]
    np.testing.assert_allclose(qdot, expected, rtol=1e-9)


def test_image_speed_cap_scales_uniformly(cam):
    J, y = cam.J(Q0), cam.y(Q0)
    y_ref = y + np.random.default_rng(5).normal(scale=40.0, size=16)
    free = servo_law(y, y_ref, np.zeros(16), np.ones(16, bool), J, 2.0)
    speed_free = np.linalg.norm((J @ free).reshape(-1, 2), axis=1).max()
    cap = 0.25 * speed_free
    capped = servo_law(y, y_ref, np.zeros(16), np.ones(16, bool), J, 2.0, max_feature_speed_px_per_s=cap)
    assert np.linalg.norm((J @ capped).reshape(-1, 2), axis=1).max() == pytest.approx(cap, rel=1e-9)
    np.testing.assert_allclose(capped, 0.25 * free, rtol=1e-9)


def test_no_usable_rows_gives_zero(cam):
    J = cam.J(Q0)
    assert np.all(servo_law(np.full(16, np.nan), np.zeros(16), np.zeros(16), np.ones(16, bool), J, 1.0) == 0.0)
    assert np.all(servo_law(np.zeros(16), np.ones(16), np.zeros(16), np.zeros(16, bool), J, 1.0) == 0.0)


def test_feature_error_rms():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, np.nan]])
    assert feature_error_rms(pts, [True, True, False], np.zeros(6)) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(feature_error_rms(pts, [False, False, False], np.zeros(6)))


# --------------------------------------------------------------------------
# The LeafSystem

V_LIMIT = np.array([2.0, 2.0, 3.0, 3.0, 3.0, 3.0])


def estimate(J: np.ndarray, initialized: bool = True, row_valid: np.ndarray | None = None,
             J_ahead: np.ndarray | None = None) -> JacobianEstimate:
    rows = np.ones(J.shape[0], bool) if row_valid is None else row_valid
    return JacobianEstimate(
        J=J,
        J_ahead=J_ahead,
        row_valid=rows if initialized else np.zeros(J.shape[0], bool),
        initialized=initialized,
        singular_values=np.zeros(0),
        condition_number=1.0,
        updates=0,
        space="joint",
        method="broyden",
    )


@pytest.fixture
def rig(cam):
    """A controller with every input fixed to a plausible TRACK situation."""
    config = ServoControllerConfig(gain=1.2, settle_gain=0.4, sigma_threshold=2.0, max_damping=2.0, error_filter_s=0.0)
    ctrl = ServoController(6, N, config, V_LIMIT, 0.05)
    context = ctrl.CreateDefaultContext()
    y = cam.y(Q0)
    inputs = dict(
        features=ImageFeatures(points=y.reshape(-1, 2), point_valid=np.ones(N, bool)),
        jacobian=estimate(cam.J(Q0)),
        reference_features=y + np.random.default_rng(6).normal(scale=3.0, size=16),
        reference_velocity=np.random.default_rng(7).normal(scale=5.0, size=16),
        phase=Phase.TRACK,
        override_velocity=np.array([0.1, -0.2, 0.05, 0.0, 0.3, -0.1]),
    )

    def fix(**changes):
        inputs.update(changes)
        for name, value in inputs.items():
            port = ctrl.GetInputPort(name)
            if name in ("features", "jacobian"):
                port.FixValue(context, AbstractValue.Make(value))
            elif name == "phase":
                port.FixValue(context, [float(value)])
            else:
                port.FixValue(context, np.asarray(value, dtype=float))
        return ctrl.GetOutputPort("joint_velocity_command").Eval(context)

    return ctrl, context, inputs, fix


@pytest.mark.parametrize("phase", [Phase.PROBE, Phase.CALIBRATE])
def test_supervisor_phases_pass_the_override_through(rig, phase):
    _, _, inputs, fix = rig
    np.testing.assert_array_equal(fix(phase=phase), inputs["override_velocity"])
    fast = np.array([4.0, 0.0, 0.0, 0.0, 0.0, -1.0])
    np.testing.assert_allclose(fix(phase=phase, override_velocity=fast), fast / 2.0)  # joint 0 at its 2 rad/s
    assert np.all(fix(phase=phase, override_velocity=[0.1, np.nan, 0, 0, 0, 0]) == 0.0)


@pytest.mark.parametrize("phase", [Phase.TEACH, Phase.PLAN, Phase.DONE, Phase.FAILED, math.nan, 42.0])
def test_other_phases_stop_the_arm(rig, phase):
    _, _, _, fix = rig
    assert np.all(fix(phase=phase) == 0.0)


def test_track_runs_the_tracking_law(rig, cam):
    _, _, inputs, fix = rig
    out = fix(phase=Phase.TRACK)
    expected = servo_law(
        cam.y(Q0), inputs["reference_features"], inputs["reference_velocity"], np.ones(16, bool), cam.J(Q0), 1.2,
        sigma_threshold=2.0, max_damping=2.0,
    )
    np.testing.assert_allclose(out, limit_joint_velocity(expected, V_LIMIT), rtol=1e-12)
    assert np.any(out != 0.0)


def test_a_command_held_over_the_period_lands_on_the_reference_through_j_ahead(rig, cam):
    """The plan: the true image motion of a joint velocity v held over T (0.4 rad/s, a
    fast turn). Fed forward at that pace with no error, the command is v again, to
    O(T^2), when the law maps through J at the period's middle (J_ahead, the true one
    here); through J at its start it errs to first order."""
    T = 0.05
    v = np.array([0.3, -0.4, 0.35, 0.4, -0.3, 0.4])
    y0 = cam.y(Q0)
    ydot = (cam.y(Q0 + v * T) - y0) / T
    common = dict(features=ImageFeatures(points=y0.reshape(-1, 2), point_valid=np.ones(N, bool)),
                  reference_features=y0, reference_velocity=ydot, phase=Phase.TRACK)
    _, _, _, fix = rig
    at_start = fix(jacobian=estimate(cam.J(Q0)), **common)
    ahead = fix(jacobian=estimate(cam.J(Q0), J_ahead=cam.J(Q0 + 0.5 * T * v)), **common)
    miss_start = np.abs(cam.y(Q0 + at_start * T) - cam.y(Q0 + v * T)).max()
    miss_ahead = np.abs(cam.y(Q0 + ahead * T) - cam.y(Q0 + v * T)).max()
    assert np.abs(ahead - v).max() < 0.1 * np.abs(at_start - v).max()
    assert miss_ahead < 0.02 * miss_start  # measured 0.0015 against 0.46 px, on a 15 px step
    # The feedback keeps J now: without a feedforward (the classical law) J_ahead plays no part.
    off_target = y0 + np.random.default_rng(3).normal(scale=2.0, size=y0.size)
    regulate = dict(common, reference_features=off_target, reference_velocity=np.zeros_like(y0))
    np.testing.assert_array_equal(fix(jacobian=estimate(cam.J(Q0), J_ahead=cam.J(Q0 + 0.5 * T * v)), **regulate),
                                  fix(jacobian=estimate(cam.J(Q0)), **regulate))


@pytest.mark.parametrize("phase", [Phase.TRACK, Phase.SETTLE, Phase.PROBE])
def test_hold_stops_the_arm_in_any_phase_and_releases_it(rig, phase):
    _, _, _, fix = rig
    moving = fix(phase=phase, hold=[0.0])
    assert np.any(moving != 0.0)
    assert np.all(fix(hold=[1.0]) == 0.0)
    np.testing.assert_array_equal(fix(hold=[0.0]), moving)


def test_settle_regulates_with_the_settle_gain(rig, cam):
    _, _, inputs, fix = rig
    out = fix(phase=Phase.SETTLE)
    expected = -0.4 * np.linalg.pinv(cam.J(Q0)) @ (cam.y(Q0) - inputs["reference_features"])
    np.testing.assert_allclose(out, limit_joint_velocity(expected, V_LIMIT), rtol=1e-9)


def test_servo_stops_when_it_cannot_run_safely(rig, cam):
    _, _, inputs, fix = rig
    J = cam.J(Q0)
    assert np.all(fix(jacobian=estimate(J, initialized=False)) == 0.0)
    fix(jacobian=estimate(J))
    # A NaN reference leaves its point out (a point without a plan); with no reference
    # left at all the arm stops.
    ref = inputs["reference_features"].copy()
    one_out = ref.copy()
    one_out[0] = np.nan
    without_p0 = fix(reference_features=one_out)
    assert np.any(without_p0 != 0.0)
    # ... exactly as if point 0 were not seen.
    fix(reference_features=ref)
    valid = np.ones(N, bool)
    valid[0] = False
    unseen = fix(features=ImageFeatures(points=cam.y(Q0).reshape(-1, 2), point_valid=valid))
    np.testing.assert_allclose(without_p0, unseen, rtol=1e-12, atol=1e-15)
    fix(features=ImageFeatures(points=cam.y(Q0).reshape(-1, 2), point_valid=np.ones(N, bool)))
    assert np.all(fix(reference_features=np.full(16, np.nan)) == 0.0)
    fix(reference_features=cam.y(Q0) + 1.0)
    bad_vel = np.zeros(16)
    bad_vel[5] = np.inf
    assert np.any(fix(reference_velocity=bad_vel) != 0.0)  # point 2 left out, the rest still servo
    fix(reference_velocity=np.zeros(16))
    J_nan = J.copy()
    J_nan[4, 2] = np.nan
    assert np.all(fix(jacobian=estimate(J_nan)) == 0.0)
    fix(jacobian=estimate(J))
    assert np.any(fix() != 0.0)


def test_too_few_valid_points_stop_the_arm(rig, cam):
    _, _, _, fix = rig
    y = cam.y(Q0).reshape(-1, 2).copy()
    valid = np.zeros(N, bool)
    valid[:4] = True
    y[~valid] = np.nan
    assert np.any(fix(features=ImageFeatures(points=y, point_valid=valid)) != 0.0)  # 4: enough
    valid[3] = False
    y[3] = np.nan
    assert np.all(fix(features=ImageFeatures(points=y, point_valid=valid)) == 0.0)  # 3: stop
    # Valid points whose Jacobian rows are not initialised do not count either.
    rows = np.ones(16, bool)
    rows[:10] = False
    all_seen = ImageFeatures(points=cam.y(Q0).reshape(-1, 2), point_valid=np.ones(N, bool))
    assert np.all(fix(features=all_seen, jacobian=estimate(cam.J(Q0), row_valid=rows)) == 0.0)


def test_feature_error_output(rig, cam):
    ctrl, context, inputs, fix = rig
    fix()
    err = ctrl.GetOutputPort("feature_error_rms_px").Eval(context)[0]
    d = (cam.y(Q0) - inputs["reference_features"]).reshape(-1, 2)
    assert err == pytest.approx(math.sqrt(np.mean(np.sum(d**2, axis=1))))
    fix(features=ImageFeatures(points=np.full((N, 2), np.nan), point_valid=np.zeros(N, bool)))
    assert math.isnan(ctrl.GetOutputPort("feature_error_rms_px").Eval(context)[0])


def test_output_ports_and_feedthrough():
    ctrl = ServoController(6, N, ServoControllerConfig(), V_LIMIT, 0.05)
    names = [ctrl.get_input_port(i).get_name() for i in range(ctrl.num_input_ports())]
    assert names == [
        "features", "jacobian", "reference_features", "reference_velocity", "phase", "override_velocity", "joint_state",
        "hold", "still_features",
    ]
    err = ctrl.GetOutputPort("feature_error_rms_px").get_index()
    cmd = ctrl.GetOutputPort("joint_velocity_command").get_index()
    assert not ctrl.HasDirectFeedthrough(ctrl.GetInputPort("phase").get_index(), err)
    assert ctrl.HasDirectFeedthrough(ctrl.GetInputPort("phase").get_index(), cmd)


# --------------------------------------------------------------------------
# The noise the controller measures, and the gain it schedules with it


def test_measured_noise_is_the_detector_noise_whatever_the_arm_does() -> None:
    """Frames with 0.5 px of noise while the arm moves (features change by J dq): the running
    measurement settles at 0.25 px^2; the motion, predicted, does not count. Exact features
    measure zero."""
    from uvs.systems.servo_controller import measured_noise2

    rng = np.random.default_rng(11)
    J = rng.normal(0.0, 500.0, (40, 6))
    q, y0, noise = np.zeros(6), rng.uniform(0, 600, 40), rng.normal(0, 0.5, 40)
    y = y0 + J @ q + noise
    n2 = n2_exact = math.nan
    for _ in range(400):
        dq = rng.normal(0, 0.003, 6)
        q = q + dq
        new_noise = rng.normal(0, 0.5, 40)
        new_y = y0 + J @ q + new_noise
        n2 = measured_noise2(n2, new_y - y, J @ dq, beta=0.05)
        n2_exact = measured_noise2(n2_exact, (new_y - new_noise) - (y - noise), J @ dq, beta=0.05)
        y, noise = new_y, new_noise
    assert n2 == pytest.approx(0.25, rel=0.25)
    assert n2_exact < 1e-20
    # NaN coordinates (a mark not seen) are left out; nothing seen keeps the previous value.
    change = np.r_[np.full(4, np.nan), rng.normal(0, 0.5, 36) - rng.normal(0, 0.5, 36)]
    assert math.isfinite(measured_noise2(math.nan, change, np.zeros(40), 0.05))
    assert measured_noise2(0.3, np.full(40, np.nan), np.zeros(40), 0.05) == 0.3


def test_noise_scheduled_gain_falls_with_the_noise_and_is_the_gain_without_it() -> None:
    from uvs.systems.servo_controller import noise_scheduled_gain

    assert noise_scheduled_gain(1.0, math.nan, 0.3) == 1.0
    assert noise_scheduled_gain(1.0, 0.25, 0.0) == 1.0
    assert noise_scheduled_gain(1.0, 0.0, 0.3) == 1.0
    assert noise_scheduled_gain(1.0, 0.09, 0.3) == pytest.approx(0.5)
    gains = [noise_scheduled_gain(2.0, s * s, 0.3) for s in (0.01, 0.1, 0.3, 0.4)]
    assert gains[0] > 0.99 * 2.0 and all(a > b for a, b in zip(gains, gains[1:]))
    # Never below a third of the gain (SETTLE must still converge).
    assert noise_scheduled_gain(2.0, 1.0, 0.3) == pytest.approx(2.0 / 3.0)
    assert noise_scheduled_gain(2.0, 1.0, 0.2, min_fraction=1.0 / 6.0) == pytest.approx(2.0 / 6.0)
    assert noise_scheduled_gain(2.0, 0.04, 0.2, min_fraction=1.0 / 6.0) == pytest.approx(1.0)


# --------------------------------------------------------------------------
# How the feedback filter starts a servoing phase


#: The feedforward of the filtered rig (px/s): a plan's (which TRACK's noise schedule needs), too small to matter.
FF = np.full(16, 1e-6)


def filtered_rig(cam, still: bool, joint_state: bool, feedforward: np.ndarray = FF):
    """The controller with its default error filter and noise schedule, stepped by a Simulator
    with inputs the test changes between periods: the arm at Q0, the reference on the true image
    there, a small feedforward (zero: classical IBUVS)."""
    from pydrake.systems.analysis import Simulator

    ctrl = ServoController(6, N, ServoControllerConfig(gain=1.0), V_LIMIT, 0.05)
    simulator = Simulator(ctrl)
    context = simulator.get_mutable_context()
    y = cam.y(Q0)
    ctrl.GetInputPort("jacobian").FixValue(context, AbstractValue.Make(estimate(cam.J(Q0))))
    ctrl.GetInputPort("reference_features").FixValue(context, y)
    ctrl.GetInputPort("reference_velocity").FixValue(context, np.asarray(feedforward, dtype=float))
    ctrl.GetInputPort("override_velocity").FixValue(context, np.zeros(6))
    if joint_state:
        ctrl.GetInputPort("joint_state").FixValue(context, np.concatenate([Q0, np.zeros(6)]))
    if still:  # the plan starts on the still frames' average: the true image here
        ctrl.GetInputPort("still_features").FixValue(
            context, AbstractValue.Make(ImageFeatures(points=y.reshape(-1, 2), point_valid=np.ones(N, bool))))

    def show(points: np.ndarray, phase: Phase) -> np.ndarray:
        ctrl.GetInputPort("features").FixValue(
            context, AbstractValue.Make(ImageFeatures(points=points.reshape(-1, 2), point_valid=np.ones(N, bool))))
        ctrl.GetInputPort("phase").FixValue(context, [float(phase)])
        return ctrl.GetOutputPort("joint_velocity_command").Eval(context)

    return ctrl, simulator, context, y, show


@pytest.mark.parametrize("phase, noise_px, classical", [(Phase.TRACK, 0.2, False), (Phase.SETTLE, 0.2, False),
                                                        (Phase.TRACK, 0.5, False), (Phase.SETTLE, 0.5, False),
                                                        (Phase.TRACK, 0.5, True)])
def test_the_noise_is_measured_while_the_arm_rests_before_it_servos(cam, phase: Phase, noise_px: float,
                                                                     classical: bool) -> None:
    """Frames with 0.2 or 0.5 px of noise while the arm rests in PLAN for 12 periods (a
    plan's hold is ~10): the first command already runs at the gain scheduled for that
    noise, not at the full gain that would chase the noise until the servo had measured it.
    TRACK's schedule falls further (0.2 px: 1 / (1 + 0.2^2 / 0.2^2) = 1/2, 0.5 px: its floor,
    1/6) than SETTLE's (0.2 px: 1 / (1 + 0.2^2 / 0.3^2) = 0.69, 0.5 px: its floor, 1/3),
    while a feedforward carries the arm; classical IBUVS (none) keeps SETTLE's."""
    from uvs.systems.servo_controller import (MIN_NOISE_GAIN_FRACTION, MIN_TRACK_NOISE_GAIN_FRACTION,
                                              noise_scheduled_gain)

    ff = np.zeros(16) if classical else FF
    ctrl, simulator, context, y, show = filtered_rig(cam, still=False, joint_state=True, feedforward=ff)
    rng = np.random.default_rng(5)
    for k in range(12):
        show(y + rng.normal(0.0, noise_px, 16), Phase.PLAN)
        simulator.AdvanceTo((k + 1) * 0.05)
    noisy = y + rng.normal(0.0, noise_px, 16)
    out = show(noisy, phase)
    config = ServoControllerConfig()
    if phase is Phase.TRACK and not classical:
        gain = noise_scheduled_gain(1.0, noise_px**2, config.track_noise_gain_px, MIN_TRACK_NOISE_GAIN_FRACTION)
    else:
        gain = noise_scheduled_gain(1.0, noise_px**2, config.noise_gain_px, MIN_NOISE_GAIN_FRACTION)
    assert gain == pytest.approx({(Phase.TRACK, 0.2): 0.5, (Phase.SETTLE, 0.2): 1 / 1.444, (Phase.TRACK, 0.5): 1 / 6,
                                  (Phase.SETTLE, 0.5): 1 / 3}[(phase, noise_px)] if not classical else 1 / 3, rel=1e-3)
    ydot = ff if phase is Phase.TRACK else np.zeros(16)
    expected = servo_law(noisy, y, ydot, np.ones(16, bool), cam.J(Q0), gain, sigma_threshold=2.0,
                         max_damping=2.0)
    np.testing.assert_allclose(out, limit_joint_velocity(expected, V_LIMIT), rtol=0.1)


def test_a_repeated_frame_is_no_noise_measurement_while_the_arm_moves(cam) -> None:
    """Exact features of a moving arm from a camera at half the control rate (every frame
    seen twice): the next new frame moved over two periods, and so did the joints it is
    compared with, so the measured noise stays ~0 and SETTLE runs at the full gain (counting
    one period's motion as noise would cut it to a third)."""
    from uvs.systems.servo_controller import noise_scheduled_gain

    ctrl, simulator, context, _, show = filtered_rig(cam, still=False, joint_state=True)
    dq = np.array([0.002, -0.0016, 0.0024, 0.0, 0.002, -0.002])  # rad per period
    frame_q = Q0
    for k in range(20):
        q = Q0 + k * dq
        if k % 2 == 0:
            frame_q = q
        ctrl.GetInputPort("joint_state").FixValue(context, np.concatenate([q, np.zeros(6)]))
        ctrl.GetInputPort("jacobian").FixValue(context, AbstractValue.Make(estimate(cam.J(q))))
        show(cam.y(frame_q), Phase.SETTLE)
        simulator.AdvanceTo((k + 1) * 0.05)
    q = Q0 + 20 * dq
    ctrl.GetInputPort("joint_state").FixValue(context, np.concatenate([q, np.zeros(6)]))
    ctrl.GetInputPort("jacobian").FixValue(context, AbstractValue.Make(estimate(cam.J(q))))
    ctrl.GetInputPort("reference_features").FixValue(context, cam.y(q) + 1.0)
    ctrl.GetInputPort("features").FixValue(
        context, AbstractValue.Make(ImageFeatures(points=cam.y(q).reshape(-1, 2), point_valid=np.ones(N, bool))))
    held = context.get_abstract_state(0).get_value()
    out = ctrl.GetOutputPort("joint_velocity_command").Eval(context)
    # The filtered error lags the reference jump; the gain is what is checked: the law at
    # gain 1 on the filter's own error.
    expected = servo_law(cam.y(q) + 1.0 + held.error, cam.y(q) + 1.0, np.zeros(16), np.ones(16, bool), cam.J(q),
                         noise_scheduled_gain(1.0, held.noise2, 0.3), sigma_threshold=2.0, max_damping=2.0)
    assert held.noise2 < 1e-3, held.noise2  # so the gain is > 0.99
    np.testing.assert_allclose(out, limit_joint_velocity(expected, V_LIMIT), rtol=1e-9)


def test_track_starts_its_filter_on_the_still_features(cam) -> None:
    """A plan starts on the still frames' average (``still_features``, here 0.3 px off the
    reference on every coordinate, one point not seen). After the arm has rested, the first
    TRACK command acts on the still error, not on the one noisy frame (1 px here), and one
    period later on the filter's blend of the two (alpha = T / (tau + T) of the frame); a
    point the still frames lack starts from its raw error. Without the input, after too short
    a rest, or in SETTLE (which starts while the arm still moves), the first command is the
    law on the raw error."""
    from uvs.systems.servo_controller import MIN_TRACK_NOISE_GAIN_FRACTION, noise_scheduled_gain

    T, tau = 0.05, ServoControllerConfig().error_filter_s
    alpha = T / (tau + T)
    y = cam.y(Q0)
    noisy = y + np.random.default_rng(8).normal(0.0, 1.0, 16)
    still = ImageFeatures(points=(y + 0.3).reshape(-1, 2), point_valid=np.arange(N) != 2)
    seed = np.where(np.repeat(still.point_valid, 2), y + 0.3, noisy)  # the raw frame where still lacks it

    def law(y_fb: np.ndarray, gain: float = 1.0, ydot: np.ndarray = FF) -> np.ndarray:
        return limit_joint_velocity(servo_law(y_fb, y, ydot, np.ones(16, bool), cam.J(Q0), gain,
                                              sigma_threshold=2.0, max_damping=2.0), V_LIMIT)

    def rested(periods: int, with_still: bool):
        ctrl, simulator, context, _, show = filtered_rig(cam, still=False, joint_state=True)
        if with_still:
            ctrl.GetInputPort("still_features").FixValue(context, AbstractValue.Make(still))
        for k in range(periods):  # exact frames at rest: no noise measured, the full gain
            show(y, Phase.PLAN)
            simulator.AdvanceTo((k + 1) * T)
        return simulator, context, show

    assert np.linalg.norm(law(noisy) - law(seed)) > 1e-4
    _, _, show = rested(8, with_still=False)
    np.testing.assert_allclose(show(noisy, Phase.TRACK), law(noisy), rtol=1e-12)
    _, _, show = rested(3, with_still=True)
    np.testing.assert_allclose(show(noisy, Phase.TRACK), law(noisy), rtol=1e-12)
    _, _, show = rested(8, with_still=True)
    np.testing.assert_allclose(show(noisy, Phase.SETTLE), law(noisy, ydot=np.zeros(16)), rtol=1e-12)
    simulator, context, show = rested(8, with_still=True)
    np.testing.assert_allclose(show(noisy, Phase.TRACK), law(seed), rtol=1e-12)
    simulator.AdvanceTo(9 * T)  # one periodic update in TRACK (the one at 9 T starts the next step)
    # That update also measured the noisy frame's jump from the exact ones as noise (0.5 px^2).
    noise2 = context.get_abstract_state(0).get_value().noise2
    assert noise2 == pytest.approx(0.5 * np.mean((noisy - y) ** 2))
    np.testing.assert_allclose(show(noisy, Phase.TRACK),
                               law(seed + alpha * (noisy - seed),
                                   noise_scheduled_gain(1.0, noise2, ServoControllerConfig().track_noise_gain_px,
                                                        MIN_TRACK_NOISE_GAIN_FRACTION)), rtol=1e-9)
