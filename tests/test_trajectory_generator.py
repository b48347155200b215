"""TrajectoryGenerator: plays back the plan of the true shortest motion, re-plans
on request, reports what it cannot plan, keeps its plan in the Context."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial.transform import Rotation
import pytest
from pydrake.systems.analysis import Simulator

import synthetic as syn
from uvs.systems import (
    TrajectoryGenerator,
    TrajectoryGeneratorConfig,
    image_speed_bound,
    peak_image_rate,
    reference_velocity,
    time_scaling,
    time_scaling_peak_rate,
)
from uvs.systems.features import ImageFeatures
from uvs.systems import vision_geometry as vg

CONFIG = TrajectoryGeneratorConfig(max_image_speed_px_per_s=150.0, min_duration_s=1.0)
PERIOD_S = 0.01


@pytest.fixture(scope="module")
def case() -> syn.Case:
    return syn.random_large_rotation_case(np.random.default_rng(31), 120.0)


@pytest.fixture(scope="module")
def truth(case):
    H, H_inf = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    v0, v1 = syn.view(case.scene, case.X_WC0), syn.view(case.scene, case.X_WC1)
    return H, H_inf, v0, v1


def desired_features(v: syn.View) -> ImageFeatures:
    return ImageFeatures(points=v.points, point_valid=np.ones(v.points.shape[0], bool))


def build(frame="camera", config=CONFIG, n=8):
    system = TrajectoryGenerator(n, frame, config, period_s=PERIOD_S)
    simulator = Simulator(system)
    return system, simulator, simulator.get_mutable_context()


def fix(system, context, H, H_inf, desired, request=0.0, x=None, noise_px=0.0) -> None:
    system.GetInputPort("homography").FixValue(context, np.asarray(H))
    system.GetInputPort("infinite_homography").FixValue(context, np.asarray(H_inf))
    system.GetInputPort("desired_features").FixValue(context, desired)
    system.GetInputPort("plan_request").FixValue(context, [request])
    if noise_px is not None:  # None: unconnected
        system.GetInputPort("feature_noise_px").FixValue(context, [noise_px])
    if x is not None:
        system.GetInputPort("hand_eye_term").FixValue(context, np.asarray(x))


def outputs(system, context, t=None):
    if t is not None:
        context.SetTime(t)
    y = system.GetOutputPort("reference_features").Eval(context).reshape(-1, 2)
    ydot = system.GetOutputPort("reference_velocity").Eval(context).reshape(-1, 2)
    return y, ydot, system.GetOutputPort("plan_status").Eval(context)


# --------------------------------------------------------------------------
# Time scaling and config (pure).


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
def test_time_scaling_is_smooth_and_at_rest_at_both_ends(kind: str) -> None:
    assert time_scaling(kind, 0.0) == (0.0, 0.0)
    s1, v1 = time_scaling(kind, 1.0)
    assert s1 == pytest.approx(1.0) and v1 == pytest.approx(0.0)
    assert time_scaling(kind, -1.0) == (0.0, 0.0) and time_scaling(kind, 2.0)[1] == 0.0
    tau = np.linspace(0.01, 0.99, 50)
    s = np.array([time_scaling(kind, t)[0] for t in tau])
    v = np.array([time_scaling(kind, t)[1] for t in tau])
    h = 1e-6
    fd = np.array([(time_scaling(kind, t + h)[0] - time_scaling(kind, t - h)[0]) / (2 * h) for t in tau])
    assert np.allclose(v, fd, atol=1e-6)
    assert np.all(np.diff(s) > 0)
    assert max(v) <= time_scaling_peak_rate(kind) + 1e-12
    assert time_scaling(kind, 0.5)[1] == pytest.approx(time_scaling_peak_rate(kind))


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="max_image_speed"):
        TrajectoryGeneratorConfig(max_image_speed_px_per_s=0.0)
    with pytest.raises(ValueError, match="noisy_image_speed_px_per_s"):
        TrajectoryGeneratorConfig(noisy_image_speed_px_per_s=0.0)
    # A clean bound below the noisy default holds for noisy features too.
    slow = TrajectoryGeneratorConfig(max_image_speed_px_per_s=40.0)
    assert image_speed_bound(slow, 0.5) == image_speed_bound(slow, 0.0) == 40.0
    with pytest.raises(ValueError, match="noisy_above_px"):
        TrajectoryGeneratorConfig(noisy_above_px=-0.1)
    with pytest.raises(ValueError, match="min_duration"):
        TrajectoryGeneratorConfig(min_duration_s=-1.0)
    with pytest.raises(ValueError, match="time_scaling"):
        TrajectoryGeneratorConfig(time_scaling="linear")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="velocity"):
        TrajectoryGeneratorConfig(velocity="chord")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind"):
        reference_velocity(None, lambda t: (0.0, 0.0), 0.0, 0.05, "chord")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="period_s"):
        reference_velocity(None, lambda t: (0.0, 0.0), 0.0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="frame"):
        TrajectoryGenerator(8, "world")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown time scaling"):
        time_scaling("linear", 0.5)  # type: ignore[arg-type]


def test_ports_are_named() -> None:
    system = TrajectoryGenerator(8)
    assert [system.get_input_port(i).get_name() for i in range(system.num_input_ports())] == [
        "homography",
        "infinite_homography",
        "desired_features",
        "hand_eye_term",
        "current_features",
        "plan_request",
        "feature_noise_px",
        "camera_intrinsics",
    ]
    assert [system.get_output_port(i).get_name() for i in range(system.num_output_ports())] == [
        "reference_features",
        "reference_velocity",
        "plan_status",
    ]
    assert system.GetOutputPort("reference_features").size() == 16


def test_outputs_feed_through_only_from_the_desired_features() -> None:
    system = TrajectoryGenerator(8)
    ref = system.GetOutputPort("reference_features").get_index()
    for name in ("homography", "infinite_homography", "hand_eye_term", "plan_request"):
        assert not system.HasDirectFeedthrough(system.GetInputPort(name).get_index(), ref)
    assert system.HasDirectFeedthrough(system.GetInputPort("desired_features").get_index(), ref)


# --------------------------------------------------------------------------
# Playback against ground truth.


def test_holds_the_desired_features_before_the_first_plan(truth) -> None:
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired_features(v1), request=0.0)
    simulator.Initialize()
    simulator.AdvanceTo(0.3)
    y, ydot, status = outputs(system, context)
    assert np.array_equal(y, v1.points) and not ydot.any()
    assert status.plan_id == 0 and not status.active and not status.finished and math.isnan(status.start_time)


@pytest.mark.parametrize("kind,velocity", [("quintic", "period"), ("cubic", "period"), ("quintic", "start"),
                                           ("quintic", "instant")])
def test_camera_plan_plays_the_true_camera_motion(case, truth, kind, velocity) -> None:
    """y*(t) is the image of the true camera motion; the feedforward is its direction at
    the middle of the coming control period (at s(t) with velocity="start") at the pace of
    the period (for a command held over the period), or with velocity="instant" its
    derivative."""
    H, H_inf, v0, v1 = truth
    config = TrajectoryGeneratorConfig(max_image_speed_px_per_s=150.0, min_duration_s=1.0, time_scaling=kind,
                                       velocity=velocity)
    system, simulator, context = build(config=config)
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()  # the request is already up: planned at t = 0
    _, _, status = outputs(system, context)
    assert status.plan_id == 1 and status.start_time == 0.0 and status.ok and status.active
    T = status.duration
    assert T > config.min_duration_s  # the speed bound, not the minimum, set it here

    def true_direction(s: float) -> np.ndarray:  # d(true pixels)/ds, central differences
        h = 1e-5
        lo, hi = max(s - h, 0.0), min(s + h, 1.0)
        P_lo, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, np.array([lo]))
        P_hi, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, np.array([hi]))
        return (P_hi[0] - P_lo[0]) / (hi - lo)

    for t in list(np.linspace(0.0, T, 13)) + [T - PERIOD_S / 2]:  # the last: a period clipped by the end
        y, ydot, status = outputs(system, context, t)
        s, ds_dtau = time_scaling(kind, t / T)
        P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, np.array([s]))
        assert np.abs(y - P_true[0]).max() <= 1e-6
        assert status.s == pytest.approx(s)
        if velocity == "instant":
            ydot_true = true_direction(s) * ds_dtau / T
        else:
            s_next, _ = time_scaling(kind, min((t + PERIOD_S) / T, 1.0))
            s_mid, _ = time_scaling(kind, min((t + PERIOD_S / 2) / T, 1.0))
            ydot_true = true_direction(s if velocity == "start" else s_mid) * (s_next - s) / PERIOD_S
        assert np.abs(ydot - ydot_true).max() <= 1e-4 * max(1.0, np.abs(ydot_true).max())
    y, ydot, status = outputs(system, context, T + 0.5)
    assert np.abs(y - v1.points).max() <= 1e-9 and not ydot.any()
    assert status.finished and not status.active and status.s == 1.0
    y, _, _ = outputs(system, context, 0.0)
    assert np.abs(y - v0.points).max() <= 1e-9


@pytest.mark.parametrize("noise_px, bound", [(0.0, 150.0), (0.15, 150.0), (0.16, 60.0), (math.nan, 60.0),
                                             (None, 60.0)])
def test_duration_respects_the_image_speed_bound(truth, noise_px, bound) -> None:
    """The bound is the clean one for features measured at most noisy_above_px (0.15 px)
    noisy, the noisy one above it or unmeasured (NaN, the port unconnected)."""
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired_features(v1), request=1.0, noise_px=noise_px)
    simulator.Initialize()
    status = outputs(system, context)[2]
    T = status.duration
    assert status.image_speed_px_per_s == bound
    # The planned features' speed: y*(t) differenced every T / 2000.
    t = np.linspace(0, T, 2001)
    y = np.array([outputs(system, context, ti)[0] for ti in t])
    speeds = np.linalg.norm(np.diff(y, axis=0), axis=2).max(axis=1) / np.diff(t)
    assert speeds.max() <= bound * (1 + 1e-6)
    # ... and is the shortest that does: the fastest feature reaches the bound.
    assert speeds.max() >= (1 - 1e-4) * bound
    # A generous bound leaves the minimum duration.
    fast = TrajectoryGeneratorConfig(max_image_speed_px_per_s=1e6, min_duration_s=2.5)
    system, simulator, context = build(config=fast)
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()
    assert outputs(system, context)[2].duration == 2.5


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
@pytest.mark.parametrize("angle", [30.0, 120.0, 170.0])
def test_peak_image_rate_is_that_of_the_true_motion_played_back(kind: str, angle: float) -> None:
    """The fastest true image point over a playback in normalized time (the true camera
    motion at s(tau), differenced on a dense grid), not the product of the two maxima."""
    case = syn.random_large_rotation_case(np.random.default_rng(int(angle)), angle)
    H, H_inf = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    plan = vg.make_trajectory_plan(H, H_inf, syn.view(case.scene, case.X_WC1).points)
    tau = np.linspace(0.0, 1.0, 4001)
    s = np.array([time_scaling(kind, t)[0] for t in tau])
    P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, s)
    rate_true = (np.linalg.norm(np.diff(P_true, axis=0), axis=2) / np.diff(tau)[:, None]).max()
    rate = peak_image_rate(plan, kind)
    assert rate == pytest.approx(rate_true, rel=1e-4)
    assert rate <= time_scaling_peak_rate(kind) * vg.max_image_speed(plan) * (1 + 1e-9)


def test_tool_plan_plays_the_true_tool_motion(case, truth) -> None:
    H, H_inf, v0, v1 = truth
    x_true = syn.true_hand_eye_term(case.scene, case.X_WC1)
    system, simulator, context = build(frame="tool")
    fix(system, context, H, H_inf, desired_features(v1), request=1.0, x=x_true)
    simulator.Initialize()
    T = outputs(system, context)[2].duration
    for t in np.linspace(0.0, T, 9):
        y, _, status = outputs(system, context, t)
        P_true, _ = syn.true_tool_trajectory(case.scene, case.X_WF0, case.X_WF1, np.array([status.s]))
        assert np.abs(y - P_true[0]).max() <= 1e-6
    assert status.frame == "tool"


# --------------------------------------------------------------------------
# Requests, re-planning, failures, contexts.


def test_replans_from_the_current_image_on_request(case, truth) -> None:
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired_features(v1), request=0.0)
    simulator.Initialize()
    simulator.AdvanceTo(0.2)
    system.GetInputPort("plan_request").FixValue(context, [1.0])
    simulator.AdvanceTo(0.25)
    status = outputs(system, context)[2]
    assert status.plan_id == 1 and 0.2 <= status.start_time <= 0.2 + PERIOD_S + 1e-12
    # Midway the robot is somewhere else (here: a new true pose); the estimator
    # would now give H, H_inf of that image. Request again.
    X_mid = syn.geodesic(case.X_WC0, case.X_WC1, 0.4)
    H2, H_inf2 = syn.true_homographies(case.scene, X_mid, case.X_WC1)
    system.GetInputPort("homography").FixValue(context, H2)
    system.GetInputPort("infinite_homography").FixValue(context, H_inf2)
    simulator.AdvanceTo(0.6)
    assert outputs(system, context)[2].plan_id == 1  # no request, no new plan
    system.GetInputPort("plan_request").FixValue(context, [2.0])
    simulator.AdvanceTo(0.65)
    y, ydot, status = outputs(system, context, None)
    assert status.plan_id == 2 and 0.6 <= status.start_time <= 0.61 + 1e-12
    y0, _, _ = outputs(system, context, status.start_time)
    P_mid, _ = syn.project(case.scene.K, X_mid, case.scene.plane_W)
    assert np.abs(y0 - P_mid).max() <= 1e-6
    # The new plan is the shortest motion from the new pose.
    y, _, status = outputs(system, context, status.start_time + 0.5 * status.duration)
    P_true, _ = syn.true_camera_trajectory(case.scene, X_mid, case.X_WC1, np.array([0.5]))
    assert np.abs(y - P_true[0]).max() <= 1e-6


def test_request_edges(truth) -> None:
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired_features(v1), request=0.0)
    simulator.Initialize()
    t = 0.0
    for request, expected_id in ((1.0, 1), (1.0, 1), (0.0, 1), (1.0, 2), (5.0, 3), (4.0, 3), (4.0, 3), (4.5, 4)):
        system.GetInputPort("plan_request").FixValue(context, [request])
        t += 0.05
        simulator.AdvanceTo(t)
        status = outputs(system, context)[2]
        assert status.plan_id == expected_id, (request, status)
        assert status.request == request


def test_unplannable_request_is_reported_and_the_old_plan_kept(truth) -> None:
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, np.full((3, 3), np.nan), H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()
    y, ydot, status = outputs(system, context)
    assert not status.ok and status.failures == 1 and status.plan_id == 0 and "non-finite" in status.reason
    assert np.array_equal(y, v1.points) and not ydot.any()
    # A good request plans; a later bad one keeps playing the good plan.
    system.GetInputPort("homography").FixValue(context, H)
    system.GetInputPort("plan_request").FixValue(context, [2.0])
    simulator.AdvanceTo(0.05)
    status = outputs(system, context)[2]
    assert status.ok and status.plan_id == 1
    system.GetInputPort("infinite_homography").FixValue(context, np.eye(3) * np.nan)
    system.GetInputPort("plan_request").FixValue(context, [3.0])
    simulator.AdvanceTo(0.1)
    status = outputs(system, context)[2]
    assert not status.ok and status.plan_id == 1 and status.failures == 2 and status.active


def test_tool_frame_without_hand_eye_term_is_reported(truth) -> None:
    H, H_inf, v0, v1 = truth
    system, simulator, context = build(frame="tool")
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()
    status = outputs(system, context)[2]
    assert not status.ok and "hand_eye_term" in status.reason


@pytest.mark.parametrize("frame", ["camera", "tool"])
def test_a_mark_the_taught_image_lacks_is_not_planned_and_the_others_play_the_true_motion(case, truth, frame) -> None:
    """A plane mark hidden at the taught pose has no goal: its reference is NaN, and the
    other marks' references are the images of the true shortest motion."""
    H, H_inf, v0, v1 = truth
    valid = np.ones(8, bool)
    valid[3] = False
    # Whatever a detector left at the invalid place (here the true one) is not read.
    desired = ImageFeatures(points=v1.points, point_valid=valid)
    x_true = syn.true_hand_eye_term(case.scene, case.X_WC1)
    x_true[3] = np.nan  # the hand-eye term of a mark the taught image lacks is unknown too
    system, simulator, context = build(frame=frame)
    fix(system, context, H, H_inf, desired, request=0.0, x=x_true if frame == "tool" else None)
    assert np.all(np.isnan(outputs(system, context)[0][3]))  # no plan yet: the taught image, P3 NaN
    system.GetInputPort("plan_request").FixValue(context, [1.0])
    simulator.Initialize()
    status = outputs(system, context)[2]
    assert status.ok, status.reason
    for t in np.linspace(0.0, status.duration, 7):
        y, ydot, status = outputs(system, context, t)
        trajectory = syn.true_tool_trajectory if frame == "tool" else syn.true_camera_trajectory
        X0, X1 = (case.X_WF0, case.X_WF1) if frame == "tool" else (case.X_WC0, case.X_WC1)
        P_true, _ = trajectory(case.scene, X0, X1, np.array([status.s]))
        assert np.all(np.isnan(y[3])) and np.all(np.isnan(ydot[3]))
        assert np.abs(y[valid] - P_true[0][valid]).max() <= 1e-6
    y, _, status = outputs(system, context, status.duration + 1.0)  # finished: the taught image
    assert status.finished and np.all(np.isnan(y[3])) and np.abs(y[valid] - v1.points[valid]).max() <= 1e-9


