"""The simulation Diagram: headless rendering, poses reached, joint commands, frames.

Ground truth here is independent of the code under test: the UR10e DH product,
the scenario's numbers turned into poses with scipy, a numpy pinhole projection,
and the closed-form response of the computed-torque PD loop.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import PerceptionProperties, RenderLabel
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial
from scipy.spatial.transform import Rotation

from uvs.diagrams.scenario import Scenario, load_scenario
from uvs.diagrams.simulation import ArmCameraSimulation, build_simulation
from uvs.systems.feature_detector import DetectorConfig, FeatureExtractor

D = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
A = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
_O = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.array([[np.sqrt(2.0)], [np.sqrt(6.0)]])


def dh_tool_pose(q: np.ndarray) -> np.ndarray:
    """X_WF of the UR10e DH chain (base at the world origin) plus the 0.10 m tool."""
    T = np.eye(4)
    for i in range(6):
        ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(ALPHA[i]), np.sin(ALPHA[i])
        T = T @ np.array(
            [[ct, -st * ca, st * sa, A[i] * ct], [st, ct * ca, -ct * sa, A[i] * st], [0, sa, ca, D[i]], [0, 0, 0, 1]]
        )
    T[:3, 3] += 0.10 * T[:3, 2]
    return T


def rpy_pose(xyz, rpy_deg) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = Rotation.from_euler("ZYX", rpy_deg[::-1], degrees=True).as_matrix()
    X[:3, 3] = xyz
    return X


def pose_errors(X: np.ndarray, Y: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(X) @ Y
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec()))


def pinhole(scenario: Scenario, X_WC: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    (fx, fy), (cx, cy) = scenario.camera.focal_px, scenario.camera.principal_px
    p_C = (p_W - X_WC[:3, 3]) @ X_WC[:3, :3]
    return np.column_stack([fx * p_C[:, 0] / p_C[:, 2] + cx, fy * p_C[:, 1] / p_C[:, 2] + cy])


def chroma_hue(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(rgb, dtype=float)[..., :3] @ _O.T
    return np.linalg.norm(o, axis=-1), np.arctan2(o[..., 1], o[..., 0])


@pytest.fixture(scope="module")
def sims() -> dict[str, ArmCameraSimulation]:
    return {name: build_simulation(load_scenario(name)) for name in ("case1", "case2")}


@pytest.fixture(scope="module")
def sim(sims) -> ArmCameraSimulation:
    return sims["case1"]


def run_with_command(sim: ArmCameraSimulation, q0: np.ndarray, v: np.ndarray, durations: list[float]):
    """Joint states after each duration (from rest at q0, constant command v)."""
    context = sim.diagram.CreateDefaultContext()
    sim.set_arm_positions(context, q0)
    sim.diagram.GetInputPort("joint_velocity_command").FixValue(context, v)
    simulator = Simulator(sim.diagram, context)
    simulator.Initialize()
    states = []
    for t in durations:
        simulator.AdvanceTo(t)
        states.append(sim.diagram.GetOutputPort("joint_state").Eval(context).copy())
    return states, context


def test_diagram_ports(sim) -> None:
    d = sim.diagram
    assert d.num_input_ports() == 1 and d.GetInputPort("joint_velocity_command").size() == 6
    names = {d.get_output_port(i).get_name() for i in range(d.num_output_ports())}
    assert {"color_image", "joint_state", "X_WF", "X_WC"} <= names
    assert d.GetOutputPort("joint_state").size() == 12


def test_sensor_renders_at_the_scenarios_intrinsics_times_supersampling(sim) -> None:
    cam = sim.scenario.camera
    s = cam.supersampling
    intr = sim.sensor.default_color_render_camera().core().intrinsics()
    assert (intr.width(), intr.height()) == (cam.width * s, cam.height * s)
    assert (intr.focal_x(), intr.focal_y()) == (cam.focal_px[0] * s, cam.focal_px[1] * s)
    assert (intr.center_x(), intr.center_y()) == (cam.principal_px[0] * s, cam.principal_px[1] * s)


@pytest.fixture(scope="module")
def desired_image(sim) -> np.ndarray:
    context = sim.diagram.CreateDefaultContext()
    sim.set_arm_positions(context, sim.desired_positions())
    return np.asarray(sim.diagram.GetOutputPort("color_image").Eval(context).data).copy()


def test_headless_rendering_shows_the_target_where_the_projection_says(sim, desired_image) -> None:
    scenario = sim.scenario
    assert desired_image.shape == (scenario.camera.height, scenario.camera.width, 4)
    assert desired_image[..., :3].std() > 10.0  # not blank
    X_WC = scenario.X_WC_desired().GetAsMatrix4()
    X_WT = scenario.X_WT().GetAsMatrix4()
    target = sim.target
    centres_T = [m.p_TM for m in target.plane_marks] + [(e.p_TA + e.p_TB) / 2 for e in target.edge_marks]
    colours = [m.rgba for m in target.plane_marks] + [e.rgba for e in target.edge_marks]
    uv = pinhole(scenario, X_WC, np.array(centres_T) @ X_WT[:3, :3].T + X_WT[:3, 3])
    near_mark = np.zeros(desired_image.shape[:2], dtype=bool)
    for (u, v), rgba in zip(uv, colours):
        pixel = desired_image[int(v), int(u)] / 255.0  # pixel (i, j) covers [i, i+1) x [j, j+1)
        chroma, hue = chroma_hue(pixel)
        true_chroma, true_hue = chroma_hue(np.array(rgba))
        assert chroma > 0.5 * true_chroma  # lit, not in shadow
        assert abs(np.degrees(np.angle(np.exp(1j * (hue - true_hue))))) < 3.0
        near_mark[max(0, int(v) - 40) : int(v) + 40, max(0, int(u) - 40) : int(u) + 40] = True
    # Everything away from the marks is grey (the arm, plate and floor carry no colour).
    chroma, _ = chroma_hue(desired_image[~near_mark] / 255.0)
    assert chroma.max() < DetectorConfig().min_chroma / 2


def test_the_floor_is_scenery_and_the_background_is_its_head_on_shade(sim, desired_image) -> None:
    # The floor is drawn in Meshcat only; rendered into the camera (its perception role
    # assigned here) it looks head-on exactly as the background the camera sees instead.
    sg = sim.scene_graph
    inspector = sg.model_inspector()
    (floor,) = [g for g in inspector.GetAllGeometryIds() if inspector.GetName(g).endswith("floor")]
    assert inspector.GetPerceptionProperties(floor) is None
    assert inspector.GetIllustrationProperties(floor) is not None
    context = sim.diagram.CreateDefaultContext()
    sim.diagram.GetInputPort("joint_velocity_command").FixValue(context, np.zeros(sim.num_joints))
    sim.set_arm_positions(context, sim.desired_positions())
    rgba = inspector.GetIllustrationProperties(floor).GetProperty("phong", "diffuse")
    properties = PerceptionProperties()
    properties.AddProperty("phong", "diffuse", rgba)
    properties.AddProperty("label", "id", RenderLabel(1))
    sg.AssignRole(sg.GetMyMutableContextFromRoot(context), sim.plant.get_source_id(), floor, properties)
    with_floor = np.asarray(sim.diagram.GetOutputPort("color_image").Eval(context).data)
    corners = (slice(0, 40), slice(0, 40)), (slice(-40, None), slice(-40, None))
    for rows, cols in corners:  # the floor fills the image's corners at the taught pose
        assert np.abs(with_floor[rows, cols, :3].astype(int) - desired_image[rows, cols, :3]).max() <= 1


def test_ik_poses_are_exact_and_within_limits(sims) -> None:
    for sim in sims.values():
        lower, upper, _ = sim.joint_limits()
        scenario = sim.scenario
        for q, X in ((sim.desired_positions(), scenario.X_WF_desired()), (sim.start_positions(), scenario.X_WF_start())):
            assert np.all(q > lower) and np.all(q < upper)
            err_m, err_rad = pose_errors(dh_tool_pose(q), X.GetAsMatrix4())
            assert err_m < 1e-9 and err_rad < 1e-9


@pytest.mark.parametrize("case", ["case1", "case2"])
@pytest.mark.parametrize("view", ["start", "desired"])
def test_the_arm_reaches_and_holds_the_commanded_pose(sims, case: str, view: str) -> None:
    sim = sims[case]
    q = sim.start_positions() if view == "start" else sim.desired_positions()
    X_goal = (sim.scenario.X_WF_start() if view == "start" else sim.scenario.X_WF_desired()).GetAsMatrix4()
    _, context = run_with_command(sim, q, np.zeros(6), [1.0])
    assert context.get_time() == pytest.approx(1.0)
    err_m, err_rad = pose_errors(sim.diagram.GetOutputPort("X_WF").Eval(context).GetAsMatrix4(), X_goal)
    assert err_m < 1e-5 and err_rad < 1e-4
    # The camera is where the scenario says it is at that view.
    X_WC_goal = (sim.scenario.X_WC_start() if view == "start" else sim.scenario.X_WC_desired()).GetAsMatrix4()
    err_m, err_rad = pose_errors(sim.diagram.GetOutputPort("X_WC").Eval(context).GetAsMatrix4(), X_WC_goal)
    assert err_m < 1e-5 and err_rad < 1e-4


def test_constant_velocity_command_moves_the_joints_by_v_t(sim) -> None:
    q0 = sim.desired_positions()
    v = np.array([0.05, -0.04, 0.03, 0.06, -0.05, 0.08])
    (x_early, x_late), _ = run_with_command(sim, q0, v, [0.3, 1.0])
    # From rest the desired speed ramps up, all joints together, over command_ramp_s or the
    # time the fastest joint needs at the acceleration limit, whichever is longer, so the
    # arm is v * ramp / 2 behind v t once at speed; the desired acceleration is fed forward
    # to the inverse dynamics, so the arm itself follows the desired trajectory to a few
    # microradians (1 ms plant steps).
    config = sim.scenario.simulation
    ramp = max(config.command_ramp_s, np.max(np.abs(v)) / config.acceleration_limit)
    assert config.command_ramp_s < ramp  # the acceleration limit sets it here (8 ms)
    for t, x in ((0.3, x_early), (1.0, x_late)):
        np.testing.assert_allclose(x[:6], q0 + v * (t - ramp / 2), rtol=0, atol=3e-5)
    np.testing.assert_allclose(x_late[6:], v, atol=1e-6)


def test_commands_are_scaled_to_the_speed_limits_and_reached_within_the_acceleration_limit(sim) -> None:
    q0 = sim.desired_positions()
    _, _, v_limit = sim.joint_limits()
    v = np.array([10.0, 0.0, 0.0, 0.0, 0.0, -10.0])
    ((x_mid, x), _) = run_with_command(sim, q0, v, [0.1, 0.5])
    assert v_limit[0] == pytest.approx(np.radians(120.0), rel=1e-4)
    # Scaled down as a whole (joint 1 is the most over its limit, 120 deg/s) to 97 % of the
    # limits (the tracking's room), both joints reaching their speeds together at the
    # acceleration limit: the ramp lasts 0.97 x 2.09 / 10 = 0.20 s, half of it lost in position.
    fraction, a_limit = sim.scenario.simulation.speed_limit_fraction, sim.scenario.simulation.acceleration_limit
    held = v / np.max(np.abs(v) / v_limit) * fraction
    ramp = np.max(np.abs(held)) / a_limit
    np.testing.assert_allclose(x[:6] - q0, held * (0.5 - ramp / 2), rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(x[6:], held, rtol=5e-3, atol=3e-5)  # the light wrist 3: within 0.4 %
    # On the ramp the arm follows the ramp: its acceleration is fed forward (a PD alone
    # would lag by a / kp = 0.025 rad here; measured 0.4 mrad on the shoulder, 3.7 on the
    # light wrist 3).
    np.testing.assert_allclose(x_mid[:6] - q0, held * 0.1**2 / (2 * ramp), rtol=0, atol=5e-3)


@pytest.mark.parametrize("scenario_name", ["case1", pytest.param("case2_iiwa7", marks=pytest.mark.slow)])
def test_a_bang_bang_command_keeps_the_measured_speeds_and_torques_within_the_arm_limits(scenario_name) -> None:
    """The worst a servo can ask: every joint at full speed one way then the other, then
    reversed at every control tick.
    Measured every millisecond on the MultibodyPlant, on the UR10e and the 7-DOF iiwa: no
    joint faster than its limit (measured: 0.985 and 0.987 of it), no actuator beyond its
    effort limit. (Before the
    desired trajectory was ramped and its acceleration fed forward, a classical IBUVS
    failure drove the elbow to 2.1x its speed limit.)"""
    sim = build_simulation(load_scenario(scenario_name))  # its own: the Diagram below takes it
    _, _, v_limit = sim.joint_limits()
    period = sim.integrator.period_s
    ticks = np.arange(0.0, 2.0, period)
    signs = np.where(ticks < 0.6, 1.0, -1.0)  # 0.6 s each way, then every tick
    signs[ticks >= 1.2] = np.where(np.arange(np.sum(ticks >= 1.2)) % 2 == 0, 1.0, -1.0)
    commands = np.outer(signs, v_limit * 1.5)  # beyond the limits: scaled down
    builder = DiagramBuilder()
    station = builder.AddSystem(sim.diagram)
    # Held like the servo's ZeroOrderHold: the value computed at a tick acts after it.
    source = builder.AddSystem(TrajectorySource(PiecewisePolynomial.ZeroOrderHold(
        np.append(ticks, ticks[-1] + period) + 1e-9, np.vstack([commands, commands[-1:]]).T)))
    builder.Connect(source.get_output_port(), station.GetInputPort("joint_velocity_command"))
    state_log = LogVectorOutput(station.GetOutputPort("joint_state"), builder, 1e-3)
    controller = sim.diagram.GetSubsystemByName("inverse_dynamics_controller")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    sim.set_arm_positions(context, sim.desired_positions())
    torque = []
    for t in np.arange(1e-3, ticks[-1] + period, 1e-3):
        simulator.AdvanceTo(t)
        torque.append(controller.GetOutputPort("generalized_force").Eval(controller.GetMyContextFromRoot(context)))
    v = state_log.FindLog(context).data()[sim.num_joints:].T
    assert np.max(np.abs(v) / v_limit) <= 1.0
    assert np.max(np.abs(v[:, 0])) >= 0.99 * sim.scenario.simulation.speed_limit_fraction * v_limit[0]  # full speed
    effort = np.array([sim.plant.get_joint_actuator(i).effort_limit() for i in sim.plant.GetJointActuatorIndices()])
    assert np.all(np.max(np.abs(torque), axis=0) <= effort)


def test_joints_stop_at_their_position_limits(sim) -> None:
    lower, upper, _ = sim.joint_limits()
    q0 = sim.desired_positions().copy()
    q0[2] = lower[2] + np.radians(10.0)  # the elbow, limited to +-180 deg
    v = np.zeros(6)
    v[2] = -1.0  # would pass the limit after 0.17 s
    (x_mid, x_end), context = run_with_command(sim, q0, v, [0.6, 1.2])
    np.testing.assert_allclose(x_end[2], lower[2], atol=1e-4)
    assert abs(x_end[8]) < 1e-3 and x_mid[2] >= lower[2] - 1e-3
    np.testing.assert_allclose(np.delete(x_end[:6], 2), np.delete(q0, 2), atol=1e-6)
    desired_state = sim.integrator.get_desired_state_output_port().Eval(sim.integrator.GetMyContextFromRoot(context))
    # It braked for the limit (at the acceleration limit) and came to rest on it.
    assert desired_state[2] == pytest.approx(lower[2], abs=1e-6) and abs(desired_state[8]) < 1e-6


def test_X_WC_is_X_WF_times_X_FC_and_X_WF_is_the_dh_chain(sim) -> None:
    he = sim.scenario.hand_eye
    X_FC = rpy_pose(he.xyz_m, he.rpy_deg)
    context = sim.diagram.CreateDefaultContext()
    rng = np.random.default_rng(11)
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 6)
        sim.set_arm_positions(context, q)
        X_WF = sim.diagram.GetOutputPort("X_WF").Eval(context).GetAsMatrix4()
        X_WC = sim.diagram.GetOutputPort("X_WC").Eval(context).GetAsMatrix4()
        np.testing.assert_allclose(X_WF, dh_tool_pose(q), atol=1e-9)
        np.testing.assert_allclose(X_WC, X_WF @ X_FC, atol=1e-12)


def test_a_custom_scenario_is_rendered_with_its_own_camera_and_mount(tmp_path: Path) -> None:
    # Every public camera and mount key changed: the image must follow them exactly.
    path = tmp_path / "custom.yaml"
    path.write_text(
        textwrap.dedent(
            """\
            camera: {width: 800, height: 600, focal_px: [420.0, 410.0], principal_px: [395.5, 310.25]}
            hand_eye: {xyz_m: [0.05, -0.03, -0.08], rpy_deg: [5.0, -4.0, 20.0]}
            initial_offset: {xyz_mm: [-120.0, 60.0, 40.0], rotvec_deg: [8.0, -6.0, 25.0]}
            desired_camera: {xyz_m: [0.5559, -0.3088, 1.05], rpy_deg: [180.0, 0.0, 0.0]}
            target: {pose: {xyz_m: [0.40, 0.35, -0.55], rpy_deg: [0.0, 0.0, 180.0]}}
            """
        )
    )
    scenario = load_scenario(path)
    sim = build_simulation(scenario)
    context = sim.diagram.CreateDefaultContext()
    X_WT = rpy_pose([0.40, 0.35, -0.55], [0.0, 0.0, 180.0])
    X_FC = rpy_pose([0.05, -0.03, -0.08], [5.0, -4.0, 20.0])
    X_F1F0 = np.eye(4)
    X_F1F0[:3, :3] = Rotation.from_rotvec([8.0, -6.0, 25.0], degrees=True).as_matrix()
    X_F1F0[:3, 3] = [-0.120, 0.060, 0.040]
    X_WC1 = X_WT @ rpy_pose([0.5559, -0.3088, 1.05], [180.0, 0.0, 0.0])
    extractor = FeatureExtractor(sim.target.appearance(), (800, 600))
    for q, X_WC in (
        (sim.desired_positions(), X_WC1),
        (sim.start_positions(), X_WC1 @ np.linalg.inv(X_FC) @ X_F1F0 @ X_FC),
    ):
        sim.set_arm_positions(context, q)
        image = np.asarray(sim.diagram.GetOutputPort("color_image").Eval(context).data)
        assert image.shape == (600, 800, 4)
        truth = pinhole(scenario, X_WC, sim.target.plane_points_T() @ X_WT[:3, :3].T + X_WT[:3, 3])
        features = extractor.detect(image)
        assert features.point_valid.all()
        err = np.linalg.norm(features.points - truth, axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.3 and err.max() < 1.0


def test_the_benchmark_script_runs(tmp_path: Path, capsys) -> None:
    import json

    from uvs.bench_simulation import main as bench_main

    out = tmp_path / "bench.json"
    assert bench_main(["--frames", "2", "--seconds", "0.1", "--supersampling", "1", "--full-loop", "none",
                       "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "real-time factor" in printed and "bare plant + IDC" in printed
    figures = json.loads(out.read_text())
    assert figures["render"][0]["valid_features_min"] == figures["render"][0]["features"]
    assert [loop["frames"] for loop in figures["loops"]] == [0, 3]  # 20 Hz over 0.1 s: t = 0, 0.05, 0.1
