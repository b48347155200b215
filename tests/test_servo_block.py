"""The servo as one block in a user's own Diagram: their arm, their camera, their actuation.

The user's world (tests/user_diagram.py) uses nothing of our station: its own
MultibodyPlant, an RgbdSensor on RenderEngineVtk with Drake's defaults (or the
user's own detector), and the plant's PD or Drake's InverseDynamicsController on
the integrated command. Ground truth (the tool's pose) is read from the user's
plant, never by the servo.
"""

from __future__ import annotations

import numpy as np
import pytest

from user_diagram import UR10E, build_user_world, run, servo_loop
from uvs.diagrams.arm_kinematics import pose_error
from uvs.systems import ImageFeatures, ServoConfig, UncalibratedServo

MAX_TRANSLATION_M = 0.5e-3
MAX_ROTATION_DEG = 0.05


def assert_reached(world, status, X_WF) -> tuple[float, float]:
    assert status.done and status.failure is None, status.failure
    err_m, err_rad = pose_error(world.X_WF_taught, X_WF)
    assert err_m <= MAX_TRANSLATION_M and np.degrees(err_rad) <= MAX_ROTATION_DEG, (err_m, np.degrees(err_rad))
    return err_m, np.degrees(err_rad)


def test_the_block_has_the_public_ports_and_its_systems_by_name() -> None:
    world = build_user_world(UR10E, "idc", "features")
    _, servo = servo_loop(world, "ibuvs-r")
    inputs = {servo.get_input_port(i).get_name() for i in range(servo.num_input_ports())}
    outputs = {servo.get_output_port(i).get_name() for i in range(servo.num_output_ports())}
    assert inputs == {"features", "joint_state"}
    assert {"joint_velocity_command", "status", "reference_features", "feature_error_rms_px"} <= outputs
    for name in ("feature_averager", "homography_estimator", "trajectory_generator", "jacobian_estimator",
                 "servo_controller", "supervisor", "servo_feature_selector", "frame_sampler"):
        assert servo.HasSubsystemNamed(name), name
    # The command is held: no input reaches it without a control tick in between.
    command = servo.GetOutputPort("joint_velocity_command").get_index()
    assert not any(servo.HasDirectFeedthrough(i, command) for i in range(servo.num_input_ports()))


def test_bad_arguments_are_refused_naming_them() -> None:
    taught = ImageFeatures(points=np.zeros((8, 2)), point_valid=np.ones(8, bool))
    with pytest.raises(ValueError, match="method"):
        UncalibratedServo("pbvs", taught_features=taught)
    with pytest.raises(ValueError, match="exactly one of taught_image"):
        UncalibratedServo("ibuvs")
    with pytest.raises(ValueError, match="base_frame 'link_0'"):
        UncalibratedServo("ibuvs", base_frame="link_0", taught_features=taught)
    with pytest.raises(TypeError, match="config"):
        UncalibratedServo("ibuvs", taught_features=taught, config={"rate_hz": 10})
    with pytest.raises(TypeError, match="taught_image"):
        UncalibratedServo("ibuvs", taught_image=np.zeros((480, 640, 4), np.uint8))
    with pytest.raises(ValueError, match="taught_features: expected .* non-empty"):
        UncalibratedServo("ibuvs", taught_features=[])
    with pytest.raises(TypeError, match=r"taught_features\[0\]"):
        UncalibratedServo("ibuvs", taught_features=[{"points": []}])
    # What the task needs from the taught image is checked when the block is built.
    three = ImageFeatures(points=np.zeros((3, 2)), point_valid=np.ones(3, bool))
    with pytest.raises(ValueError, match="taught_features: has 3 plane marks; the servo needs at least 4"):
        UncalibratedServo("ibuvs", taught_features=three)
    # A taught image may lack marks (hidden at the taught pose) while min_visible_points are left.
    sparse = ImageFeatures(points=np.zeros((8, 2)), point_valid=np.arange(8) >= 4)
    with pytest.raises(ValueError, match=r"taught_features: misses P0, P1, P2, P3 \(only 4 marks seen; the servo "
                                         r"needs 5\) \(supervisor.min_visible_points\)"):
        UncalibratedServo("ibuvs", taught_features=sparse)
    UncalibratedServo("ibuvs", taught_features=ImageFeatures(points=np.zeros((8, 2)), point_valid=np.arange(8) != 3))
    with pytest.raises(ValueError, match="ibuvs-c plans with the infinite homography.* got 0"):
        UncalibratedServo("ibuvs-c", taught_features=taught)  # points only, no rig edges
    with pytest.raises(ValueError, match="image_size: .*set ImageFeatures.image_size"):
        UncalibratedServo("ibuvs", taught_features=taught, image_size=(1280, 720))
    with pytest.raises(ValueError, match="image_size: expected"):
        UncalibratedServo("ibuvs", taught_features=taught, image_size=640)
    with pytest.raises(ValueError, match=r"taught_features\[1\]: 4 points"):
        UncalibratedServo("ibuvs", taught_features=[taught, ImageFeatures(points=np.zeros((4, 2)),
                                                                          point_valid=np.ones(4, bool))])
    # The frames must make a 6-DOF chain from the base to the tool.
    with pytest.raises(ValueError, match="tool_frame 'tool': must differ"):
        UncalibratedServo("ibuvs", base_frame="tool", tool_frame="tool", taught_features=taught)
    with pytest.raises(ValueError, match="tool_frame 'upper_arm_link': .* in 2 of 6 directions"):
        UncalibratedServo("ibuvs", tool_frame="upper_arm_link", taught_features=taught)