def test_too_few_valid_desired_features_are_reported(truth) -> None:
    H, H_inf, v0, v1 = truth
    valid = np.zeros(8, bool)
    valid[[0, 2, 5]] = True
    desired = ImageFeatures(points=v1.points, point_valid=valid)
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired, request=1.0)
    simulator.Initialize()
    status = outputs(system, context)[2]
    assert not status.ok and "3 of 8 plane marks valid, the plan needs 4" in status.reason


def test_rotation_near_180_is_reported(case) -> None:
    K = case.scene.K
    H_inf = K @ syn.rot([0.0, 0.0, np.radians(178.0)]) @ np.linalg.inv(K)
    v1 = syn.view(case.scene, case.X_WC1)
    system, simulator, context = build()
    fix(system, context, H_inf, H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()
    status = outputs(system, context)[2]
    assert not status.ok and "180 deg" in status.reason


def test_contexts_are_independent(truth) -> None:
    H, H_inf, v0, v1 = truth
    system = TrajectoryGenerator(8, "camera", CONFIG, period_s=PERIOD_S)
    a, b = system.CreateDefaultContext(), system.CreateDefaultContext()
    for ctx, request in ((a, 1.0), (b, 0.0)):
        fix(system, ctx, H, H_inf, desired_features(v1), request=request)
    Simulator(system, a).Initialize()
    Simulator(system, b).Initialize()
    assert outputs(system, a)[2].plan_id == 1
    y, ydot, status = outputs(system, b)
    assert status.plan_id == 0 and np.array_equal(y, v1.points)
    # A clone carries the plan, and advancing the clone leaves the original.
    c = a.Clone()
    system.GetInputPort("plan_request").FixValue(c, [2.0])
    sim_c = Simulator(system, c)
    sim_c.Initialize()
    assert outputs(system, c)[2].plan_id == 2 and outputs(system, a)[2].plan_id == 1


def test_reference_matches_the_pure_plan(truth) -> None:
    # The system is a thin wrapper: same numbers as the pure plan object.
    H, H_inf, v0, v1 = truth
    system, simulator, context = build()
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    simulator.Initialize()
    plan = vg.make_trajectory_plan(H, H_inf, v1.points)
    T = outputs(system, context)[2].duration
    y, _, status = outputs(system, context, 0.37 * T)
    assert np.allclose(y, plan.evaluate_at(status.s), atol=1e-12)


@pytest.mark.parametrize("given", ["true K", "NaN", "fx <= 0", "unconnected"])
def test_a_visibility_turn_is_drawn_with_the_camera_intrinsics_input(given: str) -> None:
    """Where no retiming keeps the margin, the plan turns the camera off its geodesic; its
    image is drawn with the ``camera_intrinsics`` input (the true K here: the plan is then the
    image of the turned motion), or, unconnected, NaN or not a K, with K guessed from the
    image size."""
    known = given == "true K"
    case = syn.random_large_rotation_case(np.random.default_rng(150), 150.0)
    H, H_inf = syn.true_homographies(case.scene, case.X_WC0, case.X_WC1)
    v1 = syn.view(case.scene, case.X_WC1)
    K = case.scene.K
    config = TrajectoryGeneratorConfig(max_image_speed_px_per_s=150.0, min_duration_s=1.0, keep_in_view_px=99.9)
    system, simulator, context = build(config=config)
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    intrinsics = {"true K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]], "NaN": [np.nan] * 5,
                  "fx <= 0": [0.0, K[1, 1], K[0, 2], K[1, 2], 0.0]}.get(given)
    if intrinsics is not None:
        system.GetInputPort("camera_intrinsics").FixValue(context, intrinsics)
    simulator.Initialize()
    want = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=(640, 480), margin_px=99.9,
                                           intrinsics_guess=K if known else None)
    other = vg.make_visible_trajectory_plan(H, H_inf, v1.points, image_size=(640, 480), margin_px=99.9,
                                            intrinsics_guess=None if known else K)
    T = outputs(system, context)[2].duration
    y, _, status = outputs(system, context, 0.5 * T)
    assert status.kind == "visibility" and status.retreat == 0.0 and status.turn_deg > 0
    assert status.turn_deg == pytest.approx(want.plan.turn_deg)
    np.testing.assert_allclose(y, want.plan.evaluate_at(status.s), atol=1e-9)
    assert np.abs(y - other.plan.evaluate_at(status.s)).max() > 1e-3  # the guess matters to the turn's image
    if known:  # the true motion: the camera on its line, turned by exp(sin(pi s) [w]x) off the geodesic
        u, _, v, _ = (float(a[0]) for a in vg.plan_timing(np.array([status.s]), want.plan.rotation_lag))
        w = Rotation.from_matrix(case.X_WC0.R.T @ case.X_WC1.R).as_rotvec()
        R = case.X_WC0.R @ syn.rot(v * w) @ syn.rot(np.sin(np.pi * status.s) * np.asarray(want.plan.turn))
        X = syn.Pose(R, (1 - u) * case.X_WC0.p + u * case.X_WC1.p)
        np.testing.assert_allclose(y, syn.project(K, X, case.scene.plane_W)[0], atol=1e-6)


