"""The 7-DOF arm model (models/iiwa7.urdf) obeys the published KUKA LBR iiwa 7 R800 data.

Ground truth is typed in here, not read from the URDF:

* kinematics: KUKA's dimensions d_bs = 0.340, d_se = 0.400, d_ew = 0.400,
  d_wf = 0.126 m in the classic S-R-S DH table (standard DH, a = 0, theta offsets
  0), computed with numpy; the tool frame ``tcp`` is 0.10 m along the flange z;
* the datasheet's joint ranges, joint speeds and torques;
* physics: positive definite mass matrix, gravity torques the motors can hold;
* looks: primitive grey shapes only, so the detector never takes the arm for a mark.
"""

from __future__ import annotations

from xml.etree import ElementTree

import numpy as np
import pytest
from pydrake.geometry import Role
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

from uvs.models import model_path
from uvs.systems.feature_detector import DetectorConfig

MODEL = "iiwa7.urdf"
BASE, FLANGE, TOOL = "iiwa_link_0", "iiwa_link_ee", "tcp"
JOINTS = [f"iiwa_joint_{i}" for i in range(1, 8)]
LINKS = [f"iiwa_link_{i}" for i in range(0, 8)]

# KUKA LBR iiwa 7 R800: base-shoulder, shoulder-elbow, elbow-wrist, wrist-flange (m).
D_BS, D_SE, D_EW, D_WF = 0.340, 0.400, 0.400, 0.126
IIWA_D = np.array([D_BS, 0.0, D_SE, 0.0, D_EW, 0.0, D_WF])
IIWA_ALPHA = np.array([-np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
TOOL_OFFSET_M = 0.10
# Datasheet: axis ranges, max speeds (rated payload 7 kg) and max torques.
IIWA_LIMITS = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
IIWA_SPEED_LIMITS = np.radians([98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0])
IIWA_TORQUES = np.array([176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0])
IIWA_MASS_KG = 23.9

# Opponent colour plane (grey has no chroma in it), defined here independently.
_O1 = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
_O2 = np.array([1.0, 1.0, -2.0]) / np.sqrt(6.0)


def dh(theta: float, d: float, alpha: float) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Rx(alpha) (a = 0 on this arm)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, 0.0],
            [st, ct * ca, -ct * sa, 0.0],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """DH frames 0..7 in the base frame; frame 7 is the flange (z out of it)."""
    frames = [np.eye(4)]
    for i in range(7):
        frames.append(frames[-1] @ dh(q[i], IIWA_D[i], IIWA_ALPHA[i]))
    return frames


def dh_tool(q: np.ndarray) -> np.ndarray:
    T = dh_frames(q)[-1].copy()
    T[:3, 3] += TOOL_OFFSET_M * T[:3, 2]
    return T


def random_configurations(count: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-IIWA_LIMITS, IIWA_LIMITS, (count, 7))


def rotation_angle(R: np.ndarray) -> float:
    """The angle of a rotation matrix (atan2 form: accurate near zero, unlike arccos)."""
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.arctan2(s, (np.trace(R) - 1.0) / 2.0))


@pytest.fixture(scope="module")
def arm() -> tuple[MultibodyPlant, object]:
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(model_path(MODEL)))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(BASE))
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


def test_arm_has_seven_revolute_actuated_joints_in_order(arm) -> None:
    plant, _ = arm
    assert plant.num_positions() == 7 and plant.num_velocities() == 7 and plant.num_actuators() == 7
    for i, name in enumerate(JOINTS):
        joint = plant.GetJointByName(name)
        assert joint.type_name() == "revolute"
        assert joint.position_start() == i
        assert plant.GetJointActuatorByName(f"{name}_motor").joint().index() == joint.index()


def test_frame_names_are_the_iiwa_ones_not_the_ur10e_ones(arm) -> None:
    plant, _ = arm
    for name in [*LINKS, FLANGE, TOOL]:
        assert plant.HasBodyNamed(name), name
    for ur_name in ["base_link", "tool", "wrist_3_link", "shoulder_link"]:
        assert not plant.HasFrameNamed(ur_name), ur_name


