"""The simulated world: an arm with an eye-in-hand camera looking at the target.

Ground truth lives here. The Diagram built by :func:`build_simulation` exposes

  input  ``joint_velocity_command`` (n)  held between control ticks, turned into a
                                          desired joint trajectory (ramped within an
                                          acceleration limit, 97 % of the speed limits)
                                          for an inverse-dynamics controller
  output ``color_image``   (ImageRgba8U)  what the camera sees (sensor resolution)
  output ``joint_state``   (2n)           [q, v] of the arm
  output ``X_WF``, ``X_WC`` (RigidTransform) true tool and camera poses, for metrics
                                          and tests only: the servo must not read them

Two arms stand behind those ports (``arm=``):

- ``"dynamic"`` (the product): a MultibodyPlant stepped at ``simulation.time_step_s``,
  torque-driven by inverse dynamics with a PD law tracking the desired trajectory (its
  acceleration fed forward; Drake's InverseDynamicsController's law without its integral
  state, so the Diagram is discrete), rendered by RenderEngineVtk.
- ``"kinematic"`` (a labelled stand-in for fast studies): the desired trajectory *is*
  the joint state (perfect tracking, the same ramps and limits),
  the frames' poses are the plant's forward kinematics, and there is no scene and no
  ``color_image`` (use it with the ideal feature camera). The Diagram has discrete
  state only, so the Simulator steps from control tick to control tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import (
    Box,
    ClippingRange,
    DepthRange,
    GeometryInstance,
    MakePhongIllustrationProperties,
    LightParameter,
    MakeRenderEngineVtk,
    MeshcatVisualizer,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.geometry import ColorRenderCamera, DepthRenderCamera
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import FixedOffsetFrame, Frame, ModelInstanceIndex
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from uvs.diagrams.arm_kinematics import solve_frame_ik
from uvs.diagrams.config_io import ConfigError
from uvs.diagrams.scenario import Scenario
from uvs.models import resolve_model_file
from uvs.models.target_model import TargetModel, load_target_model
from uvs.diagrams.frame_pose_sensor import FramePoseSensor
from uvs.diagrams.image_binning import ImageBinning
from uvs.diagrams.joint_pd_acceleration import JointPdAcceleration
from uvs.diagrams.joint_velocity_integrator import JointVelocityIntegrator
from uvs.diagrams.kinematic_frame_poses import KinematicFramePoses

ARM_MODELS = ("dynamic", "kinematic")

RENDERER_NAME = "uvs_vtk"
CAMERA_FRAME = "camera"
_GREY_FLOOR = [0.35, 0.35, 0.35, 1.0]
_GREY_STAND = [0.45, 0.45, 0.46, 1.0]
_GREY_CAMERA = [0.15, 0.15, 0.15, 1.0]


def _soft_lights() -> list[LightParameter]:
    lights = [LightParameter(type="directional", frame="camera", direction=[0.0, 0.0, 1.0], intensity=0.3)]
    for angle in np.radians(np.arange(0.0, 360.0, 45.0)):
        direction = [np.cos(angle), np.sin(angle), 0.25]
        lights.append(LightParameter(type="directional", frame="camera", direction=direction, intensity=0.18))
    return lights


def _head_on_shade(diffuse: list[float], lights: list[LightParameter]) -> list[float]:
    """The colour RenderEngineVtk gives a matte surface of ``diffuse`` facing the camera
    under camera-frame directional ``lights`` (Lambert: diffuse x sum of intensity x
    cos of each light's angle to the view axis)."""
    gain = sum(
        light.intensity * max(0.0, light.direction[2] / float(np.linalg.norm(light.direction))) for light in lights
    )
    return [min(1.0, c * gain) for c in diffuse[:3]]


def _add_scenery(plant: MultibodyPlant, body, X_BG: RigidTransform, shape, name: str, rgba: list[float]) -> None:
    """Registers a visual for Meshcat only (the illustration role), not for the camera.

    The floor and the pedestal are scenery: matte grey, no feature. Rendered, the floor
    fills most of every frame, and at supersampling 2 its shading was half of each
    frame's render time; the camera sees the renderer's background instead, set to the
    floor's head-on shade (``_head_on_shade``), so frames look the same to the detector.
    """
    instance = GeometryInstance(X_BG, shape, name)
    instance.set_illustration_properties(MakePhongIllustrationProperties(np.asarray(rgba, dtype=float)))
    plant.RegisterVisualGeometry(body, instance)


def _add_arm(plant: MultibodyPlant, scenario: Scenario) -> ModelInstanceIndex:
    robot = scenario.robot
    (arm,) = Parser(plant).AddModels(str(resolve_model_file(robot.model)))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(robot.base_frame, arm))
    return arm