# --------------------------------------------------------------------------
# The plan starts where the features are.


@pytest.mark.parametrize("velocity", ["period", "instant"])
def test_a_plan_starts_on_the_current_features_and_ends_on_the_taught_image(case, truth, velocity) -> None:
    """Under detector noise H P1 misses the current image by H's residual. With
    ``current_features`` connected the reference starts on the features the plan was made
    from and fades that offset out by its end: at every t it is the true camera motion's
    image plus (1 - s) times the offset, and the feedforward is the derivative of that
    (its pace over the period with velocity="period")."""
    H, H_inf, v0, v1 = truth
    rng = np.random.default_rng(12)
    noisy = v0.points + rng.normal(0.0, 0.5, v0.points.shape)
    offset = noisy - v0.points  # H P1 is the true current image (exact homographies)
    config = TrajectoryGeneratorConfig(max_image_speed_px_per_s=150.0, min_duration_s=1.0, velocity=velocity)
    system, simulator, context = build(config=config)
    fix(system, context, H, H_inf, desired_features(v1), request=1.0)
    current = ImageFeatures(points=noisy, point_valid=np.ones(8, bool))
    system.GetInputPort("current_features").FixValue(context, current)
    simulator.Initialize()
    y, _, status = outputs(system, context, 0.0)
    assert np.abs(y - noisy).max() <= 1e-9
    T = status.duration
    # The same plan without the offset, for its feedforward.
    plain, plain_sim, plain_context = build(config=dataclasses.replace(config, start_at_current_image=False))
    fix(plain, plain_context, H, H_inf, desired_features(v1), request=1.0)
    plain.GetInputPort("current_features").FixValue(plain_context, current)
    plain_sim.Initialize()
    for t in np.linspace(0.1, 0.9, 5) * T:
        y, ydot, _ = outputs(system, context, t)
        s, ds_dtau = time_scaling("quintic", t / T)
        P_true, _ = syn.true_camera_trajectory(case.scene, case.X_WC0, case.X_WC1, np.array([s]))
        assert np.abs(y - (P_true[0] + (1.0 - s) * offset)).max() <= 1e-6
        # The feedforward is the plan's less r at the same pace: ds/dt, or (s(t + T) - s(t)) / T.
        _, ydot_plain, _ = outputs(plain, plain_context, t)
        pace = ds_dtau / T if velocity == "instant" else (time_scaling("quintic", (t + PERIOD_S) / T)[0] - s) / PERIOD_S
        assert np.abs((ydot - ydot_plain) - (-offset * pace)).max() <= 1e-9
        if velocity == "instant":  # and it is the derivative of the reference itself
            h = 1e-6
            y_next, _, _ = outputs(system, context, t + h)
            y_prev, _, _ = outputs(system, context, t - h)
            assert np.abs(ydot - (y_next - y_prev) / (2 * h)).max() <= 1e-3 * np.abs(ydot).max()
    y, ydot, _ = outputs(system, context, T + 0.1)
    assert np.abs(y - v1.points).max() <= 1e-9 and not ydot.any()
    # A point the current frame does not see keeps H P1, and so does a plan without the setting.
    current = ImageFeatures(points=noisy, point_valid=np.arange(8) != 3)
    for cfg, unseen in ((config, [3]), (dataclasses.replace(config, start_at_current_image=False), list(range(8)))):
        system, simulator, context = build(config=cfg)
        fix(system, context, H, H_inf, desired_features(v1), request=1.0)
        system.GetInputPort("current_features").FixValue(context, current)
        simulator.Initialize()
        y, _, _ = outputs(system, context, 0.0)
        assert np.abs(y[unseen] - v0.points[unseen]).max() <= 1e-6
        seen = [i for i in range(8) if i not in unseen]
        assert not seen or np.abs(y[seen] - noisy[seen]).max() <= 1e-9


