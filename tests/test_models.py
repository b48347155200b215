"""The model files obey their rules, checked against independent ground truth.

* The arm: forward kinematics equals the UR10e DH product (the published
  parameters, typed in here, not read from the URDF), the tool frame is 0.10 m
  along the flange z, limits / masses / inertias are physical.
* The target: what the renderer loads (SceneGraph's geometry from the SDF)
  has >= 6 distinct plane marks on z = 0, >= 6 well-spread edge directions with
  >= 2 parallel edges each, and colours the detector can tell apart; and
  ``load_target_model`` reports exactly that geometry.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from pydrake.geometry import Cylinder, Role
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

from uvs.models import model_path
from uvs.models.target_model import load_target_model
from uvs.systems.feature_detector import DetectorConfig

# Universal Robots' published UR10e DH parameters (standard DH, theta offsets 0).
UR10E_D = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
UR10E_A = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
UR10E_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
TOOL_OFFSET_M = 0.10
# UR10e datasheet joint speeds: base and shoulder 120 deg/s, the others 180 deg/s.
UR10E_SPEED_LIMITS = np.radians([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]

# Opponent colour plane (grey has no chroma in it), defined here independently.
_O1 = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
_O2 = np.array([1.0, 1.0, -2.0]) / np.sqrt(6.0)


def dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_flange(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for i in range(6):
        T = T @ dh(q[i], UR10E_D[i], UR10E_A[i], UR10E_ALPHA[i])
    return T


def chroma_hue(rgb) -> tuple[float, float]:
    rgb = np.asarray(rgb[:3], dtype=float)
    o = np.array([_O1 @ rgb, _O2 @ rgb])
    return float(np.linalg.norm(o)), float(np.arctan2(o[1], o[0]))


@pytest.fixture(scope="module")
def arm() -> tuple[MultibodyPlant, object]:
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(model_path("ur10e.urdf")))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link"))
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


# ---------------------------------------------------------------------------- arm


def test_arm_has_six_revolute_actuated_joints_in_dh_order(arm) -> None:
    plant, _ = arm
    assert plant.num_positions() == 6 and plant.num_velocities() == 6 and plant.num_actuators() == 6
    for i, name in enumerate(JOINTS):
        joint = plant.GetJointByName(name)
        assert joint.type_name() == "revolute"
        assert joint.position_start() == i


def test_forward_kinematics_is_the_ur10e_dh_product(arm) -> None:
    plant, context = arm
    rng = np.random.default_rng(7)
    flange = plant.GetFrameByName("wrist_3_link")
    tool = plant.GetFrameByName("tool")
    for _ in range(25):
        q = rng.uniform(-np.pi, np.pi, 6)
        plant.SetPositions(context, q)
        T_flange = dh_flange(q)
        T_tool = T_flange.copy()
        T_tool[:3, 3] += TOOL_OFFSET_M * T_flange[:3, 2]
        np.testing.assert_allclose(flange.CalcPoseInWorld(context).GetAsMatrix4(), T_flange, rtol=0, atol=1e-9)
        np.testing.assert_allclose(tool.CalcPoseInWorld(context).GetAsMatrix4(), T_tool, rtol=0, atol=1e-9)


def test_tool_frame_is_ten_cm_along_the_flange_z(arm) -> None:
    plant, context = arm
    plant.SetPositions(context, np.random.default_rng(3).uniform(-np.pi, np.pi, 6))
    X_flange_tool = plant.CalcRelativeTransform(
        context, plant.GetFrameByName("wrist_3_link"), plant.GetFrameByName("tool")
    )
    np.testing.assert_allclose(X_flange_tool.translation(), [0.0, 0.0, TOOL_OFFSET_M], atol=1e-12)
    np.testing.assert_allclose(X_flange_tool.rotation().matrix(), np.eye(3), atol=1e-12)


def test_reach_is_that_of_a_ur10e(arm) -> None:
    plant, context = arm
    # Fully stretched (shoulder lift 0, elbow 0): the flange is a2 + a3 out along x.
    plant.SetPositions(context, np.zeros(6))
    p = plant.GetFrameByName("wrist_3_link").CalcPoseInWorld(context).translation()
    assert abs(np.hypot(p[0], p[1]) - np.hypot(0.6127 + 0.57155 + 0.11655, 0.17415)) < 0.12
    assert np.linalg.norm(p) > 1.2


def test_joint_limits_are_sane(arm) -> None:
    plant, _ = arm
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    assert np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))
    assert np.all(lower < 0.0) and np.all(upper > 0.0)
    assert np.all(upper - lower >= np.pi) and np.all(upper - lower <= 4 * np.pi + 1e-9)
    v = plant.GetVelocityUpperLimits()
    np.testing.assert_allclose(plant.GetVelocityLowerLimits(), -v)
    np.testing.assert_allclose(v, UR10E_SPEED_LIMITS, rtol=1e-4)
    effort = plant.GetEffortUpperLimits()
    assert np.all(effort > 10.0) and np.all(effort < 1000.0)


def test_masses_and_inertias_are_physical(arm) -> None:
    plant, _ = arm
    total = 0.0
    links = ["shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link", "tool"]
    for name in links:
        body = plant.GetBodyByName(name)
        mass = body.default_mass()
        assert mass > 0.0, name
        total += mass
        inertia = body.default_spatial_inertia()
        assert inertia.IsPhysicallyValid(), name
        # About the centre of mass: symmetric, positive definite, triangle inequality.
        I = body.default_rotational_inertia().CopyToFullMatrix3()
        np.testing.assert_allclose(I, I.T, atol=1e-15)
        moments = np.linalg.eigvalsh(I)
        assert moments.min() > 0.0, name
        assert moments[0] + moments[1] >= moments[2] * (1 - 1e-9), name
    # UR10e datasheet: 33.5 kg.
    assert 25.0 < total + plant.GetBodyByName("base_link").default_mass() < 40.0


# ------------------------------------------------------------------------- target


@pytest.fixture(scope="module")
def rendered_target() -> dict[str, tuple]:
    """name -> (shape, X_TG as 4x4, rgba) of the target's visuals as SceneGraph loads them."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    (model,) = Parser(plant).AddModels(str(model_path("target.sdf")))
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    body = plant.GetBodyByName("target", model)
    frame_id = plant.GetBodyFrameIdOrThrow(body.index())
    out = {}
    for gid in inspector.GetGeometries(frame_id, Role.kIllustration):
        name = inspector.GetName(gid).split("::")[-1]
        rgba = inspector.GetIllustrationProperties(gid).GetProperty("phong", "diffuse")
        out[name] = (
            inspector.GetShape(gid),
            inspector.GetPoseInFrame(gid).GetAsMatrix4(),
            np.array([rgba.r(), rgba.g(), rgba.b(), rgba.a()]),
        )
    return out