def test_joint_limits_speeds_and_torques_are_the_published_ones(arm) -> None:
    plant, _ = arm
    np.testing.assert_allclose(plant.GetPositionUpperLimits(), IIWA_LIMITS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(plant.GetPositionLowerLimits(), -IIWA_LIMITS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(plant.GetVelocityUpperLimits(), IIWA_SPEED_LIMITS, rtol=1e-6)
    np.testing.assert_allclose(plant.GetVelocityLowerLimits(), -IIWA_SPEED_LIMITS, rtol=1e-6)
    np.testing.assert_allclose(plant.GetEffortUpperLimits(), IIWA_TORQUES, rtol=1e-9)
    for name in JOINTS:
        assert plant.GetJointByName(name).default_damping() > 0.0, name


def test_joint_axes_are_those_of_the_dh_table(arm) -> None:
    # Joint i turns about DH z_{i-1}, a line through DH origin o_{i-1}.
    plant, context = arm
    for q in random_configurations(10, seed=11):
        plant.SetPositions(context, q)
        frames = dh_frames(q)
        for i, name in enumerate(JOINTS):
            joint = plant.GetJointByName(name)
            X_WJ = joint.frame_on_child().CalcPoseInWorld(context)
            axis_W = X_WJ.rotation().multiply(joint.revolute_axis())
            z_dh, o_dh = frames[i][:3, 2], frames[i][:3, 3]
            np.testing.assert_allclose(axis_W, z_dh, rtol=0, atol=1e-12, err_msg=name)
            offset = X_WJ.translation() - o_dh
            np.testing.assert_allclose(offset - (offset @ z_dh) * z_dh, 0.0, rtol=0, atol=1e-12, err_msg=name)


def test_forward_kinematics_is_the_published_dh_product(arm) -> None:
    plant, context = arm
    flange, tool = plant.GetFrameByName(FLANGE), plant.GetFrameByName(TOOL)
    for q in random_configurations(50, seed=7):
        plant.SetPositions(context, q)
        for frame, T in [(flange, dh_frames(q)[-1]), (tool, dh_tool(q))]:
            X = frame.CalcPoseInWorld(context).GetAsMatrix4()
            assert np.linalg.norm(X[:3, 3] - T[:3, 3]) <= 1e-9, frame.name()
            assert rotation_angle(X[:3, :3].T @ T[:3, :3]) <= 1e-9, frame.name()


def test_tool_frame_is_ten_cm_along_the_flange_z(arm) -> None:
    plant, context = arm
    plant.SetPositions(context, random_configurations(1, seed=3)[0])
    X = plant.CalcRelativeTransform(context, plant.GetFrameByName(FLANGE), plant.GetFrameByName(TOOL))
    np.testing.assert_allclose(X.translation(), [0.0, 0.0, TOOL_OFFSET_M], atol=1e-12)
    np.testing.assert_allclose(X.rotation().matrix(), np.eye(3), atol=1e-12)


def test_reach_straight_up_at_zero(arm) -> None:
    plant, context = arm
    plant.SetPositions(context, np.zeros(7))
    X = plant.GetFrameByName(TOOL).CalcPoseInWorld(context)
    np.testing.assert_allclose(X.translation(), [0.0, 0.0, D_BS + D_SE + D_EW + D_WF + TOOL_OFFSET_M], atol=1e-12)
    np.testing.assert_allclose(X.rotation().matrix(), np.eye(3), atol=1e-12)
    # Stretched out sideways (joint 2 at 90 deg), the flange is d_se + d_ew + d_wf from the shoulder.
    q = np.zeros(7)
    q[1] = np.pi / 2
    plant.SetPositions(context, q)
    p = plant.GetFrameByName(FLANGE).CalcPoseInWorld(context).translation()
    np.testing.assert_allclose(p, [D_SE + D_EW + D_WF, 0.0, D_BS], atol=1e-12)


def test_masses_and_inertias_are_physical(arm) -> None:
    plant, _ = arm
    total = 0.0
    for name in [*LINKS, FLANGE, TOOL]:
        body = plant.GetBodyByName(name)
        mass = body.default_mass()
        assert mass > 0.0, name
        total += mass
        assert body.default_spatial_inertia().IsPhysicallyValid(), name
        I = body.default_rotational_inertia().CopyToFullMatrix3()
        np.testing.assert_allclose(I, I.T, atol=1e-15)
        moments = np.linalg.eigvalsh(I)
        assert moments.min() > 0.0, name
        assert moments[0] + moments[1] >= moments[2] * (1 - 1e-9), name
    # Datasheet weight of the arm (plus the 0.3 kg tool stub).
    assert abs(total - plant.GetBodyByName(TOOL).default_mass() - IIWA_MASS_KG) < 1.0


def test_mass_matrix_is_positive_definite_and_gravity_is_holdable(arm) -> None:
    plant, context = arm
    stretched = np.zeros(7)
    stretched[1] = np.pi / 2  # the worst case for the shoulder: all links horizontal
    bent = np.radians([0.0, 90.0, 0.0, -90.0, 0.0, 90.0, 0.0])
    for q in [np.zeros(7), stretched, bent, *random_configurations(10, seed=5)]:
        plant.SetPositions(context, q)
        M = plant.CalcMassMatrix(context)
        np.testing.assert_allclose(M, M.T, atol=1e-12)
        assert np.linalg.eigvalsh(M).min() > 1e-4
        tau_g = -plant.CalcGravityGeneralizedForces(context)  # torques that hold the arm still
        assert np.all(np.abs(tau_g) < 0.6 * IIWA_TORQUES), np.round(tau_g, 2)
    plant.SetPositions(context, stretched)
    # A sanity check on the mass split: the stretched arm loads the shoulder with tens of N m.
    assert 40.0 < abs(plant.CalcGravityGeneralizedForces(context)[1]) < 120.0


def test_the_arm_is_grey_primitive_geometry() -> None:
    # The detector finds marks by colour: the arm must carry none. No meshes either.
    config = DetectorConfig()
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    Parser(plant).AddModels(str(model_path(MODEL)))
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    geometries = inspector.GetAllGeometryIds(Role.kIllustration)
    assert len(geometries) >= 8
    for gid in geometries:
        assert type(inspector.GetShape(gid)).__name__ in {"Cylinder", "Sphere", "Box"}, inspector.GetName(gid)
        rgba = inspector.GetIllustrationProperties(gid).GetProperty("phong", "diffuse")
        rgb = np.array([rgba.r(), rgba.g(), rgba.b()])
        assert np.hypot(_O1 @ rgb, _O2 @ rgb) < config.min_chroma / 4, inspector.GetName(gid)
    root = ElementTree.parse(model_path(MODEL)).getroot()
    assert not root.findall(".//mesh")
    assert not any("controller_gains" in element.tag for element in root.iter())
    assert not any("package://" in value for element in root.iter() for value in element.attrib.values())