def test_the_start_offset_setting_is_validated() -> None:
    with pytest.raises(ValueError, match="start_at_current_image"):
        TrajectoryGeneratorConfig(start_at_current_image=1)  # type: ignore[arg-type]


def test_a_plan_of_off_plane_points_starts_on_the_current_midpoints(case, truth) -> None:
    """With the rig edges' midpoints planned too (plane + parallax from the current and the
    desired midpoints), noisy current features: the reference starts on every current
    feature, marks and midpoints, and ends on the desired ones; an edge the current frame
    does not see has no reference."""
    H, H_inf, v0, v1 = truth
    rng = np.random.default_rng(21)
    M = v0.segments.shape[0]
    seen = np.arange(M) != 1

    def features(v: syn.View, noise_px: float, segment_valid: np.ndarray) -> ImageFeatures:
        return ImageFeatures(points=v.points + rng.normal(0.0, noise_px, v.points.shape), point_valid=np.ones(8, bool),
                             segments=v.segments + rng.normal(0.0, noise_px, v.segments.shape),
                             segment_valid=segment_valid, segment_direction=case.scene.segment_direction)

    desired, current = features(v1, 0.0, np.ones(M, bool)), features(v0, 0.5, seen)
    system = TrajectoryGenerator(8, "camera", CONFIG, num_off_plane=M, period_s=PERIOD_S)
    simulator = Simulator(system)
    context = simulator.get_mutable_context()
    fix(system, context, H, H_inf, desired, request=1.0)
    system.GetInputPort("current_features").FixValue(context, current)
    simulator.Initialize()
    y, _, status = outputs(system, context, 0.0)
    start = np.vstack([current.points, current.segments.mean(axis=1)])
    rows = np.r_[np.ones(8, bool), seen]
    assert np.abs(y[rows] - start[rows]).max() <= 1e-9
    assert np.all(np.isnan(y[~rows]))
    y, _, _ = outputs(system, context, status.duration + 0.1)
    end = np.vstack([desired.points, desired.segments.mean(axis=1)])
    assert np.abs(y[rows] - end[rows]).max() <= 1e-9
