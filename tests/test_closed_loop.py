"""The closed loop: IBUVS, IBUVS-C and IBUVS-R in the full Diagram, measured against ground truth.

Fast tests use the IdealFeatureCamera stand-in (exact projections, no rendering) so the
servo systems themselves are checked in seconds, one case per method; the tests marked
``slow`` run the other cases and the product: the rendered eye-in-hand camera and the
FeatureDetector.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from uvs.diagrams.metrics import servo_segment
from uvs.diagrams.runner import run_servo_task
from uvs.diagrams.scenario import load_scenario, scenario_from_mapping
from uvs.diagrams.servo_diagram import build_servo_loop
from uvs.run import save_run
from uvs.systems.phase import Phase

HERE = Path(__file__).resolve().parent
OTHER = HERE / "scenarios" / "other_camera_and_mount.yaml"

# What the servo block may be wired to in our station: the camera's image and the joint
# state (or, with the ideal stand-in or simulated noise, the station's own feature source).
# Ground truth (X_WF, X_WC, the plant's poses) never.
ALLOWED_SIMULATION_OUTPUTS = {"color_image", "joint_state"}
SERVO_BLOCK_SYSTEMS = {
    "feature_detector", "servo_feature_selector", "jacobian_estimator", "servo_controller", "supervisor",
    "homography_estimator", "feature_averager", "trajectory_generator", "taught_features",
    "taught_refine_reference", "taught_reference", "zero_reference_velocity", "command_hold", "feature_gate",
    "frame_sampler", "still_feature_selector",
}


# The bounds for the rendered camera: the planned frame's path within 2 % of its
# straight line and its rotation within 2 % of the geodesic, final pose within 0.5 mm and
# 0.05 deg. Measured (uvs demo, drake 1.51.1): 1.005-1.010 and 1.000-1.002, 0.19-0.25 mm.
RENDERED_MAX_PATH_RATIO = 1.02
RENDERED_MAX_ROTATION_RATIO = 1.02


def with_servo(scenario, **changes):
    """A scenario with some servo settings changed, e.g. supervisor__time_limit_s=3."""
    servo = scenario.servo
    for key, value in changes.items():
        part, field = key.split("__")
        servo = dataclasses.replace(servo, **{part: dataclasses.replace(getattr(servo, part), **{field: value})})
    return dataclasses.replace(scenario, servo=servo)


def ideal_run(name: str, method: str, **servo_changes):
    """Fast mode: the ideal camera and the kinematic arm around the same servo systems
    (the rendered tests below run the product and check that both agree)."""
    scenario = load_scenario(name)
    # Exact features have no detection floor: settle to 0.01 px (the default 0.05 px suits rendering).
    scenario = with_servo(scenario, supervisor__converged_rms_px=0.01, **servo_changes)
    return scenario, run_servo_task(scenario, method, camera="ideal", arm="kinematic")


@pytest.mark.parametrize(
    "scenario, method",
    [("case2", "ibuvs-r"), (str(OTHER), "ibuvs"),
     pytest.param("case2", "ibuvs", marks=pytest.mark.slow), pytest.param("case2", "ibuvs-c", marks=pytest.mark.slow),
     pytest.param("case2_iiwa7", "ibuvs-r", marks=pytest.mark.slow)],
)
def test_servo_side_is_wired_to_images_and_joint_states_only(method: str, scenario: str) -> None:
    loop = build_servo_loop(load_scenario(scenario), method)
    sim_name = loop.simulation.diagram.get_name()
    servo = loop.servo
    fed = set()
    for (sink, in_index), (source, out_index) in loop.diagram.connection_map().items():
        if sink is not servo:
            continue
        fed.add(sink.get_input_port(in_index).get_name())
        assert source.get_name() == sim_name, source.get_name()
        assert source.get_output_port(out_index).get_name() in ALLOWED_SIMULATION_OUTPUTS
    assert fed == {"color_image", "joint_state"}
    # Inside the block: its own systems and its exported inputs, nothing else.
    names = {s.get_name() for s in servo.GetSystems()}
    assert names <= SERVO_BLOCK_SYSTEMS, names - SERVO_BLOCK_SYSTEMS
    assert {"feature_detector", "jacobian_estimator", "servo_controller", "supervisor", "command_hold"} <= names
    # The taught image is what the camera saw at the desired pose, nothing else.
    assert loop.taught_features.point_valid.all() and loop.taught_features.segment_valid.all()


# The fast suite runs one case per method; the others run with the slow tests.
@pytest.mark.parametrize(
    "name, method, frame",
    [("case1", "ibuvs-c", "camera"), ("case2", "ibuvs-r", "ee"),
     pytest.param("case2", "ibuvs-c", "camera", marks=pytest.mark.slow),
     pytest.param("case1", "ibuvs-r", "ee", marks=pytest.mark.slow)],
)
def test_planned_methods_take_the_shortest_path_with_ideal_features(name: str, method: str, frame: str) -> None:
    _, result = ideal_run(name, method)
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    # The planned frame travels its straight line and geodesic (1.0 is the physical limit).
    assert r[f"{frame}_path_ratio"] <= 1.01
    assert r[f"{frame}_rotation_ratio"] <= 1.01
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    # The straight line is the paper's displacement (0.2872 m, 61.64 deg / 0.4153 m, 103.92 deg).
    if frame == "ee":
        assert r["straight_line_m"] == pytest.approx(r["scenario_straight_line_m"], abs=1e-3)
        assert r["geodesic_deg"] == pytest.approx(r["scenario_geodesic_deg"], abs=0.05)


def _line_excursions(poses, goal) -> tuple[float, float]:
    """(largest distance off the straight line to the goal, farthest past its end), in m."""
    p = np.array([X.translation() for X in poses])
    line = goal.translation() - p[0]
    length = float(np.linalg.norm(line))
    s = (p - p[0]) @ (line / length)
    off = np.linalg.norm((p - p[0]) - np.outer(s, line / length), axis=1)
    return float(off.max()), float(s.max() - length)


@pytest.mark.parametrize(
    "name, method",
    [("long_translation", "ibuvs-c"), ("large_rotation_short_line", "ibuvs-r")],
)
def test_random_starts_stay_on_the_line_to_its_end(name: str, method: str) -> None:
    """Two random starts of the domain study, other cameras and mounts, exact features.

    long_translation (0.29 m): the camera passed the end of its line by 4.6 mm and came
    back when the feedforward was the plan's derivative at the tick (held for a period, it
    lags while the plan accelerates) and the station reached each command over 20 ms;
    measured now 0.64 mm past the end, 0.54 mm off the line. large_rotation_short_line (167
    deg, 10 mm): the tool bowed 3.0 mm off its line while the camera model let the rig
    edges' image midpoints pull its mount estimate; measured now 0.23 mm.
    """
    scenario, result = ideal_run(str(HERE / "scenarios" / f"{name}.yaml"), method)
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    frame = "camera" if method == "ibuvs-c" else "ee"
    assert r[f"{frame}_path_ratio"] <= 1.01 and r[f"{frame}_rotation_ratio"] <= 1.01
    seg = servo_segment(result.log.phase)
    poses = result.log.X_WC if method == "ibuvs-c" else result.log.X_WF
    goal = scenario.X_WC_desired() if method == "ibuvs-c" else scenario.X_WF_desired()
    off, past = _line_excursions([poses[i] for i in seg], goal)
    assert off <= 1.0e-3 and past <= 1.0e-3, (off, past)
    # The ratios stop where REFINE starts: what is left there is reported, and small here.
    refine = np.flatnonzero(np.rint(result.log.phase) == int(Phase.REFINE))
    assert refine.size and seg[-1] == refine[0] - 1
    left = result.log.X_WF[seg[-1]].translation() - scenario.X_WF_desired().translation()
    assert r["settled_translation_error_m"] == pytest.approx(np.linalg.norm(left), abs=1e-12)
    assert r["settled_translation_error_m"] <= 0.1e-3 and r["settled_rotation_error_deg"] <= 0.01


def test_a_fast_turn_is_tracked_through_the_jacobian_half_a_period_ahead() -> None:
    """fast_turn_short_line (domain start 0172, a 51 deg turn in 3 s over 18 mm), IBUVS-R,
    exact features. The marks move on arcs at up to ~30 deg/s of turn: a command held over
    the 50 ms period, with the feedforward and J taken at the period's start, fell 0.50 px
    (RMS; 0.57 px at the worst point) behind the plan and the tool path was 1.021 x its
    line; at the period's middle (the feedforward's direction and JacobianEstimate.J_ahead)
    measured 0.03 px (RMS; 0.05 px) and 1.0004."""
    _, result = ideal_run(str(HERE / "scenarios" / "fast_turn_short_line.yaml"), "ibuvs-r")
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    track = np.rint(result.log.phase) == int(Phase.TRACK)
    lag = float(np.nanmax(result.log.error_rms_px[track]))
    assert lag <= 0.15, lag
    assert r["ee_path_ratio"] <= 1.005 and r["ee_rotation_ratio"] <= 1.005


def test_on_a_plant_stepping_between_ticks_the_camera_model_finds_the_mount() -> None:
    """fast_turn_short_line, IBUVS-R, exact features on the station's dynamic arm: a
    MultibodyPlant stepped every 1 ms, whose step time falls a rounding error before some
    ticks (34 of the first 200), so that it steps first there. The block pairs each frame
    with the joints sampled at the same instant; with the joints read live at the tick
    (one plant step ahead of the frame on those ticks) its camera model put the camera
    2.8 mm from where it is on the tool at plan time and 0.53 mm at the end, and the tool
    path was 1.0142 x its line (settling to 0.01 px, as here; 1.0073 at the default
    0.05 px); now 0.00 mm and 1.0039 (1.0009)."""
    scenario = with_servo(load_scenario(str(HERE / "scenarios" / "fast_turn_short_line.yaml")),
                          supervisor__converged_rms_px=0.01)
    result = run_servo_task(scenario, "ibuvs-r", camera="ideal", arm="dynamic")
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    estimator = result.loop.subsystem("jacobian_estimator")
    model = estimator.GetOutputPort("jacobian").Eval(estimator.GetMyContextFromRoot(result.context)).model
    assert model is not None
    X_FC = scenario.X_FC().GetAsMatrix4()
    assert np.linalg.norm(model.X_FC[:3, 3] - X_FC[:3, 3]) <= 0.05e-3, model.X_FC[:3, 3] - X_FC[:3, 3]
    assert r["ee_path_ratio"] <= 1.006 and r["ee_rotation_ratio"] <= 1.003


def _true_view_margin(scenario, result) -> float:
    """The smallest distance of a plate mark from the image border over the servo's run, on
    the true projections from the camera poses the simulator logged."""
    import ground_truth as gt
    from uvs.models.target_model import load_target_model

    K, size = scenario.camera.intrinsics(), (scenario.camera.width, scenario.camera.height)
    target, X_WT = load_target_model(scenario.target.model), scenario.X_WT()
    seg = servo_segment(result.log.phase)
    uv = np.array([gt.target_features(K, result.log.X_WC[i], X_WT, target, size).points for i in seg])
    return float(np.min(np.minimum(np.minimum(uv[..., 0], size[0] - uv[..., 0]),
                                   np.minimum(uv[..., 1], size[1] - uv[..., 1]))))


def test_where_the_shortest_plan_leaves_the_view_a_turn_keeps_the_line_and_the_view() -> None:
    """turns_out_of_view (domain start 0292, a 128 deg turn near the optical axis): IBUVS-C's
    shortest plan takes plate marks 9 px out of the image. The camera turns 2.2 deg off its
    geodesic at mid-path, in step with its straight line, and every mark stays in view,
    measured on the true projections over the run. Earlier planners backed away along the
    optical axis (a retreat of 0.086 of the depth), then retimed the same line and geodesic
    (the translation held back: a plan ~2.4x as long, 1.060x the line rendered)."""
    scenario, result = ideal_run(str(HERE / "scenarios" / "turns_out_of_view.yaml"), "ibuvs-c")
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    assert r["plan"] == "visibility" and r["plan_retreat"] == 0.0 and r["plan_rotation_lag"] == 0.0
    assert r["plan_turn_deg"] > 0
    assert r["plan_shortest_margin_px"] < 0 < 10 <= r["plan_margin_px"]
    assert r["camera_path_ratio"] <= 1.01 and r["camera_rotation_ratio"] <= 1.01
    margin = _true_view_margin(scenario, result)
    assert margin >= 5.0, margin


@pytest.mark.parametrize("method", ["ibuvs-r", pytest.param("ibuvs-c", marks=pytest.mark.slow)])
def test_where_no_retiming_keeps_the_view_the_camera_looks_back_and_the_frame_keeps_its_line(method: str) -> None:
    """looks_back_at_the_target (domain start 0282, a 136 deg turn): no retiming of the
    shortest plan keeps the plate marks in view. The camera turns off its geodesic on the way
    (its turn drawn with the camera model's K) while the planned frame keeps its straight
    line, and every mark stays in view, measured on the true projections over the run.
    Earlier planners backed away along the optical axis instead: camera path 3.38x its line
    (IBUVS-C), tool path 5.02x (IBUVS-R); measured now 1.000 and 1.000, the rotation 1.004
    and 1.005x the geodesic (turns of 5.2 and 6.2 deg)."""
    scenario, result = ideal_run(str(HERE / "scenarios" / "looks_back_at_the_target.yaml"), method)
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    assert r["plan"] == "visibility" and r["plan_retreat"] == 0.0 and r["plan_turn_deg"] > 0
    frame = "camera" if method == "ibuvs-c" else "ee"
    assert r[f"{frame}_path_ratio"] <= 1.01 and r[f"{frame}_rotation_ratio"] <= 1.02
    margin = _true_view_margin(scenario, result)
    assert margin >= 5.0, margin


@pytest.mark.slow  # the default source ("auto" -> model) runs in the fast planned-method test
@pytest.mark.parametrize("source", ["model", "homography"])
def test_ibuvs_r_hand_eye_term_from_either_source_gives_the_shortest_tool_path(source: str) -> None:
    """The paper's calibration homographies (eq. 17-18) and the camera model agree on exact features."""
    _, result = ideal_run("case2", "ibuvs-r", supervisor__hand_eye_source=source)
    r = result.report
    assert r["converged"], r["failure"] or r.get("note")
    assert r["hand_eye_source"] == source and r["hand_eye_rank"] == 3
    assert r["ee_path_ratio"] <= 1.02 and r["ee_rotation_ratio"] <= 1.02


@pytest.mark.parametrize("frames", [1, 100])
def test_the_station_teaches_by_averaging_teach_frames_frames(frames: int) -> None:
    """Under 0.5 px of detector noise the taught reference is as good as the frames the
    station averaged at the taught pose: its error against the true projections is
    0.5 px / sqrt(teach_frames) per coordinate (within the spread of a 40-coordinate RMS)."""
    import ground_truth as gt
    from uvs.models.target_model import load_target_model

    scenario = dataclasses.replace(load_scenario("case1"), feature_noise_px=0.5, teach_frames=frames)
    loop = build_servo_loop(scenario, "ibuvs", camera="ideal", arm="kinematic")
    taught = loop.taught_features
    true = gt.target_features(scenario.camera.intrinsics(), scenario.X_WC_desired(), scenario.X_WT(),
                              load_target_model(scenario.target.model), (scenario.camera.width, scenario.camera.height))
    d = np.concatenate([(taught.points - true.points).ravel(), (taught.segments - true.segments).ravel()])
    rms = float(np.sqrt(np.mean(d[np.isfinite(d)] ** 2)))
    assert rms == pytest.approx(0.5 / np.sqrt(frames), rel=0.35), rms


@pytest.mark.slow
@pytest.mark.parametrize("noise_px", [0.5, 1.0])
def test_noisy_features_still_bring_the_arm_near_the_taught_pose(noise_px: float) -> None:
    """Gaussian noise on every feature (ideal camera): the task finishes (no false failure),
    REFINE averages its cycles once their error is noise, and the arm ends near the taught
    pose. Measured on Case II (IBUVS-C, this seed): 0.22 mm / 0.009 deg at 0.5 px, 0.39 mm /
    0.018 deg at 1.0 px (the issue's bounds: 0.5 mm and 1 mm; Case I/II, both methods, 4 seeds:
    16 / 16 and 15 / 16 within them, an earlier version); path 1.023 and 1.058 x the
    straight line (1.04 and 1.16 before a noisy probe was repeated at its largest amplitude). The error scales with the noise over the square root of the frames
    averaged (the taught ones and REFINE's); it spreads by ~2x over noise draws."""
    scenario = dataclasses.replace(load_scenario("case2"), feature_noise_px=noise_px)
    r = run_servo_task(scenario, "ibuvs-c", camera="ideal", arm="kinematic").report
    assert r["failure"] is None and r["phase"] == "done"
    assert any("averaging cycle" in e for e in r["events"]), r["events"][-5:]
    assert r["final_translation_error_m"] <= 1.6e-3 * noise_px and r["final_rotation_error_deg"] <= 0.1 * noise_px
    assert r["camera_path_ratio"] <= (1.15 if noise_px <= 0.5 else 1.6) and r["camera_rotation_ratio"] <= 1.05


@pytest.mark.slow
@pytest.mark.parametrize("name, method", [("probe_model_not_fitted", "ibuvs-c"), ("probe_model_not_fitted", "ibuvs-r"),
                                          ("probe_keeps_marks_in_view", "ibuvs-c")])
def test_noisy_random_starts_where_the_probe_went_wrong_now_reach_the_taught_pose(name: str, method: str) -> None:
    """Two starts of the noise study, with their noise draws (see the scenario files): the first
    probe's camera model not fitted (before: IBUVS-C timed out in TRACK after 120 s, IBUVS-R
    failed a calibration rotation), and a repeated probe that turned a mark out of view
    (before: "feature lost: P3"). Measured now: 0.33 / 0.33 mm (IBUVS-C / -R at 0.5 px), 0.70 mm
    (1.0 px); the planned frame's path 1.16 / 1.07 and 1.09."""
    scenario = load_scenario(str(HERE / "scenarios" / f"{name}.yaml"))
    r = run_servo_task(scenario, method, camera="ideal", arm="kinematic").report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert any("probe repeated" in e for e in r["events"])
    bound = 1.6e-3 * scenario.feature_noise_px  # as for Case II under noise (above)
    assert r["final_translation_error_m"] <= bound and r["final_rotation_error_deg"] <= 0.1 * scenario.feature_noise_px


@pytest.mark.parametrize("method", ["ibuvs-c", pytest.param("ibuvs-r", marks=pytest.mark.slow)])
def test_both_planned_methods_take_h_inf_from_the_camera_model(method: str) -> None:
    """The HomographyEstimator reads the JacobianEstimator's camera model in either planned
    method, and on clean features at the end of the run (at the taught pose, REFINE's
    dither aside) it gives H_inf from the model's poses: a rotation under 0.1 deg."""
    _, result = ideal_run("case1", method)
    assert result.report["converged"], result.report["failure"]
    estimator = result.loop.subsystem("homography_estimator")
    est = estimator.estimate(estimator.GetMyContextFromRoot(result.context))
    assert est.quality.ok and est.quality.infinite_homography_source == "camera model", est.quality
    assert est.quality.rotation_angle_deg < 0.1, est.quality


@pytest.mark.slow
def test_ibuvs_c_under_noise_plans_with_the_camera_models_h_inf() -> None:
    """noisy_h_inf_from_the_model (a noise-study start at 0.5 px, a 168 deg turn on a 10 mm
    line): with H_inf from the rig's vanishing points IBUVS-C's camera travelled 4.53x its
    line; from the camera model 1.17x, and it ends at the taught image. Its final error is one
    draw of what REFINE's noise leaves: with this scenario's seed 0.45 mm before the goal
    probe, 0.59 mm with it (REFINE 14 s later, on other frames); over seeds 1-8, 0.06-0.49 mm
    (mean 0.22) with the probe and 0.15-0.54 mm (mean 0.26) without. Bound: the largest final
    error of the 300-start domain at 0.5 px that was not a blind J (0.71 mm)."""
    scenario = load_scenario(str(HERE / "scenarios" / "noisy_h_inf_from_the_model.yaml"))
    r = run_servo_task(scenario, "ibuvs-c", camera="ideal", arm="kinematic").report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert r["camera_path_ratio"] <= 1.4 and r["camera_rotation_ratio"] <= 1.05
    assert r["final_translation_error_m"] <= 0.75e-3 and r["final_rotation_error_deg"] <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ibuvs-c", "ibuvs-r"])
def test_refine_leaves_out_a_row_that_j_does_not_explain(method: str) -> None:
    """A noise-study start whose camera model placed a rig edge's midpoint badly (see the
    scenario file): REFINE leaves that row out and ends within the issue's 0.5 px bounds.
    Before: 1.15 mm (IBUVS-C) and 8.2 mm / 0.37 deg (IBUVS-R), the cycles' noise measured as
    24 px per frame. Measured now (the goal probe leaves the row out): 0.41 mm / 0.016 deg and
    0.33 mm / 0.013 deg (0.23 / 0.27 mm when REFINE's cycles left it out, 14 s earlier on other frames)."""
    scenario = load_scenario(str(HERE / "scenarios" / "refine_row_j_does_not_explain.yaml"))
    r = run_servo_task(scenario, method, camera="ideal", arm="kinematic").report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    # Left out by REFINE's cycles, or (under noise, first) by the goal probe, which sees the row's
    # prediction tens of pixels off where the dither saw 1-3 px.
    assert any("J does not explain left out" in e or ("goal probe" in e and "contradicted" in e) for e in r["events"])
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05


def test_classical_ibuvs_is_the_baseline_it_is_reported_to_be() -> None:
    # Case I: it converges, along a much longer path than the planned methods.
    _, result = ideal_run("case1", "ibuvs")
    r = result.report
    assert r["converged"], r["failure"]
    assert r["camera_path_ratio"] > 1.3 and r["ee_path_ratio"] > 1.3
    # Case II (104 deg): the paper reports it failing; the run must stop safely and say why.
    # (On a knife-edge: with the station's acceleration limit at 12.5 rad/s^2 or more it
    # converges along a 3x path; the README gives the measurement.)
    scenario, result = ideal_run("case2", "ibuvs")
    r = result.report
    assert not r["converged"]
    assert r["failure"]
    assert np.all(result.final_command() == 0.0)  # stopped: zero command from then on
    # It drove the arm as fast as the station lets a joint go (97 % of its limit), no faster.
    assert r["max_command_speed_ratio"] == pytest.approx(1.0)
    assert r["max_joint_speed_ratio"] == pytest.approx(scenario.simulation.speed_limit_fraction, abs=1e-9)


@pytest.mark.parametrize("method", [pytest.param("ibuvs-c", marks=pytest.mark.slow), "ibuvs-r"])
def test_another_camera_and_mount_work_with_no_code_change(method: str) -> None:
    scenario, result = ideal_run(str(OTHER), method)
    r = result.report
    assert scenario.camera.focal_px == (300.0, 292.0) and r["scenario"] == "other_camera_and_mount"
    assert r["converged"], r["failure"] or r.get("note")
    frame = "camera" if method == "ibuvs-c" else "ee"
    assert r[f"{frame}_path_ratio"] <= 1.02 and r[f"{frame}_rotation_ratio"] <= 1.02


def test_a_failed_run_still_writes_its_report_figures_and_log(tmp_path: Path) -> None:
    scenario, result = ideal_run("case1", "ibuvs-r", supervisor__time_limit_s=6.0)
    r = result.report
    assert not r["converged"] and r["failure"].startswith("timeout")
    save_run(result, scenario, tmp_path, None)
    report = json.loads((tmp_path / "report.json").read_text())
    required = {
        "method", "scenario", "converged", "failure", "final_translation_error_m", "final_rotation_error_deg",
        "ee_path_length_m", "ee_rotation_traveled_deg", "camera_path_length_m", "camera_rotation_traveled_deg",
        "straight_line_m", "geodesic_deg", "camera_straight_line_m", "sim_time_s", "wall_time_s",
        "phase_durations_s",
    }
    assert required <= set(report)
    assert report["failure"] == r["failure"]
    assert set(report["phase_durations_s"]) >= {"teach", "probe", "calibrate"}
    for png in ("image_trajectories.png", "paths_3d.png", "errors.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    log = np.load(tmp_path / "log.npz")
    assert log["t"][-1] == pytest.approx(r["sim_time_s"], abs=0.06)


# ---------------------------------------------------------------- the product: rendered camera


def rendered_run(name: str, method: str):
    scenario = load_scenario(name)
    return scenario, run_servo_task(scenario, method, camera="rendered")


# Rendered runs cost 1-7 min each on a 2-core machine (the renderer uses both cores), so
# the suite renders one run per question: Case I with IBUVS-R here, classical IBUVS
# failing Case II here, detector noise (Case II IBUVS-C at 0.5 px), the 7-DOF arm on
# Case II (IBUVS-R) and another camera and mount under faults (IBUVS-C) below, a user's
# own Diagram in test_servo_block / test_readme.
# The six Case I/II x method runs were measured rendered against fast mode before (all
# four ratios within 0.007); `uvs demo` runs them.
@pytest.mark.slow
@pytest.mark.parametrize("name, method", [("case1", "ibuvs-r"), ("case2", "ibuvs")])
def test_rendered_runs_do_what_fast_mode_says(name: str, method: str) -> None:
    """The product (rendered camera, detector, MultibodyPlant arm) and the fast mode of
    studies (ideal camera, kinematic arm) on the same task: the same outcome, and path
    ratios within 0.01 of each other (measured: within 0.007). The planned method reaches
    the taught pose (0.5 mm, 0.05 deg) along the straight line (2 %); classical IBUVS
    fails Case II, stopping safely and saying why."""
    scenario, rendered = rendered_run(name, method)
    fast = run_servo_task(scenario, method, camera="ideal", arm="kinematic").report
    r = rendered.report
    assert r["converged"] == fast["converged"], (r["failure"], fast["failure"])
    if r["converged"]:
        for key in ("ee_path_ratio", "camera_path_ratio", "ee_rotation_ratio", "camera_rotation_ratio"):
            assert r[key] == pytest.approx(fast[key], abs=0.01), key
    if method == "ibuvs":
        if name == "case2":
            assert not r["converged"] and r["failure"]
            assert np.all(rendered.final_command() == 0.0)
        return
    frame = "camera" if method == "ibuvs-c" else "ee"
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    assert r[f"{frame}_path_ratio"] <= RENDERED_MAX_PATH_RATIO
    assert r[f"{frame}_rotation_ratio"] <= RENDERED_MAX_ROTATION_RATIO
    assert r["refine_cycles"] >= 1
    # Rendered without added noise the camera model reprojects its samples within 0.15 px
    # (measured: 0.08 px, the detector's own quantization): the plan keeps the clean pace.
    assert r["plan_feature_noise_px"] <= 0.15 and r["plan_image_speed_px_per_s"] == 90.0
    if method == "ibuvs-r":
        assert r["hand_eye_source"] == "model"  # the default "auto", with a model that fits


@pytest.mark.slow
def test_a_mark_partly_hidden_at_the_taught_pose_is_left_out_of_the_goal() -> None:
    """large_rotation_short_line (167 deg, 10 mm), rendered, IBUVS-C: at the taught pose a
    dark body of the station hides part of mark P3, whose centre the detector then took
    1.23 px off its projection; the plan ran toward the pose that image implies (19 mm off
    for the tool) and SETTLE walked back: camera path 1.25x its line. The detector now
    leaves P3 out of that image (its area is 0.77 of what the other marks predict at its
    place), the task goes on with 7 marks: measured 1.049, 0.32 mm from the goal."""
    scenario = load_scenario(str(HERE / "scenarios" / "large_rotation_short_line.yaml"))
    result = run_servo_task(scenario, "ibuvs-c", camera="rendered")
    r = result.report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert "P3 not seen in the taught image: the task goes on with 7 marks" in r["events"][0]
    assert not result.loop.taught_features.point_valid[3]
    assert r["final_translation_error_m"] <= 0.5e-3 and r["final_rotation_error_deg"] <= 0.05
    assert r["camera_path_ratio"] <= 1.1 and r["camera_rotation_ratio"] <= 1.01


# One rendered noisy run costs ~2.5-3 min here: Case II with both planned methods and Case I
# with IBUVS-R at 0.5 px, and Case II with IBUVS-R at 1.0 px (its bound is checked in fast
# mode above too).
@pytest.mark.slow
# The issue asks 1.05 x the straight line at 0.5 px. IBUVS-C gave 1.034, then 1.051 (a new noise
# draw once the block took its frames 1 us before each tick), and 1.025 since a noisy probe is
# repeated at its largest amplitude. IBUVS-R, measured on the version that added it: 0.225 mm /
# 0.0096 deg, tool path 1.0215 (Case I, the same seed: 0.209 mm, but 1.052, outside 1.05).
# Since a plan and TRACK's feedback filter start on the still frames (seed 0): Case I IBUVS-R
# 1.052 -> 1.031 (0.18 mm), Case I IBUVS-C 1.018 -> 1.010, Case II IBUVS-R 1.022 -> 1.016.
# At 1.0 px (seed 0, with TRACK's own noise schedule): Case I IBUVS-C / -R 0.37 / 0.34 mm,
# path 1.025 / 1.090; Case II 0.61 / 0.37 mm, path 1.060 / 1.020; all <= 0.026 deg. The
# issue bounds no path at 1.0 px: 1.15 here says "still short".
@pytest.mark.parametrize("name, method, noise_px, max_path_ratio",
                         [("case2", "ibuvs-c", 0.5, 1.05), ("case2", "ibuvs-r", 0.5, 1.05),
                          ("case1", "ibuvs-r", 0.5, 1.05), ("case2", "ibuvs-r", 1.0, 1.15)])
def test_rendered_runs_under_detector_noise_reach_the_taught_pose_within_the_bounds(
    name: str, method: str, noise_px: float, max_path_ratio: float
) -> None:
    """The product (rendered at supersampling 2, the detector's features plus Gaussian noise
    per coordinate) under noise: the task finishes, REFINE averages its cycles once their
    error is noise, and the arm ends within the issue's bounds (0.5 mm and 0.05 deg at
    0.5 px, 1 mm and 0.1 deg at 1.0 px) along a short path (the issue asks 1.05 x the
    straight line at 0.5 px). Measured rendered, noise seed 0 unless said: at 0.5 px Case I
    IBUVS-C 0.19 / 0.30 / 0.41 mm (seeds 0-2), path 1.016-1.042; Case I IBUVS-R 0.21 /
    0.505 mm (seeds 0, 1), path 1.006-1.047; Case II IBUVS-C 0.23 mm / 0.009 deg, path
    1.034; Case II IBUVS-R 0.14 mm, path 1.047: 6 of 7 within 0.5 mm (earlier versions). Since
    a noisy probe is repeated at 6 deg: Case II IBUVS-C 0.25 mm / 0.012 deg, path 1.025;
    Case I IBUVS-R 0.35 mm / 0.017 deg, path 1.036. At 1.0 px (earlier): Case I IBUVS-R
    0.23 mm / 0.007 deg, path 1.111; Case II IBUVS-R 0.37 mm, path 1.146. About 70
    simulated s (REFINE averages ~55 cycles), 4-7 min of wall each."""
    scenario = dataclasses.replace(load_scenario(name), feature_noise_px=noise_px)
    r = run_servo_task(scenario, method, camera="rendered").report
    frame = "camera" if method == "ibuvs-c" else "ee"
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert any("averaging cycle" in e for e in r["events"]), r["events"][-5:]
    assert any("probe repeated" in e for e in r["events"])  # the probe's model saw the noise
    assert r["plan_feature_noise_px"] > 0.15 and r["plan_image_speed_px_per_s"] == 60.0  # and the plan
    assert r["final_translation_error_m"] <= 1.0e-3 * noise_px and r["final_rotation_error_deg"] <= 0.1 * noise_px
    assert r[f"{frame}_path_ratio"] <= max_path_ratio
    assert r[f"{frame}_rotation_ratio"] <= 1.02 + 0.02 * (noise_px > 0.5)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, method, frame, max_error_m",
    # The 7-DOF arm (measured, uvs demo at supersampling 2: camera 1.005-1.010, tool 1.012,
    # 0.09-0.13 mm; here at supersampling 1, whose coarser detections leave 0.87 mm, as a
    # user's unsupersampled camera does (README); its IBUVS-C runs in fast mode, and
    # rendered in the README's example with Drake's renderer).
    [("case2_iiwa7", "ibuvs-r", "ee", 1.0e-3)],
    ids=["case2_iiwa7-ibuvs-r"],
)
def test_rendered_camera_reaches_the_taught_pose_along_a_short_path(name, method, frame, max_error_m) -> None:
    """Rendered at supersampling 1 (a quarter of the pixels: the arm, not the renderer, is
    the question here); Case I IBUVS-R above runs at the product's supersampling 2."""
    data = load_scenario(name).to_mapping()
    data["camera"]["supersampling"] = 1
    result = run_servo_task(scenario_from_mapping(data, name=name), method, camera="rendered")
    r = result.report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert r["final_translation_error_m"] <= max_error_m and r["final_rotation_error_deg"] <= 0.05
    assert r[f"{frame}_path_ratio"] <= RENDERED_MAX_PATH_RATIO
    assert r[f"{frame}_rotation_ratio"] <= RENDERED_MAX_ROTATION_RATIO
    assert r["refine_cycles"] >= 1
    if method == "ibuvs-r":
        assert r["hand_eye_source"] == "model"  # the default "auto", with a model that fits


@pytest.mark.slow
def test_rendered_faults_on_another_camera_and_mount_are_rejected_ridden_through_and_said() -> None:
    """Faults act on the rendered camera's detections too (the station's detector, then
    the FaultInjector): a 26 px outlier on P3 for 2 s and P6 + one rig edge occluded for
    1.5 s during TRACK, IBUVS-C, another camera and mount, rendered at supersampling 1
    (a quarter of the rendering; measured 78 s, 0.13 mm, camera path 1.030)."""
    data = load_scenario(OTHER).to_mapping()
    data["camera"]["supersampling"] = 1
    data["faults"] = [
        {"kind": "outlier", "features": ["dot_3"], "offset_px": [22, -15], "phase": "track", "after_s": 0.5,
         "duration_s": 2.0},
        {"kind": "occlude", "features": ["dot_6", "edge_0_0"], "phase": "track", "after_s": 1.0, "duration_s": 1.5},
    ]
    result = run_servo_task(scenario_from_mapping(data, name="other_faults"), "ibuvs-c", camera="rendered")
    r = result.report
    assert r["failure"] is None and r["phase"] == "done", r["failure"]
    assert r["final_translation_error_m"] <= 1.0e-3 and r["final_rotation_error_deg"] <= 0.05
    assert r["camera_path_ratio"] <= 1.05 and r["camera_rotation_ratio"] <= 1.02
    outlier, occlude = r["faults"]
    assert outlier["start_s"] is not None and occlude["start_s"] is not None
    events = r["events"]
    assert any("outlier rejected: P3" in e for e in events), events
    assert any("P6 not seen: going on with" in e for e in events) and any("P6 seen again" in e for e in events)
    # Joint speeds (commanded and measured) within the limits: tests/conftest.py, every run.


def test_the_7dof_arm_takes_the_shortest_tool_path_and_keeps_its_joints_centred() -> None:
    scenario, result = ideal_run("case2_iiwa7", "ibuvs-r")
    r = result.report
    assert r["num_joints"] == 7
    assert r["converged"], r["failure"] or r.get("note")
    assert r["ee_path_ratio"] <= 1.02 and r["ee_rotation_ratio"] <= 1.02
    # The null space (one self-motion) is used for centring, never left to drift: at the
    # taught tool pose the joints end nearer the middle of their ranges than the IK
    # solution there (the configuration nearest the seed, not centred).
    kin = scenario.robot.kinematics()
    mid, half = (kin.q_upper + kin.q_lower) / 2, (kin.q_upper - kin.q_lower) / 2

    def off_centre(q: np.ndarray) -> float:
        return float(np.sum((np.min(half) / half * (q - mid)) ** 2))  # the cost the centring lowers

    q = result.log.q
    q_ik = result.loop.simulation.desired_positions()
    assert off_centre(q[-1]) < off_centre(q_ik), (off_centre(q[-1]), off_centre(q_ik))
    assert np.all(np.abs(q - mid) < half), np.degrees(np.max(np.abs(q - mid) / half, axis=0))