def _inverse_dynamics_controller(plant: MultibodyPlant, arm: ModelInstanceIndex, scenario: Scenario) -> Diagram:
    """The arm's torque controller: PD on the desired state with the desired acceleration
    fed forward (``simulation.position_gain``, ``velocity_gain``), through the inverse
    dynamics of ``plant`` (finalized; the arm's joints must be its only degrees of
    freedom). The law of Drake's InverseDynamicsController with no integral gain, built
    without its integrator's continuous state, so the station's Diagram is discrete and
    the Simulator steps from event to event (see JointPdAcceleration).

    Raises:
        ConfigError: the world has degrees of freedom besides the arm's (e.g. a target
            model with a joint): ``target.model`` names the model.

    Ports: inputs ``estimated_state``, ``desired_state`` (2n), ``desired_acceleration``
    (n); output ``generalized_force`` (n).
    """
    n = plant.num_velocities()
    if n != plant.num_velocities(arm):
        raise ConfigError(
            f"target.model: {scenario.target.model!r} adds {n - plant.num_velocities(arm)} degrees of freedom "
            "to the world; the target must be rigid (its links welded, no joints)"
        )
    sim = scenario.simulation
    builder = DiagramBuilder()
    pd = builder.AddSystem(JointPdAcceleration(np.full(n, sim.position_gain), np.full(n, sim.velocity_gain)))
    pd.set_name("joint_pd_acceleration")
    dynamics = builder.AddSystem(InverseDynamics(plant))
    dynamics.set_name("inverse_dynamics")
    builder.ExportInput(pd.GetInputPort("estimated_state"), "estimated_state")
    builder.ExportInput(pd.GetInputPort("desired_state"), "desired_state")
    builder.ExportInput(pd.GetInputPort("desired_acceleration"), "desired_acceleration")
    builder.ConnectInput("estimated_state", dynamics.get_input_port_estimated_state())
    builder.Connect(pd.GetOutputPort("commanded_acceleration"), dynamics.get_input_port_desired_acceleration())
    builder.ExportOutput(dynamics.get_output_port_generalized_force(), "generalized_force")
    controller = builder.Build()
    controller.set_name("inverse_dynamics_controller")
    return controller


def _joint_velocity_integrator(
    plant: MultibodyPlant, scenario: Scenario, control_period_s: float
) -> JointVelocityIntegrator:
    """The station's desired joint trajectory (both arms): the plant's limits, 97 % of its
    speed limits (``simulation.speed_limit_fraction``), ramps and acceleration limit."""
    sim = scenario.simulation
    return JointVelocityIntegrator(
        plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits(),
        plant.GetVelocityUpperLimits() * sim.speed_limit_fraction, control_period_s,
        ramp_s=sim.command_ramp_s, a_limit=sim.acceleration_limit,
    )


def _render_camera(scenario: Scenario) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    cam = scenario.camera
    s = cam.supersampling
    (fx, fy), (cx, cy) = cam.focal_px, cam.principal_px
    # Pixel (i, j) covers [i, i+1) x [j, j+1) in Drake's camera model, so an s x s
    # block of the supersampled image covers exactly one sensor pixel.
    info = CameraInfo(cam.width * s, cam.height * s, fx * s, fy * s, cx * s, cy * s)
    core = RenderCameraCore(RENDERER_NAME, info, ClippingRange(cam.clip_near_m, cam.clip_far_m), RigidTransform())
    depth_core = RenderCameraCore(
        RENDERER_NAME, info, ClippingRange(cam.clip_near_m, cam.clip_far_m), RigidTransform()
    )
    return ColorRenderCamera(core, False), DepthRenderCamera(
        depth_core, DepthRange(cam.clip_near_m * 1.01, cam.clip_far_m * 0.99)
    )


