"""The closed loop: our station (arm, camera, target) and the servo block around it.

::

  arm_camera_simulation ── color_image ───────────> UncalibratedServo ── joint_velocity_command ──┐
        ^                 (or features: IdealFeatureCamera, or the      (held between ticks)       │
        │                  noisy FeatureDetector, simulator side)                                 │
        │            └─ joint_state ────────────────────>  ^                                       │
        └──────────────────────────────────────────────────────────────────────────────────────┘

The station is one user of :class:`~uvs.systems.uncalibrated_servo.UncalibratedServo`:
build the station, add the block, connect. Only the station reads ground truth (K,
the camera mount, the target, poses); the block reads images (or features), joint
states, the arm's own model and the taught image. Simulated detector noise is added
on the simulator side, by a FeatureDetector of the station's own in front of the
block's ``features`` input. Loggers record what the metrics and figures need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput, VectorLogSink
from pydrake.systems.sensors import ImageRgba8U

from uvs.diagrams.fault_injector import FaultInjector
from uvs.diagrams.ideal_feature_camera import IdealFeatureCamera
from uvs.diagrams.scenario import Scenario
from uvs.diagrams.simulation import ArmCameraSimulation, build_simulation
from uvs.systems.feature_averager import FeatureAveragerConfig, average_still_frames
from uvs.systems.feature_detector import FeatureDetector
from uvs.systems.feature_vectorizer import FeatureVectorizer
from uvs.systems.features import ImageFeatures
from uvs.systems.servo_config import ServoConfig
from uvs.systems.supervision import METHODS
from uvs.systems.uncalibrated_servo import DitherFrameError, UncalibratedServo, taught_dither_offsets


@dataclass
class ServoLoop:
    """The closed-loop Diagram and handles into it."""

    diagram: Diagram
    simulation: ArmCameraSimulation
    method: str
    config: ServoConfig
    servo: UncalibratedServo
    camera: LeafSystem | None  # the station's own feature source (ideal camera, noisy detector), or None
    loggers: dict[str, VectorLogSink]

    @property
    def fault_injector(self) -> FaultInjector | None:
        """The station's camera-fault injector (scenarios with camera faults), or None."""
        return next((s for s in self.diagram.GetSystems() if isinstance(s, FaultInjector)), None)

    def subsystem(self, name: str):
        """A servo system by name (e.g. "supervisor"), or None for one this method lacks."""
        return self.servo.GetSubsystemByName(name) if self.servo.HasSubsystemNamed(name) else None

    @property
    def supervisor(self):
        return self.subsystem("supervisor")

    @property
    def controller(self):
        return self.subsystem("servo_controller")

    @property
    def taught_features(self) -> ImageFeatures:
        return self.servo.taught_features

    @property
    def taught_servo_features(self) -> ImageFeatures:
        return self.servo.taught_servo_features


def _frames_at(simulation: ArmCameraSimulation, camera_system, num_frames: int, period_s: float):
    """A function q -> what the station's camera gives with the arm held at q.

    "Teach by showing" uses it at the desired pose. It works in scratch contexts (the
    run's own context is untouched). With ``camera_system`` None the result is the
    rendered colour image (a copy); otherwise ImageFeatures from that system (the
    ideal camera, or the noisy detector on the rendered image), averaged over
    ``num_frames`` frames taken ``period_s`` apart before time -1 s, as if the arm
    stood still there (the noise, if any, is drawn as for those frames; each call
    takes the frames before the previous call's, as a camera recording pose after
    pose would, so no two poses share a noise draw); identical frames (no noise)
    cost one.
    """
    sim_context = simulation.diagram.CreateDefaultContext()
    # The arm held still (the kinematic arm's pose is its integrated command).
    simulation.diagram.GetInputPort("joint_velocity_command").FixValue(sim_context, np.zeros(simulation.num_joints))
    image_port = simulation.diagram.GetOutputPort("color_image") if simulation.sensor is not None else None
    if camera_system is None:
        def image_at(q: np.ndarray):
            simulation.set_arm_positions(sim_context, q)
            image = image_port.Eval(sim_context)  # the cache's value: copy it
            kept = ImageRgba8U(image.width(), image.height())
            kept.mutable_data[:] = image.data
            return kept

        return image_at
    camera_context = camera_system.CreateDefaultContext()
    still = FeatureAveragerConfig(max_frames=max(int(num_frames), 1), still_rms_px=1e6)
    ideal = isinstance(camera_system, IdealFeatureCamera)

    taken = 0  # frames recorded so far, by earlier calls

    def features_at(q: np.ndarray) -> ImageFeatures:
        nonlocal taken
        simulation.set_arm_positions(sim_context, q)
        start = taken
        taken += still.max_frames
        if ideal:
            camera_system.GetInputPort("X_WC").FixValue(
                camera_context, simulation.diagram.GetOutputPort("X_WC").Eval(sim_context)
            )
        else:
            camera_system.get_input_port().FixValue(camera_context, image_port.Eval(sim_context))

        def frame(k: int) -> ImageFeatures:
            camera_context.SetTime(-1.0 - (start + k) * period_s)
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


def ideal_camera_for(scenario: Scenario, simulation: ArmCameraSimulation) -> IdealFeatureCamera:
    """The station's ideal camera (exact projections + the scenario's noise), to connect to ``X_WC``."""
    X_WT = scenario.X_WT()
    target = simulation.target
    segments_W = X_WT.multiply(target.edge_endpoints_T().reshape(-1, 3).T).T
    camera_system = IdealFeatureCamera(
        scenario.camera.intrinsics(), X_WT.multiply(target.plane_points_T().T).T, segments_W,
        target.segment_directions(), (scenario.camera.width, scenario.camera.height), scenario.feature_noise_px,
        scenario.seed,
    )
    camera_system.set_name("ideal_feature_camera (stand-in)")
    return camera_system


