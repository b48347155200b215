"""A user's own Diagram with the servo block: their plant, their camera, their actuation.

Nothing here comes from our station (``uvs.diagrams``): the arm is a MultibodyPlant
built here from a model file, the camera an RgbdSensor on a RenderEngineVtk with
Drake's defaults (or, for fast tests, the user's own "detector": exact projection of
the target's marks), and the actuation one of

- "pd": the plant's own joint PD controllers on a desired state (discrete plant),
- "idc": Drake's InverseDynamicsController on a desired state,

where the desired state integrates the servo's held joint-velocity command. The
servo block is the only uvs system in the loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, JointActuatorIndex, PdControllerGains
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import Diagram, DiagramBuilder, EventStatus, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, Integrator, Multiplexer, PassThrough
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor

from uvs.diagrams.arm_kinematics import solve_frame_ik
from uvs.models import model_path
from uvs.models.target_model import load_target_model
from uvs.systems import ImageFeatures, ServoConfig, UncalibratedServo, taught_dither_offsets

WIDTH, HEIGHT = 640, 480


@dataclass(frozen=True)
class Arm:
    """An arm model and where its task sits (the user's own numbers)."""

    model: str
    base_frame: str
    tool_frame: str
    ik_seed_deg: tuple[float, ...]
    X_WT: RigidTransform  # target
    X_TC_taught: RigidTransform  # camera at the taught pose, in the target frame


UR10E = Arm(
    "ur10e.urdf", "base_link", "tool", (114.0, -87.0, -108.0, -85.0, 88.0, 189.0),
    RigidTransform(RollPitchYaw(np.radians([0.0, 0.0, 180.0])), [0.50, 0.45, -0.55]),
    RigidTransform(RollPitchYaw(np.radians([180.0, 0.0, 0.0])), [0.6571, -0.3286, 1.15]),
)

# The camera on the tool (unknown to the servo) and its intrinsics (unknown too).
X_FC = RigidTransform(RollPitchYaw(np.radians([-8.0, 6.0, 15.0])), [0.06, 0.04, -0.10])
K = np.array([[280.0, 0.0, 320.0], [0.0, 280.0, 240.0], [0.0, 0.0, 1.0]])


class ProjectingDetector(LeafSystem):
    """The user's own "detector": exact projections of the target's marks from the plant's poses.

    Input ``body_poses`` (the plant's); output ``features`` (ImageFeatures).
    """

    def __init__(self, plant: MultibodyPlant, camera_frame, X_WT: RigidTransform) -> None:
        super().__init__()
        target = load_target_model("target.sdf")
        self._plane_W = X_WT.multiply(target.plane_points_T().T).T
        self._segments_W = X_WT.multiply(target.edge_endpoints_T().reshape(-1, 3).T).T.reshape(-1, 2, 3)
        self._directions = target.segment_directions()
        self._body = int(camera_frame.body().index())
        self._X_BC = camera_frame.GetFixedPoseInBodyFrame()
        self._poses = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()] * plant.num_bodies())
        )
        self.DeclareAbstractOutputPort(
            "features", lambda: AbstractValue.Make(self.features_at(RigidTransform())), self._calc
        )

    def features_at(self, X_WC: RigidTransform) -> ImageFeatures:
        def project(p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            p_C = X_WC.inverse().multiply(p_W.T).T
            uv = (K @ (p_C / p_C[:, 2:3]).T).T[:, :2]
            inside = (p_C[:, 2] > 0.05) & np.all((uv > 8) & (uv < np.array([WIDTH, HEIGHT]) - 8), axis=1)
            return uv, inside

        points, point_ok = project(self._plane_W)
        ends, end_ok = project(self._segments_W.reshape(-1, 3))
        segment_ok = end_ok.reshape(-1, 2).all(axis=1)
        return ImageFeatures(
            points=np.where(point_ok[:, None], points, np.nan), point_valid=point_ok,
            segments=np.where(segment_ok[:, None, None], ends.reshape(-1, 2, 2), np.nan), segment_valid=segment_ok,
            segment_direction=self._directions, image_size=(WIDTH, HEIGHT),
        )

    def _calc(self, context, output) -> None:
        X_WC = self._poses.Eval(context)[self._body] @ self._X_BC
        output.set_value(self.features_at(X_WC))


def _camera(parent_frame_id, X_PC: RigidTransform) -> RgbdSensor:
    info = CameraInfo(WIDTH, HEIGHT, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    core = RenderCameraCore("vtk", info, ClippingRange(0.02, 6.0), RigidTransform())
    return RgbdSensor(parent_frame_id, X_PC, ColorRenderCamera(core, False),
                      DepthRenderCamera(core, DepthRange(0.03, 5.9)))


def _arm_plant(arm: Arm, plant: MultibodyPlant):
    (instance,) = Parser(plant).AddModels(str(model_path(arm.model)))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(arm.base_frame, instance))
    return instance


@dataclass
class UserWorld:
    """The user's world (no servo yet) and the poses they chose."""

    diagram: Diagram  # input joint_velocity_command; outputs color_image or features, joint_state
    plant: MultibodyPlant
    tool_frame: object
    integrator: Integrator
    q_taught: np.ndarray
    q_start: np.ndarray
    X_WF_taught: RigidTransform

    def place_arm(self, root_context, q: np.ndarray) -> None:
        """The arm at rest at q, and the desired state there (the world is a subsystem of root)."""
        plant_context = self.plant.GetMyMutableContextFromRoot(root_context)
        self.plant.SetPositions(plant_context, q)
        self.plant.SetVelocities(plant_context, np.zeros(len(q)))
        self.integrator.set_integral_value(self.integrator.GetMyMutableContextFromRoot(root_context), q)

    def tool_pose(self, root_context) -> RigidTransform:
        return self.tool_frame.CalcPoseInWorld(self.plant.GetMyContextFromRoot(root_context))


def build_user_world(
    arm: Arm = UR10E,
    actuation: str = "idc",
    camera: str = "rendered",
    start_offset: RigidTransform = RigidTransform(RollPitchYaw(np.radians([5.0, -5.0, 30.0])), [-0.12, -0.05, 0.05]),
) -> UserWorld:
    """The user's plant, camera and actuation, with the command integrated into a desired state."""
    if actuation not in ("pd", "idc"):
        raise ValueError(actuation)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))  # Drake's defaults
    instance = _arm_plant(arm, plant)
    (target,) = Parser(plant).AddModels(str(model_path("target.sdf")))
    plant.WeldFrames(plant.world_frame(), plant.GetBodyByName("target", target).body_frame(), arm.X_WT)
    tool = plant.GetFrameByName(arm.tool_frame, instance)
    camera_frame = plant.AddFrame(FixedOffsetFrame("user_camera", tool, X_FC))
    if actuation == "pd":
        # (GetJointActuatorIndices() is empty before Finalize(): walk the actuators by index.)
        for i in range(plant.num_actuators()):
            plant.get_joint_actuator(JointActuatorIndex(i)).set_controller_gains(PdControllerGains(p=4000.0, d=200.0))
    plant.Finalize()
    n = plant.num_positions(instance)

    if camera == "rendered":
        sensor = builder.AddSystem(_camera(plant.GetBodyFrameIdOrThrow(tool.body().index()),
                                           tool.GetFixedPoseInBodyFrame() @ X_FC))
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        builder.ExportOutput(sensor.color_image_output_port(), "color_image")
    else:
        detector = builder.AddSystem(ProjectingDetector(plant, camera_frame, arm.X_WT))
        builder.Connect(plant.get_body_poses_output_port(), detector.get_input_port())
        builder.ExportOutput(detector.get_output_port(), "features")
    builder.ExportOutput(plant.get_state_output_port(instance), "joint_state")

    # Actuation: the held velocity command integrated into a desired state [q_d; v_d].
    integrator = builder.AddSystem(Integrator(n))
    command = builder.AddSystem(PassThrough(n))
    mux = builder.AddSystem(Multiplexer([n, n]))
    builder.ExportInput(command.get_input_port(), "joint_velocity_command")
    builder.Connect(command.get_output_port(), integrator.get_input_port())
    builder.Connect(integrator.get_output_port(), mux.get_input_port(0))
    builder.Connect(command.get_output_port(), mux.get_input_port(1))
    if actuation == "pd":
        builder.Connect(mux.get_output_port(), plant.get_desired_state_input_port(instance))
        zero = builder.AddSystem(ConstantVectorSource(np.zeros(n)))
        builder.Connect(zero.get_output_port(), plant.get_actuation_input_port(instance))
    else:
        control_plant = MultibodyPlant(0.0)
        _arm_plant(arm, control_plant)
        control_plant.Finalize()
        idc = builder.AddSystem(
            InverseDynamicsController(control_plant, np.full(n, 400.0), np.zeros(n), np.full(n, 40.0), False)
        )
        builder.Connect(plant.get_state_output_port(instance), idc.get_input_port_estimated_state())
        builder.Connect(mux.get_output_port(), idc.get_input_port_desired_state())
        builder.Connect(idc.get_output_port_control(), plant.get_actuation_input_port(instance))
    diagram = builder.Build()

    X_WF_taught = arm.X_WT @ arm.X_TC_taught @ X_FC.inverse()
    q_taught = solve_frame_ik(plant, tool, X_WF_taught, np.radians(arm.ik_seed_deg))
    q_start = solve_frame_ik(plant, tool, X_WF_taught @ start_offset, q_taught)
    return UserWorld(diagram, plant, tool, integrator, q_taught, q_start, X_WF_taught)