@dataclass
class ArmCameraSimulation:
    """The simulation Diagram and handles into it (simulator side)."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph | None  # None for the kinematic arm
    arm: ModelInstanceIndex
    tool_frame: Frame
    camera_frame: Frame
    integrator: JointVelocityIntegrator
    sensor: RgbdSensor | None  # None for the kinematic arm (no scene)
    scenario: Scenario
    target: TargetModel
    arm_model: str = "dynamic"  # "dynamic" | "kinematic", see the module's docstring
    _ik_cache: dict = field(default_factory=dict, repr=False)

    @property
    def num_joints(self) -> int:
        return self.plant.num_positions(self.arm)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_lower, q_upper, v_limit) of the arm's joints."""
        return (
            self.plant.GetPositionLowerLimits(),
            self.plant.GetPositionUpperLimits(),
            self.plant.GetVelocityUpperLimits(),
        )

    def solve_tool_ik(self, X_WF: RigidTransform, q_seed: np.ndarray | None = None, what: str = "pose") -> np.ndarray:
        """Joint positions placing the tool frame F at X_WF (nearest to the seed)."""
        seed = np.radians(self.scenario.robot.ik_seed_deg) if q_seed is None else q_seed
        return solve_frame_ik(self.plant, self.tool_frame, X_WF, seed, what=what)

    def desired_positions(self) -> np.ndarray:
        """Joint positions at the desired (taught) tool pose."""
        if "desired" not in self._ik_cache:
            self._ik_cache["desired"] = self.solve_tool_ik(
                self.scenario.X_WF_desired(), what=f"scenario {self.scenario.name!r}: desired tool pose"
            )
        return self._ik_cache["desired"]

    def start_positions(self) -> np.ndarray:
        """Joint positions at the start tool pose (seeded from the desired ones)."""
        if "start" not in self._ik_cache:
            self._ik_cache["start"] = self.solve_tool_ik(
                self.scenario.X_WF_start(),
                self.desired_positions(),
                what=f"scenario {self.scenario.name!r}: start tool pose",
            )
        return self._ik_cache["start"]

    def set_arm_positions(self, root_context: Context, q: np.ndarray) -> None:
        """Puts the arm at rest at ``q`` and holds it there.

        Args:
            root_context: the root context of this Diagram or of one containing it.
        """
        if self.arm_model == "dynamic":
            plant_context = self.plant.GetMyMutableContextFromRoot(root_context)
            self.plant.SetPositions(plant_context, self.arm, q)
            self.plant.SetVelocities(plant_context, self.arm, np.zeros(self.num_joints))
        self.integrator.set_position(self.integrator.GetMyMutableContextFromRoot(root_context), q)