def build_servo_loop(
    scenario: Scenario,
    method: str,
    config: ServoConfig | None = None,
    meshcat=None,
    camera: str = "rendered",
    arm: str = "dynamic",
) -> ServoLoop:
    """The full closed loop for one scenario and method ("ibuvs", "ibuvs-c", "ibuvs-r").

    Args:
        camera: "rendered" (RenderEngineVtk image + FeatureDetector, the product) or
            "ideal" (IdealFeatureCamera: exact projections with the scenario's noise, a
            labelled stand-in for fast studies; the servo systems are the same).
        arm: "dynamic" (MultibodyPlant + inverse-dynamics PD controller, the product) or
            "kinematic" (the integrated command is the joint state: the fast
            stand-in, with ``camera="ideal"`` only). Together, ``camera="ideal",
            arm="kinematic"`` is the fast mode of studies.
    """
    if camera not in ("rendered", "ideal"):
        raise ValueError(f"camera must be 'rendered' or 'ideal', got {camera!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if arm == "kinematic" and camera != "ideal":
        raise ValueError("arm: the kinematic stand-in renders nothing; use it with camera 'ideal'")
    config = config or scenario.servo
    period = config.period_s
    simulation = build_simulation(scenario, meshcat=meshcat, control_period_s=period, arm=arm)
    builder = DiagramBuilder()
    sim = builder.AddSystem(simulation.diagram)
    size = (scenario.camera.width, scenario.camera.height)
    camera_system = None
    if camera == "ideal":
        camera_system = ideal_camera_for(scenario, simulation)
    elif scenario.feature_noise_px > 0 or any(f.kind != "push" for f in scenario.faults):
        # Simulated detector noise and camera faults belong to the simulator side: the
        # station detects (the same detector as the block's), adds the noise and the
        # faults in front of the block.
        camera_system = FeatureDetector(
            simulation.target.appearance(), size, config.detector, scenario.feature_noise_px, scenario.seed
        )
        camera_system.set_name("noisy_feature_detector (simulated noise)")
    frame_at = _frames_at(simulation, camera_system, scenario.teach_frames, period)
    q_d = simulation.desired_positions()
    taught = frame_at(q_d)
    dither = None
    if config.supervisor.refine_cycles > 0:
        dither = [frame_at(q_d + offset) for offset in taught_dither_offsets(len(q_d), config)]
    robot = scenario.robot
    taught_kwargs = (
        dict(taught_image=taught, target_appearance=simulation.target.appearance())
        if camera_system is None else dict(taught_features=taught)
    )

    def make_servo(dither_frames) -> UncalibratedServo:
        return UncalibratedServo(
            method, robot.model, robot.base_frame, robot.tool_frame, image_size=size, config=config,
            taught_dither_frames=dither_frames, **taught_kwargs,
        )

    try:
        servo = make_servo(dither)
    except DitherFrameError:
        # The dither around the taught pose takes a feature out of view: REFINE uses the taught image.
        servo = make_servo(None)
    builder.AddNamedSystem("uncalibrated_servo", servo)
    if camera_system is None:
        builder.Connect(sim.GetOutputPort("color_image"), servo.GetInputPort("color_image"))
    else:
        builder.AddSystem(camera_system)
        if camera == "ideal":
            builder.Connect(sim.GetOutputPort("X_WC"), camera_system.GetInputPort("X_WC"))
        else:
            builder.Connect(sim.GetOutputPort("color_image"), camera_system.get_input_port())
        source = camera_system.GetOutputPort("features")
        camera_faults = tuple(f for f in scenario.faults if f.kind != "push")
        if camera_faults:
            target = simulation.target
            names = [m.name for m in target.plane_marks] + [e.name for e in target.edge_marks]
            injector = builder.AddNamedSystem("fault_injector", FaultInjector(
                camera_faults, names, len(target.plane_marks), period, source.Allocate().get_value()))
            builder.Connect(source, injector.GetInputPort("features"))
            builder.Connect(servo.GetOutputPort("phase"), injector.GetInputPort("phase"))
            source = injector.GetOutputPort("features")
        builder.Connect(source, servo.GetInputPort("features"))
    joint_state = sim.GetOutputPort("joint_state")
    builder.Connect(joint_state, servo.GetInputPort("joint_state"))
    builder.Connect(servo.GetOutputPort("joint_velocity_command"), sim.GetInputPort("joint_velocity_command"))

    num_servo = servo.taught_servo_features.num_points
    vectorizer = builder.AddNamedSystem("feature_vectorizer", FeatureVectorizer(num_servo))
    builder.Connect(servo.GetOutputPort("servo_features"), vectorizer.get_input_port())
    loggers = {
        "joint_state": LogVectorOutput(joint_state, builder, period),
        "features": LogVectorOutput(vectorizer.get_output_port(), builder, period),
        "reference": LogVectorOutput(servo.GetOutputPort("reference_features"), builder, period),
        "phase": LogVectorOutput(servo.GetOutputPort("phase"), builder, period),
        "error_rms_px": LogVectorOutput(servo.GetOutputPort("feature_error_rms_px"), builder, period),
        "command": LogVectorOutput(servo.GetOutputPort("joint_velocity_command"), builder, period),
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name(f"uvs_{method}")
    return ServoLoop(
        diagram=diagram, simulation=simulation, method=method, config=config, servo=servo,
        camera=camera_system, loggers=loggers,
    )