def marks(rendered: dict, prefix: str) -> dict:
    return {k: v for k, v in rendered.items() if k.startswith(prefix)}


def test_target_has_at_least_six_distinct_plane_marks_on_z0(rendered_target) -> None:
    dots = marks(rendered_target, "dot_")
    assert len(dots) >= 6
    centres, radii = [], []
    for name, (shape, X, _) in dots.items():
        assert isinstance(shape, Cylinder), name
        # A thin disc lying on the plate: axis along T's z, bottom face on z = 0.
        np.testing.assert_allclose(X[:3, 2], [0.0, 0.0, 1.0], atol=1e-12, err_msg=name)
        assert shape.length() <= 0.002, name
        assert abs(X[2, 3] - shape.length() / 2) < 1e-9, name
        centres.append(X[:3, 3])
        radii.append(shape.radius())
    centres = np.array(centres)
    assert np.ptp(centres[:, 2]) < 1e-12  # one plane
    # Distinct: no two discs overlap (a gap of at least 1 cm between rims).
    for i, j in itertools.combinations(range(len(centres)), 2):
        assert np.linalg.norm(centres[i, :2] - centres[j, :2]) > 2.0 * max(radii) + 0.01, (i, j)
    # Well conditioned for a homography: no three marks close to collinear.
    for i, j, k in itertools.combinations(range(len(centres)), 3):
        (x1, y1), (x2, y2) = centres[j, :2] - centres[i, :2], centres[k, :2] - centres[i, :2]
        area = 0.5 * abs(x1 * y2 - x2 * y1)
        assert area > 1e-4, (i, j, k)  # m^2; a 2 cm x 1 cm triangle


def test_target_edge_rig_has_six_parallel_pairs_no_three_coplanar(rendered_target) -> None:
    edges = marks(rendered_target, "edge_")
    by_direction: dict[int, list] = {}
    for name, (shape, X, _) in edges.items():
        assert isinstance(shape, Cylinder), name
        by_direction.setdefault(int(name.split("_")[1]), []).append((name, X, shape))
    assert len(by_direction) >= 6
    unit = []
    for k, members in by_direction.items():
        assert len(members) >= 2, k
        axes = [X[:3, 2] for _, X, _ in members]
        for a in axes[1:]:
            assert np.linalg.norm(np.cross(axes[0], a)) < 1e-9, k
        # The edges of one direction are distinct lines (else no vanishing point).
        p0 = members[0][1][:3, 3]
        for _, X, _ in members[1:]:
            assert np.linalg.norm(np.cross(X[:3, 3] - p0, axes[0])) > 0.05, k
        # The bars stand above the plate: the lowest rim point is on or above z = 0.
        for name, X, shape in members:
            half = shape.length() / 2 * abs(X[2, 2]) + shape.radius() * np.sqrt(max(0.0, 1 - X[2, 2] ** 2))
            assert X[2, 3] - half > -1e-5, name
        unit.append(axes[0])
    dets = [abs(np.linalg.det(np.array(t))) for t in itertools.combinations(unit, 3)]
    assert min(dets) >= 0.1


