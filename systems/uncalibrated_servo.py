"""UncalibratedServo: the whole uncalibrated visual servo as one Drake Diagram block.

Drop it into any Diagram that has an arm (any MultibodyPlant model, any frame
names, n >= 6 joints), an eye-in-hand camera and a way to follow a joint-velocity
command. It knows the arm's own model and the image taught at the goal, nothing
else: not the camera's intrinsics, not its mount, not the target's geometry.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource, ZeroOrderHold
from pydrake.systems.sensors import ImageRgba8U

from uvs.systems.dither import dither_offsets, dither_phases
from uvs.systems.feature_averager import FeatureAverager, FeatureAveragerConfig, average_still_frames
from uvs.systems.feature_detector import FeatureDetector, FeatureExtractor
from uvs.systems.feature_gate import FeatureGate
from uvs.systems.features import ImageFeatures, MarkAppearance, servo_features
from uvs.systems.frame_sampler import FrameSampler
from uvs.systems.homography_estimator import HomographyEstimator
from uvs.systems.jacobian_estimator import JacobianEstimate, JacobianEstimator
from uvs.systems.robot_kinematics import RobotKinematics
from uvs.systems.servo_config import ServoConfig
from uvs.systems.servo_controller import ServoController
from uvs.systems.servo_feature_selector import ServoFeatureSelector
from uvs.systems.supervision import METHODS, taught_marks_problem
from uvs.systems.supervisor import Supervisor
from uvs.systems.trajectory_generator import TrajectoryGenerator

#: The frame each planned method moves on a straight line.
FRAME_OF_METHOD = {"ibuvs-c": "camera", "ibuvs-r": "tool"}


class DitherFrameError(ValueError):
    """A ``taught_dither_frames`` frame misses a feature (the dither took it out of view)."""


def taught_dither_offsets(num_joints: int, config: ServoConfig | None = None) -> list[np.ndarray]:
    """The joint offsets (rad) around the taught pose at which to record ``taught_dither_frames``.

    The REFINE phase averages the features over this same zero-mean dither; frames
    recorded at the taught joint positions plus each offset, in order, give it the
    matching reference.
    """
    cfg = (config or ServoConfig()).supervisor
    amplitude = np.radians(cfg.refine_amplitude_deg)
    return [dither_offsets(tau, amplitude, num_joints)[0] for tau in dither_phases(cfg.refine_samples)]


def _as_sequence(value, what: str | None = None) -> list:
    """One value or a sequence of them, as a list; ``what`` names an argument that may not be empty."""
    if value is None:
        out = []
    elif isinstance(value, (list, tuple)):
        out = list(value)
    else:
        out = [value]
    if what is not None and not out:
        raise ValueError(f"{what}: expected an image (or features) or a non-empty sequence of them, got none")
    return out


def _check_image(image, what: str, size: tuple[int, int] | None) -> np.ndarray:
    if not isinstance(image, ImageRgba8U):
        raise TypeError(f"{what}: expected a pydrake ImageRgba8U, got {type(image).__name__}")
    if size is not None and (image.width(), image.height()) != tuple(size):
        raise ValueError(f"{what}: a {image.width()}x{image.height()} image, the camera is {size[0]}x{size[1]}")
    return np.array(image.data, copy=True)


def _average(frames: list[ImageFeatures], what: str) -> ImageFeatures:
    """Frames taken at rest, averaged (all of them: the caller says they stood still)."""
    first = frames[0]
    for i, f in enumerate(frames[1:], start=1):
        if (f.num_points, f.num_segments) != (first.num_points, first.num_segments):
            raise ValueError(f"{what}[{i}]: {f.num_points} points and {f.num_segments} segments, "
                             f"frame 0 has {first.num_points} and {first.num_segments}")
    if len(frames) == 1:
        return frames[0]
    config = FeatureAveragerConfig(max_frames=len(frames), still_rms_px=1e9)
    return average_still_frames(frames[0], tuple(frames[1:]), config)[0]


def _image_size(value) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"image_size: expected (width, height) in pixels, got {value!r}") from None
    if width < 1 or height < 1:
        raise ValueError(f"image_size: expected positive (width, height), got {value!r}")
    return width, height


def _check_taught(taught: ImageFeatures, method: str, what: str, min_visible_points: int) -> None:
    """What the task will need from the taught image, checked now rather than in TEACH."""
    problem = taught_marks_problem(taught.point_valid, min_visible_points)
    if problem:
        raise ValueError(f"{what}: {problem} (supervisor.min_visible_points)")
    if method in FRAME_OF_METHOD:
        directions = taught.segment_direction[taught.segment_valid]
        seen = sum(1 for d in np.unique(directions) if np.sum(directions == d) >= 2)
        if seen < 4:
            raise ValueError(f"{what}: {method} plans with the infinite homography, which needs the rig's edges: "
                             f"at least 4 directions seen with 2 parallel edges each, got {seen}")


class UncalibratedServo(Diagram):
    """Uncalibrated visual servo: camera image and joint state in, joint-velocity command out.

    .. pydrake_system::

        name: UncalibratedServo
        input_ports:
        - color_image (or features)
        - joint_state
        output_ports:
        - joint_velocity_command
        - status
        - reference_features
        - feature_error_rms_px
        - servo_features
        - phase

    ``color_image`` (ImageRgba8U, ``image_size``) is what the eye-in-hand camera
    sees; built with ``taught_features`` instead of ``taught_image``, the block
    has a ``features`` input (ImageFeatures from the user's own detector, same
    marks and order) in its place. ``joint_state`` is the arm's [q; v] (2n).

    ``joint_velocity_command`` (n) is held between control ticks (a
    ZeroOrderHold at ``config.rate_hz``: no direct feedthrough), so a continuous
    integrator or controller downstream does not pull the servo chain at every
    integration step; it is zero once the task is done or failed. ``status``
    (SupervisorStatus) has ``phase`` (teach, probe, calibrate, plan, track,
    settle, refine, done, failed), ``done`` (the task finished at the taught
    pose), ``failure`` (why it stopped, or None), the events and the phase
    history. ``reference_features`` (2N) is y*(t), the planned image of the servo
    points (the taught image for classical IBUVS); ``feature_error_rms_px`` (1)
    the RMS distance of the valid servo points to it; ``servo_features``
    (ImageFeatures) the points the servo regulates (plane marks, then the rig
    edges' midpoints); ``phase`` (1) the phase as a number (see Phase), for
    loggers.

    The block reads its camera and ``joint_state`` once per control period,
    ``FRAME_LEAD_S`` (1 µs) before each tick (``frame_sampler``): every system of the
    tick works on that one frame, detected once, and on the joints it was seen at,
    however the user's plant orders its own updates at the tick (a plant whose step
    falls a rounding error before the tick would otherwise give joints one step ahead
    of the frame).

    Inside, each its own LeafSystem reachable by name (``GetSubsystemByName``):
    ``feature_detector`` (when built from an image), ``frame_sampler``, ``feature_gate`` (plane marks
    that do not fit the plane's homography are treated as not seen: outliers
    rejected, ``config.gate``), ``servo_feature_selector``, for IBUVS-C/R
    ``feature_averager``, ``still_feature_selector`` (the averaged frames' servo points:
    a plan starts on them, and so does the controller's feedback filter),
    ``homography_estimator`` and ``trajectory_generator``, then ``jacobian_estimator``,
    ``servo_controller``, ``supervisor``, ``command_hold``.

    The task: TEACH checks the taught image (a plane mark it lacks, hidden or cut
    at the taught pose, has no goal: the task goes on with the others, as long
    as ``min_visible_points`` are left); PROBE moves each joint a little and
    back (the image Jacobian's first estimate); CALIBRATE (IBUVS-R) turns the tool
    about two axes for the hand-eye term of eq. 20 (40 deg instead of 25 under detector
    noise, and IBUVS-C then turns too, for its camera model's sake); PLAN holds still, estimates H
    and H_inf against the taught image (H_inf from the camera model's poses of both views
    when it reprojects them, else the rig's vanishing points) and freezes the image trajectory of the
    shortest motion of the camera (IBUVS-C) or the tool (IBUVS-R), timed so that
    no feature moves faster than 90 px/s when the JacobianEstimator's camera model
    reprojects its samples within 0.15 px (clean features), 60 px/s otherwise
    (``config.planner``: under detector noise a faster plan bows); TRACK follows
    it with q̇ = J⁺ (ẏ* - λ (y - y*)) and the online Jacobian; SETTLE regulates
    onto the taught image; REFINE averages the detector's pixel quantization
    away with a small joint dither (under detector noise, after measuring J at
    the goal with a probe of each joint: the online J's rows it contradicts are
    left out, and where the rest is blind along a direction the measured J is
    used). On a redundant arm (n > 6), conditioning is
    judged in the 6-D task space and the null space keeps the joints centred.

    Args:
        method: "ibuvs" (classical), "ibuvs-c" (planned camera path) or
            "ibuvs-r" (planned tool path).
        robot_model: the arm: a model file (its ``base_frame`` is welded to the
            world) or a finalized MultibodyPlant whose positions are the arm's.
        base_frame, tool_frame: frame names in that model; the tool frame is the
            task frame F that IBUVS-R moves straight.
        taught_image: the ImageRgba8U the camera sees at the taught pose, or a
            sequence of frames taken there at rest (averaged: useful under noise).
        taught_features: instead of ``taught_image``: ImageFeatures (or a
            sequence of them) from the user's own detector; the block then has a
            ``features`` input.
        image_size: (width, height) of the camera; None: the taught image's.
        config: the servo settings (None: the product defaults, ServoConfig()).
        target_appearance: the marks' identities and colours for the detector
            (None: the shipped target's, ``uvs.models`` ``target.sdf``).
        taught_dither_frames: optional, for the REFINE phase: frames (images or
            ImageFeatures, as the taught ones) seen at the taught pose plus each
            of :func:`taught_dither_offsets`, in order. Without them REFINE
            uses the taught image itself as its reference.

    Raises:
        ValueError or TypeError: naming the argument that is missing, of the
            wrong type or inconsistent (e.g. a taught image with fewer than
            ``config.supervisor.min_visible_points`` plane marks).
    """

    def __init__(
        self,
        method: str,
        robot_model: str | Path | MultibodyPlant = "ur10e.urdf",
        base_frame: str = "base_link",
        tool_frame: str = "tool",
        taught_image: ImageRgba8U | Sequence[ImageRgba8U] | None = None,
        image_size: tuple[int, int] | None = None,
        config: ServoConfig | None = None,
        *,
        taught_features: ImageFeatures | Sequence[ImageFeatures] | None = None,
        target_appearance: Sequence[MarkAppearance] | None = None,
        taught_dither_frames: Sequence[ImageRgba8U] | Sequence[ImageFeatures] | None = None,
    ) -> None:
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"method: must be one of {', '.join(METHODS)}, got {method!r}")
        if (taught_image is None) == (taught_features is None):
            raise ValueError("give exactly one of taught_image (the block detects) and taught_features "
                             "(your own detector feeds the 'features' input)")
        config = ServoConfig() if config is None else config
        if not isinstance(config, ServoConfig):
            raise TypeError(f"config: expected a ServoConfig, got {type(config).__name__}")
        self._method, self._config = method, config
        period = config.period_s
        kinematics = RobotKinematics(robot_model, base_frame, tool_frame)
        self._kinematics = kinematics
        n = kinematics.num_joints

        builder = DiagramBuilder()
        from_image = taught_image is not None
        if from_image:
            images = _as_sequence(taught_image, "taught_image")
            first = images[0]
            if not isinstance(first, ImageRgba8U):
                raise TypeError(f"taught_image: expected a pydrake ImageRgba8U, got {type(first).__name__}")
            size = _image_size(image_size) if image_size is not None else (first.width(), first.height())
            if target_appearance is None:
                # Imported here: uvs.models reads its marks into uvs.systems' types.
                from uvs.models.target_appearance import load_target_appearance

                target_appearance = load_target_appearance()
            appearance = tuple(target_appearance)
            extractor = FeatureExtractor(appearance, size, config.detector)

            def frames_of(values, what: str) -> list[ImageFeatures]:
                return [extractor.detect(_check_image(v, f"{what}[{i}]", size)) for i, v in enumerate(values)]

            taught = _average(frames_of(images, "taught_image"), "taught_image")
            detector = builder.AddNamedSystem("feature_detector", FeatureDetector(appearance, size, config.detector))
            builder.ExportInput(detector.get_input_port(), "color_image")
            features = detector.GetOutputPort("features")
        else:
            given = _as_sequence(taught_features, "taught_features")
            for i, f in enumerate(given):
                if not isinstance(f, ImageFeatures):
                    raise TypeError(f"taught_features[{i}]: expected ImageFeatures, got {type(f).__name__}")
            taught = _average(given, "taught_features")
            size = _image_size(image_size) if image_size is not None else taught.image_size
            if size != taught.image_size:
                raise ValueError(f"image_size: {size}, the taught features come from a {taught.image_size} image "
                                 "(set ImageFeatures.image_size in your detector)")

            def frames_of(values, what: str) -> list[ImageFeatures]:
                out = list(values)
                for i, f in enumerate(out):
                    if not isinstance(f, ImageFeatures) or f.num_points != taught.num_points:
                        raise TypeError(f"{what}[{i}]: expected ImageFeatures like the taught ones")
                return out

            features = None  # the exported input "features", connected to the gate below
        _check_taught(taught, method, "taught_image" if from_image else "taught_features",
                      config.supervisor.min_visible_points)
        # One frame per tick, and the joints it was seen at, taken just before it: every system of
        # the tick sees the same pair, whenever the user's plant steps.
        sampler = builder.AddNamedSystem("frame_sampler", FrameSampler(period, taught, joint_state_size=2 * n))
        if features is None:
            builder.ExportInput(sampler.GetInputPort("features"), "features")
        else:
            builder.Connect(features, sampler.GetInputPort("features"))
        # Every system reads the gated features: outlier marks are not seen.
        gate = builder.AddNamedSystem("feature_gate", FeatureGate(taught, config.gate, period))
        builder.Connect(sampler.GetOutputPort("features"), gate.get_input_port())
        features = gate.get_output_port()
        selector = builder.AddNamedSystem(
            "servo_feature_selector", ServoFeatureSelector(taught.num_points, taught.num_segments, size)
        )
        builder.Connect(features, selector.get_input_port())
        servo = selector.get_output_port()
        self._taught = taught
        taught_servo = servo_features(taught)
        num_points, num_servo = taught.num_points, taught_servo.num_points

        dither = _as_sequence(taught_dither_frames)
        if dither:
            expected = len(taught_dither_offsets(n, config))
            if len(dither) != expected:
                raise ValueError(f"taught_dither_frames: expected {expected} frames (one per taught_dither_offsets), "
                                 f"got {len(dither)}")
            samples = [servo_features(f) for f in frames_of(dither, "taught_dither_frames")]
            if not all(np.all(f.point_valid | ~taught_servo.point_valid) for f in samples):
                raise DitherFrameError("taught_dither_frames: a frame misses a feature the taught image has")
            refined = np.where(np.repeat(taught_servo.point_valid, 2),
                               np.mean([f.point_vector() for f in samples], axis=0), np.nan)
        else:
            refined = taught_servo.point_vector()

        def connect_features(port) -> None:
            builder.Connect(features, port)

        taught_source = builder.AddNamedSystem("taught_features", ConstantValueSource(AbstractValue.Make(taught)))
        refined_source = builder.AddNamedSystem("taught_refine_reference", ConstantVectorSource(refined))
        estimator = builder.AddNamedSystem(
            "jacobian_estimator", JacobianEstimator(kinematics, num_servo, config.jacobian, period, num_rigid_points=num_points)
        )
        controller = builder.AddNamedSystem(
            "servo_controller",
            ServoController(n, num_servo, config.controller, kinematics.v_limit, period, kinematics=kinematics),
        )
        supervisor = builder.AddNamedSystem(
            "supervisor",
            Supervisor(method, kinematics, num_points, config.supervisor, period, num_servo,
                       dithered_reference=bool(dither)),
        )
        hold = builder.AddNamedSystem("command_hold", ZeroOrderHold(period, n))

        builder.ExportInput(sampler.GetInputPort("joint_state"), "joint_state")
        for system in (estimator, supervisor, controller):
            builder.Connect(sampler.GetOutputPort("joint_state"), system.GetInputPort("joint_state"))
        phase = supervisor.GetOutputPort("phase")
        builder.Connect(servo, estimator.GetInputPort("features"))
        builder.Connect(phase, estimator.GetInputPort("phase"))
        builder.Connect(servo, controller.GetInputPort("features"))
        builder.Connect(estimator.GetOutputPort("jacobian"), controller.GetInputPort("jacobian"))
        builder.Connect(phase, controller.GetInputPort("phase"))
        builder.Connect(supervisor.GetOutputPort("override_velocity"), controller.GetInputPort("override_velocity"))
        builder.Connect(supervisor.GetOutputPort("hold"), controller.GetInputPort("hold"))
        builder.Connect(controller.GetOutputPort("joint_velocity_command"), hold.get_input_port())
        connect_features(supervisor.GetInputPort("features"))
        builder.Connect(taught_source.get_output_port(), supervisor.GetInputPort("desired_features"))
        builder.Connect(estimator.GetOutputPort("jacobian"), supervisor.GetInputPort("jacobian"))
        builder.Connect(controller.GetOutputPort("feature_error_rms_px"), supervisor.GetInputPort("feature_error_rms_px"))
        builder.Connect(refined_source.get_output_port(), supervisor.GetInputPort("refined_reference"))

        if method in FRAME_OF_METHOD:
            # Plans are made at rest: H and H_inf from the frames averaged while still.
            averager = builder.AddNamedSystem("feature_averager", FeatureAverager(period, config.averager, taught))
            connect_features(averager.get_input_port())
            still = averager.GetOutputPort("averaged_features")
            still_selector = builder.AddNamedSystem(
                "still_feature_selector", ServoFeatureSelector(taught.num_points, taught.num_segments, size)
            )
            builder.Connect(still, still_selector.get_input_port())
            builder.Connect(still_selector.get_output_port(), controller.GetInputPort("still_features"))
            # H_inf from the camera model (see model_infinite_homography) rather than the rig's
            # vanishing points: exact on clean features, and under noise the model's poses of all
            # the marks beat short bars' vanishing points once the calibration rotations (IBUVS-C's
            # too, after a repeated probe) have pinned K down.
            homographies = builder.AddNamedSystem(
                "homography_estimator",
                HomographyEstimator(jacobian_model=JacobianEstimate.uninitialized(num_servo, n)),
            )
            builder.Connect(estimator.GetOutputPort("jacobian"), homographies.GetInputPort("jacobian"))
            builder.Connect(still, homographies.GetInputPort("current_features"))
            builder.Connect(taught_source.get_output_port(), homographies.GetInputPort("desired_features"))
            generator = builder.AddNamedSystem(
                "trajectory_generator",
                TrajectoryGenerator(
                    num_points, FRAME_OF_METHOD[method], config.planner, num_off_plane=taught.num_segments,
                    plan_off_plane=config.plan_off_plane, period_s=period,
                ),
            )
            builder.Connect(homographies.GetOutputPort("homography"), generator.GetInputPort("homography"))
            builder.Connect(
                homographies.GetOutputPort("infinite_homography"), generator.GetInputPort("infinite_homography")
            )
            builder.Connect(taught_source.get_output_port(), generator.GetInputPort("desired_features"))
            builder.Connect(supervisor.GetOutputPort("hand_eye_term"), generator.GetInputPort("hand_eye_term"))
            builder.Connect(supervisor.GetOutputPort("plan_request"), generator.GetInputPort("plan_request"))
            builder.Connect(still, generator.GetInputPort("current_features"))
            # The plan's pace follows the noise the camera model's fit measures (NaN: the noisy pace).
            builder.Connect(estimator.GetOutputPort("model_rms_px"), generator.GetInputPort("feature_noise_px"))
            # A visibility plan's turn off the geodesic is drawn with the model's K.
            builder.Connect(estimator.GetOutputPort("model_intrinsics"), generator.GetInputPort("camera_intrinsics"))
            builder.Connect(generator.GetOutputPort("plan_status"), supervisor.GetInputPort("plan_status"))
            reference = generator.GetOutputPort("reference_features")
            reference_velocity = generator.GetOutputPort("reference_velocity")
        else:
            # Classical IBUVS regulates onto the taught image.
            ref = builder.AddNamedSystem(
                "taught_reference", ConstantVectorSource(taught_servo.point_vector())
            )
            zero = builder.AddNamedSystem("zero_reference_velocity", ConstantVectorSource(np.zeros(2 * num_servo)))
            reference, reference_velocity = ref.get_output_port(), zero.get_output_port()
        builder.Connect(reference, controller.GetInputPort("reference_features"))
        builder.Connect(reference_velocity, controller.GetInputPort("reference_velocity"))

        builder.ExportOutput(hold.get_output_port(), "joint_velocity_command")
        builder.ExportOutput(supervisor.GetOutputPort("status"), "status")
        builder.ExportOutput(reference, "reference_features")
        builder.ExportOutput(controller.GetOutputPort("feature_error_rms_px"), "feature_error_rms_px")
        builder.ExportOutput(servo, "servo_features")
        builder.ExportOutput(phase, "phase")
        builder.BuildInto(self)
        self.set_name(f"uncalibrated_servo_{method}")

    @property
    def method(self) -> str:
        return self._method

    @property
    def config(self) -> ServoConfig:
        return self._config

    @property
    def kinematics(self) -> RobotKinematics:
        """The arm's own model, as the servo knows it."""
        return self._kinematics

    @property
    def num_joints(self) -> int:
        return self._kinematics.num_joints

    @property
    def taught_features(self) -> ImageFeatures:
        """The features of the taught image (averaged over the taught frames)."""
        return self._taught

    @property
    def taught_servo_features(self) -> ImageFeatures:
        return servo_features(self._taught)

    def get_status(self, root_context):
        """The Supervisor's status in a root context of a Diagram containing this block."""
        supervisor = self.GetSubsystemByName("supervisor")
        return supervisor.get_status(supervisor.GetMyContextFromRoot(root_context))