def build_simulation(
    scenario: Scenario,
    target: TargetModel | None = None,
    meshcat=None,
    control_period_s: float = 0.05,
    arm: str = "dynamic",
) -> ArmCameraSimulation:
    """Builds the arm + camera + target simulation Diagram for a scenario.

    Args:
        scenario: the task (camera, mount, target placement, plant settings).
        target: the target model (read from ``scenario.target.model`` if None).
        meshcat: a Meshcat instance to visualise into, or None (dynamic arm only).
        control_period_s: period at which the velocity command is sampled.
        arm: "dynamic" (the product) or "kinematic" (the fast stand-in, no
            ``color_image``); see the module's docstring.
    """
    if arm not in ARM_MODELS:
        raise ValueError(f"arm: must be one of {', '.join(ARM_MODELS)}, got {arm!r}")
    target = target or load_target_model(scenario.target.model)
    if arm == "kinematic":
        if meshcat is not None:
            raise ValueError("arm: the kinematic stand-in has no scene to show in Meshcat (use 'dynamic')")
        return _build_kinematic_simulation(scenario, target, control_period_s)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=scenario.simulation.time_step_s), builder
    )
    params = RenderEngineVtkParams()
    # Diffuse light from several directions around the view: no visible side of a
    # mark is left dark, so its whole outline has colour.
    params.lights = _soft_lights()
    # The background is the floor as it looks head-on (the floor itself is not rendered).
    params.default_clear_color = _head_on_shade(_GREY_FLOOR, params.lights)
    scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(params))

    arm = _add_arm(plant, scenario)
    tool_body_frame = plant.GetFrameByName(scenario.robot.tool_frame, arm)
    X_FC = scenario.X_FC()
    camera_frame = plant.AddFrame(FixedOffsetFrame(CAMERA_FRAME, tool_body_frame, X_FC))
    # Camera housing behind the optical centre (outside its own view).
    plant.RegisterVisualGeometry(
        tool_body_frame.body(), X_FC @ RigidTransform([0.0, 0.0, -0.03]), Box(0.08, 0.03, 0.05),
        "camera_housing", _GREY_CAMERA,
    )

    (target_instance,) = Parser(plant).AddModels(str(target.source))
    X_WT = scenario.X_WT()
    target_link = plant.GetBodyByName("target", target_instance)
    plant.WeldFrames(plant.world_frame(), target_link.body_frame(), X_WT)
    floor_z = X_WT.translation()[2] - 0.011
    _add_scenery(
        plant, plant.world_body(), RigidTransform([0.5, 0.0, floor_z - 0.01]), Box(4.0, 4.0, 0.02), "floor", _GREY_FLOOR
    )
    if floor_z < -0.02:
        _add_scenery(
            plant, plant.world_body(), RigidTransform([0.0, 0.0, floor_z / 2]), Box(0.3, 0.3, -floor_z), "pedestal",
            _GREY_STAND,
        )
    plant.Finalize()

    sim = scenario.simulation
    integrator = builder.AddSystem(_joint_velocity_integrator(plant, scenario, control_period_s))
    integrator.set_name("joint_velocity_integrator")
    controller = builder.AddSystem(_inverse_dynamics_controller(plant, arm, scenario))
    builder.Connect(plant.get_state_output_port(arm), controller.GetInputPort("estimated_state"))
    builder.Connect(integrator.get_desired_state_output_port(), controller.GetInputPort("desired_state"))
    builder.Connect(integrator.get_desired_acceleration_output_port(), controller.GetInputPort("desired_acceleration"))
    builder.Connect(controller.GetOutputPort("generalized_force"), plant.get_actuation_input_port(arm))

    color_camera, depth_camera = _render_camera(scenario)
    sensor = builder.AddSystem(
        RgbdSensor(plant.GetBodyFrameIdOrThrow(tool_body_frame.body().index()), X_FC, color_camera, depth_camera)
    )
    sensor.set_name("eye_in_hand_camera")
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    cam = scenario.camera
    if cam.supersampling > 1:
        binning = builder.AddSystem(ImageBinning(cam.width, cam.height, cam.supersampling))
        binning.set_name("pixel_area_integration")
        builder.Connect(sensor.color_image_output_port(), binning.get_input_port())
        image_port = binning.get_output_port()
    else:
        image_port = sensor.color_image_output_port()

    poses = builder.AddSystem(FramePoseSensor(plant, {"F": tool_body_frame, "C": camera_frame}))
    poses.set_name("ground_truth_poses")
    builder.Connect(plant.get_body_poses_output_port(), poses.get_input_port())

    builder.ExportInput(integrator.get_input_port(), "joint_velocity_command")
    builder.ExportOutput(image_port, "color_image")
    builder.ExportOutput(plant.get_state_output_port(arm), "joint_state")
    builder.ExportOutput(poses.GetOutputPort("X_WF"), "X_WF")
    builder.ExportOutput(poses.GetOutputPort("X_WC"), "X_WC")
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    diagram = builder.Build()
    diagram.set_name("arm_camera_simulation")
    return ArmCameraSimulation(
        diagram=diagram,
        plant=plant,
        scene_graph=scene_graph,
        arm=arm,
        tool_frame=tool_body_frame,
        camera_frame=camera_frame,
        integrator=integrator,
        sensor=sensor,
        scenario=scenario,
        target=target,
    )


def _build_kinematic_simulation(
    scenario: Scenario, target: TargetModel, control_period_s: float
) -> ArmCameraSimulation:
    """The kinematic stand-in: integrator -> joint state -> forward kinematics."""
    plant = MultibodyPlant(0.0)
    arm = _add_arm(plant, scenario)
    tool_body_frame = plant.GetFrameByName(scenario.robot.tool_frame, arm)
    camera_frame = plant.AddFrame(FixedOffsetFrame(CAMERA_FRAME, tool_body_frame, scenario.X_FC()))
    plant.Finalize()
    builder = DiagramBuilder()
    integrator = builder.AddSystem(_joint_velocity_integrator(plant, scenario, control_period_s))
    integrator.set_name("joint_velocity_integrator")
    poses = builder.AddSystem(KinematicFramePoses(plant, arm, {"F": tool_body_frame, "C": camera_frame}))
    poses.set_name("ground_truth_poses (kinematic)")
    builder.Connect(integrator.get_desired_state_output_port(), poses.get_input_port())
    builder.ExportInput(integrator.get_input_port(), "joint_velocity_command")
    builder.ExportOutput(integrator.get_desired_state_output_port(), "joint_state")
    builder.ExportOutput(poses.GetOutputPort("X_WF"), "X_WF")
    builder.ExportOutput(poses.GetOutputPort("X_WC"), "X_WC")
    diagram = builder.Build()
    diagram.set_name("kinematic_arm_simulation (stand-in)")
    return ArmCameraSimulation(
        diagram=diagram, plant=plant, scene_graph=None, arm=arm, tool_frame=tool_body_frame,
        camera_frame=camera_frame, integrator=integrator, sensor=None, scenario=scenario, target=target,
        arm_model="kinematic",
    )