def test_edges_stay_clear_of_the_plane_marks(rendered_target) -> None:
    # Seen from above no bar covers a disc, so the marks are not occluded near the desired view.
    dots = marks(rendered_target, "dot_")
    for name, (shape, X, _) in marks(rendered_target, "edge_").items():
        a, b = X[:3, 3] - X[:3, 2] * shape.length() / 2, X[:3, 3] + X[:3, 2] * shape.length() / 2
        for dot_name, (dot_shape, Xd, _) in dots.items():
            c = Xd[:2, 3]
            t = np.clip((c - a[:2]) @ (b - a)[:2] / ((b - a)[:2] @ (b - a)[:2]), 0.0, 1.0)
            gap = np.linalg.norm(a[:2] + t * (b - a)[:2] - c)
            assert gap > dot_shape.radius() + shape.radius() + 0.01, (name, dot_name)


def test_mark_colours_are_saturated_and_hues_well_separated(rendered_target) -> None:
    config = DetectorConfig()
    classes: dict[tuple, list[str]] = {}
    for name, (_, _, rgba) in {**marks(rendered_target, "dot_"), **marks(rendered_target, "edge_")}.items():
        chroma, _ = chroma_hue(rgba)
        assert chroma > 3.0 * config.min_chroma, name
        assert rgba[3] == 1.0, name
        classes.setdefault(tuple(np.round(rgba[:3], 4)), []).append(name)
    # One colour per point mark; the edges of one direction share one colour.
    for members in classes.values():
        kinds = {m.split("_")[0] for m in members}
        if kinds == {"dot"}:
            assert len(members) == 1, members
        else:
            assert kinds == {"edge"} and len({m.split("_")[1] for m in members}) == 1, members
    hues = [chroma_hue(np.array(rgb))[1] for rgb in classes]
    for h1, h2 in itertools.combinations(hues, 2):
        gap = abs(np.angle(np.exp(1j * (h1 - h2))))
        assert np.degrees(gap) > 2.0 * config.hue_tolerance_deg


def test_everything_else_in_the_scene_models_is_grey(rendered_target) -> None:
    # The detector finds marks by colour: the plate and the arm must carry none.
    config = DetectorConfig()
    plate = {k: v for k, v in rendered_target.items() if not k.startswith(("dot_", "edge_"))}
    assert plate
    for name, (_, _, rgba) in plate.items():
        assert chroma_hue(rgba)[0] < config.min_chroma / 4, name
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
    Parser(plant).AddModels(str(model_path("ur10e.urdf")))
    plant.Finalize()
    inspector = scene_graph.model_inspector()
    for gid in inspector.GetAllGeometryIds(Role.kIllustration):
        rgba = inspector.GetIllustrationProperties(gid).GetProperty("phong", "diffuse")
        assert chroma_hue([rgba.r(), rgba.g(), rgba.b()])[0] < config.min_chroma / 4, inspector.GetName(gid)


def test_load_target_model_reports_the_rendered_geometry(rendered_target) -> None:
    model = load_target_model()
    dots = marks(rendered_target, "dot_")
    edges = marks(rendered_target, "edge_")
    assert [m.name for m in model.plane_marks] == [f"dot_{i}" for i in range(len(dots))]
    for m in model.plane_marks:
        shape, X, rgba = dots[m.name]
        np.testing.assert_allclose(m.p_TM, X[:3, 3], atol=1e-12)
        assert m.radius_m == pytest.approx(shape.radius())
        np.testing.assert_allclose(m.rgba, rgba, atol=1e-6)
    assert len(model.edge_marks) == len(edges)
    for e in model.edge_marks:
        shape, X, rgba = edges[e.name]
        half = X[:3, 2] * shape.length() / 2
        # The axis end points (either order).
        ends = np.array([e.p_TA, e.p_TB])
        truth = np.array([X[:3, 3] - half, X[:3, 3] + half])
        err = min(np.abs(ends - truth).max(), np.abs(ends[::-1] - truth).max())
        assert err < 1e-12, e.name
        assert e.direction_index == int(e.name.split("_")[1]) and e.edge_index == int(e.name.split("_")[2])
        np.testing.assert_allclose(e.rgba, rgba, atol=1e-6)
    assert model.num_directions == len({n.split("_")[1] for n in edges})
    # The detector's view carries identities and colours only.
    appearance = model.appearance()
    assert len(appearance) == len(dots) + len(edges)
    assert all(not hasattr(a, "p_TM") and not hasattr(a, "p_TA") for a in appearance)