def test_the_status_reports_phase_done_and_failure() -> None:
    world = build_user_world(UR10E, "idc", "features")
    diagram, servo = servo_loop(world, "ibuvs-c", config=ServoConfig())
    context = diagram.CreateDefaultContext()
    status = servo.GetOutputPort("status").Eval(servo.GetMyContextFromRoot(context))
    assert (status.phase, status.done, status.failure) == ("teach", False, None)


@pytest.mark.parametrize("actuation", ["idc", pytest.param("pd", marks=pytest.mark.slow)])
def test_user_diagram_with_own_detector_reaches_the_taught_pose(actuation: str) -> None:
    world = build_user_world(UR10E, actuation, "features")
    diagram, servo = servo_loop(world, "ibuvs-r")
    status, X_WF, _ = run(world, diagram, servo)
    assert_reached(world, status, X_WF)


@pytest.mark.slow
def test_user_diagram_with_rendervtk_defaults_reaches_the_taught_pose() -> None:
    # Drake's default renderer: default lights, default pale-blue background, no
    # supersampling (aliased edges: the detector's error is 0.11 px RMS, 0.04 px in our
    # station). With the optional frames around the taught pose: measured 0.29 mm / 0.013 deg
    # (0.61 mm while REFINE weighed where the edges end like the rest; one taught image alone:
    # 0.52 mm / 0.030 deg, was 2.5 mm, the detector's limit there: see test_readme).
    world = build_user_world(UR10E, "idc", "rendered")
    diagram, servo = servo_loop(world, "ibuvs-r", dither=True)
    assert servo.taught_features.point_valid.all(), "the detector must find every mark in a default scene"
    status, X_WF, _ = run(world, diagram, servo)
    assert status.done and status.failure is None, status.failure
    err_m, err_rad = pose_error(world.X_WF_taught, X_WF)
    assert err_m <= 0.5e-3 and np.degrees(err_rad) <= 0.05, (err_m, np.degrees(err_rad))


def test_the_block_reads_one_frame_per_control_tick_in_a_discrete_plant_world(monkeypatch) -> None:
    # A discrete MultibodyPlant steps in the same batch as the servo's estimators (unrestricted
    # updates at the tick); the command is latched after it (a discrete update). Read live, the
    # user's camera was evaluated twice per TRACK tick, the second time with the arm one plant
    # step on (a rendering camera rendered twice). The block now takes one frame per tick.
    from user_diagram import ProjectingDetector
    from pydrake.systems.analysis import Simulator

    calls: list[bytes] = []  # each computed frame's points
    calc = ProjectingDetector._calc

    def counting(self, context, output) -> None:
        calc(self, context, output)
        calls.append(output.get_value().points.tobytes())

    monkeypatch.setattr(ProjectingDetector, "_calc", counting)
    world = build_user_world(UR10E, "idc", "features")
    diagram, servo = servo_loop(world, "ibuvs-c")
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    world.place_arm(context, world.q_start)
    simulator.Initialize()
    period = servo.config.period_s
    while servo.get_status(context).phase != "track":
        assert context.get_time() < 10.0, servo.get_status(context).phase
        simulator.AdvanceTo(context.get_time() + period)
    calls.clear()
    simulator.AdvanceTo(context.get_time() + 1.0)
    assert servo.get_status(context).phase == "track"
    ticks = round(1.0 / period)
    frames = set(calls)
    assert len(frames) == ticks, (len(frames), ticks)  # one frame a tick, and the arm moves
    assert len(calls) <= ticks + 1, (len(calls), ticks)
