"""The closed loop: the simulated arm and camera, and the servo systems around them.

::

  arm_camera_simulation ── color_image ──> FeatureDetector ── features ──┬──> HomographyEstimator ──┐
        ^        └─ joint_state ──────────────┬───────────────────────┐  │    (ibuvs-c/r)            v
        │                                     v                       v  v                   TrajectoryGenerator
  joint_velocity_command <── ServoController <── JacobianEstimator   Supervisor ── plan_request ──┘   │
        (track: J+ (ydot* - gain (y - y*)))  <── reference y*, ydot* ───────────────────────────────┘
                                              <── phase, override_velocity (probe, calibration) ── Supervisor

Only the simulation reads ground truth (K, the camera mount, the target, poses);
the servo systems read images, joint states, the arm's own model and the taught
image. Loggers record what the metrics and figures need.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource, LogVectorOutput, VectorLogSink

from uvs.diagrams.scenario import Scenario
from uvs.diagrams.servo_config import ServoConfig
from uvs.diagrams.simulation import ArmCameraSimulation, build_simulation
from uvs.systems.feature_detector import FeatureDetector
from uvs.systems.feature_vectorizer import FeatureVectorizer
from uvs.systems.dither import dither_offsets, dither_phases
from uvs.systems.features import ImageFeatures, servo_features
from uvs.systems.feature_averager import FeatureAverager, FeatureAveragerConfig, average_still_frames
from uvs.systems.homography_estimator import HomographyEstimator
from uvs.systems.ideal_feature_camera import IdealFeatureCamera
from uvs.systems.jacobian_estimator import JacobianEstimator
from uvs.systems.robot_kinematics import RobotKinematics
from uvs.systems.servo_controller import ServoController
from uvs.systems.supervision import METHODS
from uvs.systems.supervisor import Supervisor
from uvs.systems.trajectory_generator import TrajectoryGenerator

FRAME_OF_METHOD = {"ibuvs-c": "camera", "ibuvs-r": "tool"}


@dataclass
class ServoLoop:
    """The closed-loop Diagram and handles into it."""

    diagram: Diagram
    simulation: ArmCameraSimulation
    method: str
    config: ServoConfig
    detector: FeatureDetector
    supervisor: Supervisor
    jacobian_estimator: JacobianEstimator
    controller: ServoController
    generator: TrajectoryGenerator | None
    homography_estimator: HomographyEstimator | None
    loggers: dict[str, VectorLogSink]
    taught_features: ImageFeatures
    taught_servo_features: ImageFeatures


def taught_dither_average(simulation: ArmCameraSimulation, features_at, config) -> np.ndarray | None:
    """The taught servo features averaged over the REFINE dither around the desired pose.

    ``features_at(q)`` gives the ImageFeatures seen with the arm at q. None when the
    refinement is off or a feature leaves the view during the dither.
    """
    cfg = config.supervisor
    if cfg.refine_cycles <= 0:
        return None
    q_d = simulation.desired_positions()
    amplitude = np.radians(cfg.refine_amplitude_deg)
    samples = []
    for tau in dither_phases(cfg.refine_samples):
        offset, _ = dither_offsets(tau, amplitude, len(q_d))
        f = servo_features(features_at(q_d + offset))
        if not f.point_valid.all():
            return None
        samples.append(np.asarray(f.points, dtype=float).reshape(-1))
    return np.mean(samples, axis=0)


def _features_at(simulation: ArmCameraSimulation, camera_system, camera: str, num_frames: int = 1,
                 period_s: float = 0.05):
    """A function q -> ImageFeatures that the loop's camera sees with the arm held at q.

    "Teach by showing" uses it at the desired pose. It works in scratch contexts (the
    run's own context is untouched). The arm stands still, so it averages
    ``num_frames`` frames taken ``period_s`` apart before time -1 s (the noise, if
    configured, is drawn as for those frames); identical frames (no noise) cost one.
    """
    sim_context = simulation.diagram.CreateDefaultContext()
    camera_context = camera_system.CreateDefaultContext()
    still = FeatureAveragerConfig(max_frames=max(int(num_frames), 1), still_rms_px=1e6)

    def features_at(q: np.ndarray) -> ImageFeatures:
        simulation.set_arm_positions(sim_context, q)
        if camera == "rendered":
            camera_system.get_input_port().FixValue(
                camera_context, simulation.diagram.GetOutputPort("color_image").Eval(sim_context)
            )
        else:
            camera_system.GetInputPort("X_WC").FixValue(
                camera_context, simulation.diagram.GetOutputPort("X_WC").Eval(sim_context)
            )

        def frame(k: int) -> ImageFeatures:
            camera_context.SetTime(-1.0 - k * period_s)
            return camera_system.GetOutputPort("features").Eval(camera_context)

        first = frame(0)
        if still.max_frames == 1:
            return first
        second = frame(1)
        if np.array_equal(first.points, second.points, equal_nan=True) and np.array_equal(
            first.segments, second.segments, equal_nan=True
        ):
            return first
        others = (second,) + tuple(frame(k) for k in range(2, still.max_frames))
        return average_still_frames(first, others, still)[0]

    return features_at


def build_servo_loop(
    scenario: Scenario, method: str, config: ServoConfig | None = None, meshcat=None, camera: str = "rendered"
) -> ServoLoop:
    """The full closed loop for one scenario and method ("ibuvs", "ibuvs-c", "ibuvs-r").

    Args:
        camera: "rendered" (RenderEngineVtk image + FeatureDetector, the product) or
            "ideal" (IdealFeatureCamera: exact projections with the scenario's noise, a
            labelled stand-in for fast studies; the servo systems are the same).
    """
    if camera not in ("rendered", "ideal"):
        raise ValueError(f"camera must be 'rendered' or 'ideal', got {camera!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    config = config or scenario.servo
    period = config.period_s
    simulation = build_simulation(scenario, meshcat=meshcat, control_period_s=period)
    builder = DiagramBuilder()
    sim = builder.AddSystem(simulation.diagram)
    size = (scenario.camera.width, scenario.camera.height)
    if camera == "rendered":
        # The detector knows the marks' colours; the servo side never sees geometry.
        appearance = simulation.target.appearance()
        detector = builder.AddSystem(
            FeatureDetector(appearance, size, config.detector, scenario.feature_noise_px, scenario.seed)
        )
        detector.set_name("feature_detector")
        builder.Connect(sim.GetOutputPort("color_image"), detector.get_input_port())
    else:
        X_WT = scenario.X_WT()
        target = simulation.target
        segments_W = X_WT.multiply(target.edge_endpoints_T().reshape(-1, 3).T).T
        detector = builder.AddSystem(
            IdealFeatureCamera(
                scenario.camera.intrinsics(), X_WT.multiply(target.plane_points_T().T).T, segments_W,
                target.segment_directions(), size, scenario.feature_noise_px, scenario.seed,
            )
        )
        detector.set_name("ideal_feature_camera (stand-in)")
        builder.Connect(sim.GetOutputPort("X_WC"), detector.GetInputPort("X_WC"))
    features_at = _features_at(simulation, detector, camera, config.averager.max_frames, period)
    taught = features_at(simulation.desired_positions())
    num_points = taught.num_points
    refined = taught_dither_average(simulation, features_at, config)
    taught_servo = servo_features(taught)
    # The servo regulates the plane marks and the rig edges' midpoints (depth structure).
    num_servo = taught_servo.num_points

    taught_source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(taught)))
    taught_source.set_name("taught_image_features")
    kinematics = RobotKinematics(scenario.robot.model)

    estimator = builder.AddSystem(JacobianEstimator(kinematics, num_servo, config.jacobian, period))
    estimator.set_name("jacobian_estimator")
    controller = builder.AddSystem(
        ServoController(kinematics.num_joints, num_servo, config.controller, kinematics.v_limit, period)
    )
    controller.set_name("servo_controller")
    supervisor = builder.AddSystem(
        Supervisor(method, kinematics, num_points, config.supervisor, period, num_servo_points=num_servo)
    )
    supervisor.set_name("supervisor")

    features = detector.GetOutputPort("features")
    servo = detector.GetOutputPort("servo_features")
    joint_state = sim.GetOutputPort("joint_state")
    phase = supervisor.GetOutputPort("phase")
    builder.Connect(servo, estimator.GetInputPort("features"))
    builder.Connect(joint_state, estimator.GetInputPort("joint_state"))
    builder.Connect(phase, estimator.GetInputPort("phase"))

    builder.Connect(servo, controller.GetInputPort("features"))
    builder.Connect(estimator.GetOutputPort("jacobian"), controller.GetInputPort("jacobian"))
    builder.Connect(phase, controller.GetInputPort("phase"))
    builder.Connect(supervisor.GetOutputPort("override_velocity"), controller.GetInputPort("override_velocity"))
    builder.Connect(controller.GetOutputPort("joint_velocity_command"), sim.GetInputPort("joint_velocity_command"))

    builder.Connect(features, supervisor.GetInputPort("features"))
    builder.Connect(taught_source.get_output_port(), supervisor.GetInputPort("desired_features"))
    builder.Connect(joint_state, supervisor.GetInputPort("joint_state"))
    builder.Connect(estimator.GetOutputPort("jacobian"), supervisor.GetInputPort("jacobian"))
    builder.Connect(controller.GetOutputPort("feature_error_rms_px"), supervisor.GetInputPort("feature_error_rms_px"))
    if refined is not None:
        refined_source = builder.AddSystem(ConstantVectorSource(refined))
        refined_source.set_name("taught_dither_average")
        builder.Connect(refined_source.get_output_port(), supervisor.GetInputPort("refined_reference"))

    generator = homographies = None
    if method in FRAME_OF_METHOD:
        # Plans are made at rest: H and H_inf from the frames averaged while still.
        averager = builder.AddSystem(FeatureAverager(period, config.averager, taught))
        averager.set_name("feature_averager")
        builder.Connect(features, averager.get_input_port())
        still_features = averager.GetOutputPort("averaged_features")
        homographies = builder.AddSystem(HomographyEstimator())
        homographies.set_name("homography_estimator")
        builder.Connect(still_features, homographies.GetInputPort("current_features"))
        builder.Connect(taught_source.get_output_port(), homographies.GetInputPort("desired_features"))
        planner = config.planner
        if planner.update_period_s != period:
            planner = replace(planner, update_period_s=period)
        generator = builder.AddSystem(
            TrajectoryGenerator(
                num_points, FRAME_OF_METHOD[method], planner, num_off_plane=taught.num_segments,
                plan_off_plane=config.plan_off_plane,
            )
        )
        generator.set_name("trajectory_generator")
        builder.Connect(homographies.GetOutputPort("homography"), generator.GetInputPort("homography"))
        builder.Connect(
            homographies.GetOutputPort("infinite_homography"), generator.GetInputPort("infinite_homography")
        )
        builder.Connect(taught_source.get_output_port(), generator.GetInputPort("desired_features"))
        builder.Connect(supervisor.GetOutputPort("hand_eye_term"), generator.GetInputPort("hand_eye_term"))
        builder.Connect(supervisor.GetOutputPort("plan_request"), generator.GetInputPort("plan_request"))
        builder.Connect(still_features, generator.GetInputPort("current_features"))
        builder.Connect(generator.GetOutputPort("plan_status"), supervisor.GetInputPort("plan_status"))
        reference = generator.GetOutputPort("reference_features")
        reference_velocity = generator.GetOutputPort("reference_velocity")
    else:
        # Classical IBUVS regulates onto the taught image.
        ref = builder.AddSystem(ConstantVectorSource(np.asarray(taught_servo.points, dtype=float).reshape(-1)))
        ref.set_name("taught_reference")
        zero = builder.AddSystem(ConstantVectorSource(np.zeros(2 * num_servo)))
        zero.set_name("zero_reference_velocity")
        reference, reference_velocity = ref.get_output_port(), zero.get_output_port()
    builder.Connect(reference, controller.GetInputPort("reference_features"))
    builder.Connect(reference_velocity, controller.GetInputPort("reference_velocity"))

    vectorizer = builder.AddSystem(FeatureVectorizer(num_servo))
    vectorizer.set_name("feature_vectorizer")
    builder.Connect(servo, vectorizer.get_input_port())
    loggers = {
        "joint_state": LogVectorOutput(joint_state, builder, period),
        "features": LogVectorOutput(vectorizer.get_output_port(), builder, period),
        "reference": LogVectorOutput(reference, builder, period),
        "phase": LogVectorOutput(phase, builder, period),
        "error_rms_px": LogVectorOutput(controller.GetOutputPort("feature_error_rms_px"), builder, period),
        "command": LogVectorOutput(controller.GetOutputPort("joint_velocity_command"), builder, period),
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name(f"uvs_{method}")
    return ServoLoop(
        diagram=diagram,
        simulation=simulation,
        method=method,
        config=config,
        detector=detector,
        supervisor=supervisor,
        jacobian_estimator=estimator,
        controller=controller,
        generator=generator,
        homography_estimator=homographies,
        loggers=loggers,
        taught_features=taught,
        taught_servo_features=taught_servo,
    )
