"""FeatureDetector in a user's scene: RenderEngineVtk with all its defaults.

The target alone, welded in the world, rendered by
``MakeRenderEngineVtk(RenderEngineVtkParams())``: the default light and the
default pale-blue clear colour (204, 229, 255), whose hue is within the hue
tolerance of mark dot_5's, so it touches every border in that mark's hue. A
ColorRenderCamera of an RgbdSensor in the world, 640x480, no supersampling,
sees the target from 1.0-1.2 m, straight down and tilted, off centre.

Truth is independent of the code under test: the 3-D mark centres and edge end
points of the SDF (TargetModel) at the known camera poses, through the pinhole
model of tests/synthetic.py (Drake's camera: +z forward, +x right, +y down;
pixel (i, j) covers [i, i+1) x [j, j+1), so u = fx x / z + cx).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

import synthetic as syn
from test_feature_detector import match_edges
from test_simulation import chroma_hue
from uvs.models import model_path
from uvs.models.target_model import TargetModel, load_target_model
from uvs.systems.feature_detector import DetectorConfig, FeatureExtractor

SIZE = (640, 480)
FX = FY = 280.0
CX, CY = 320.0, 240.0
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


def tilted(aim: list[float], distance: float, tilt_deg: float, azimuth_deg: float, roll: float) -> syn.Pose:
    """Camera ``distance`` from ``aim`` on the plate, its axis ``tilt_deg`` off the plate normal."""
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    eye = np.asarray(aim) + distance * np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    return syn.look_at(eye, np.asarray(aim, dtype=float), roll)


# Camera poses in the world (= target frame T: the plate's top face is z = 0).
POSES = {
    "straight down": syn.look_at(np.array([0.05, -0.04, 1.1]), np.array([0.05, -0.04, 0.0]), 0.0),
    "straight down, rolled, 1.0 m": syn.look_at(np.array([-0.12, 0.08, 1.0]), np.array([-0.12, 0.08, 0.0]), 0.5),
    "tilted 20 deg": tilted([0.03, -0.02, 0.0], 1.1, 20.0, 30.0, 0.2),
    "tilted 30 deg, 1.2 m": tilted([-0.04, 0.05, 0.0], 1.2, 30.0, 200.0, -0.3),
}


@pytest.fixture(scope="module")
def target() -> TargetModel:
    return load_target_model("target.sdf")


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    """One render per pose: one RgbdSensor per pose in one Diagram."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    scene_graph.AddRenderer("default_vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    (instance,) = Parser(plant).AddModels(str(model_path("target.sdf")))
    plant.WeldFrames(plant.world_frame(), plant.GetBodyByName("target", instance).body_frame())
    plant.Finalize()
    core = RenderCameraCore(
        "default_vtk", CameraInfo(*SIZE, FX, FY, CX, CY), ClippingRange(0.05, 10.0), RigidTransform()
    )
    for name, X_WC in POSES.items():
        sensor = builder.AddSystem(
            RgbdSensor(
                scene_graph.world_frame_id(),
                RigidTransform(RotationMatrix(X_WC.R), X_WC.p),
                ColorRenderCamera(core, False),
                DepthRenderCamera(core, DepthRange(0.06, 9.0)),
            )
        )
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        builder.ExportOutput(sensor.color_image_output_port(), name)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return {name: np.asarray(diagram.GetOutputPort(name).Eval(context).data).copy() for name in POSES}


def test_the_default_background_shares_a_mark_hue(images, target) -> None:
    # The premise: the clear colour passes the chroma gate within dot_5's hue tolerance.
    config = DetectorConfig()
    corner = images["straight down"][0, 0, :3]
    assert corner.tolist() == [204, 229, 255]
    chroma, hue = chroma_hue(corner / 255.0)
    _, mark_hue = chroma_hue(target.plane_marks[5].rgba[:3])
    gap = np.degrees(abs(np.angle(np.exp(1j * (hue - mark_hue)))))
    assert chroma > config.min_chroma and gap < config.hue_tolerance_deg


def test_every_plane_mark_is_found_at_the_true_projection(images, target) -> None:
    extractor = FeatureExtractor(target.appearance(), SIZE)
    errors = []
    for name, X_WC in POSES.items():
        truth, depth = syn.project(K, X_WC, target.plane_points_T())
        assert depth.min() > 0.9 and truth.min() > 50.0 and (SIZE - truth).min() > 50.0, name
        f = extractor.detect(images[name])
        assert f.point_valid.all(), (name, np.flatnonzero(~f.point_valid).tolist())
        errors.append(np.linalg.norm(f.points - truth, axis=1))
    err = np.array(errors)
    rms, worst = float(np.sqrt(np.mean(err**2))), float(err.max())
    print(f"\ndefault VTK scene, {len(POSES)} views: point error RMS {rms:.3f} px, max {worst:.3f} px")
    assert rms <= 0.3 and worst <= 1.0


def test_edges_of_every_direction_are_found_on_the_projected_bar_axes(images, target) -> None:
    extractor = FeatureExtractor(target.appearance(), SIZE)
    directions = target.segment_directions()
    perps = []
    for name, X_WC in POSES.items():
        ends, _ = syn.project(K, X_WC, target.edge_endpoints_T().reshape(-1, 3))
        f = extractor.detect(images[name])
        truth = SimpleNamespace(segments=ends.reshape(-1, 2, 2), directions=directions)
        perps.extend(perp for _, _, perp, _ in match_edges(f, truth))
        if name == "straight down":
            assert f.segment_valid.all(), np.flatnonzero(~f.segment_valid).tolist()
    print(f"\ndefault VTK scene: {len(perps)} edges found, true axis end points off the detected line "
          f"max {max(perps):.3f} px")
    assert max(perps) <= 1.0