def taught_view(world: UserWorld, offset: np.ndarray | None = None):
    """What the user's camera gives with the arm at the taught pose (plus a joint offset; a copy)."""
    context = world.diagram.CreateDefaultContext()
    world.place_arm(context, world.q_taught if offset is None else world.q_taught + offset)
    if world.diagram.HasOutputPort("color_image"):
        image = world.diagram.GetOutputPort("color_image").Eval(context)
        kept = ImageRgba8U(image.width(), image.height())
        kept.mutable_data[:] = image.data
        return kept
    return world.diagram.GetOutputPort("features").Eval(context)


def servo_loop(world: UserWorld, method: str, arm: Arm = UR10E, config: ServoConfig | None = None,
               dither: bool = False):
    """The user's world and the servo block, connected: (diagram, servo).

    ``dither``: also record the optional frames around the taught pose for REFINE.
    """
    taught = taught_view(world)
    frames = ([taught_view(world, offset) for offset in taught_dither_offsets(len(world.q_taught), config)]
              if dither else None)
    rendered = world.diagram.HasOutputPort("color_image")
    builder = DiagramBuilder()
    w = builder.AddSystem(world.diagram)
    servo = builder.AddSystem(UncalibratedServo(
        method, arm.model, arm.base_frame, arm.tool_frame, config=config, taught_dither_frames=frames,
        **(dict(taught_image=taught) if rendered else dict(taught_features=taught)),
    ))
    image = "color_image" if rendered else "features"
    builder.Connect(w.GetOutputPort(image), servo.GetInputPort(image))
    builder.Connect(w.GetOutputPort("joint_state"), servo.GetInputPort("joint_state"))
    builder.Connect(servo.GetOutputPort("joint_velocity_command"), w.GetInputPort("joint_velocity_command"))
    return builder.Build(), servo


def run(world: UserWorld, diagram, servo: UncalibratedServo, time_limit_s: float = 60.0):
    """Simulates from the start pose until the servo stops: (status, final X_WF, context)."""
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    world.place_arm(context, world.q_start)
    simulator.set_monitor(lambda c: EventStatus.ReachedTermination(diagram, "servo stopped")
                          if servo.get_status(c).stopped else EventStatus.Succeeded())
    simulator.Initialize()
    simulator.AdvanceTo(time_limit_s)
    return servo.get_status(context), world.tool_pose(context), context
