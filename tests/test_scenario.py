"""Scenario config: built-in cases, public keys honoured exactly, errors that name the field.

Expected poses are computed here from the YAML numbers with scipy (independent of
the Drake conversions in the code under test).
"""

from __future__ import annotations

import itertools
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from uvs.cli import main as uvs_main
from uvs.diagrams.scenario import (
    BUILT_IN_SCENARIOS,
    ConfigError,
    Scenario,
    dump_scenario,
    load_scenario,
    scenario_from_mapping,
)
from uvs.models.target_model import load_target_model

# The paper's offsets as straight line (m) and geodesic (deg).
PAPER_OFFSETS = {"case1": (0.2872, 61.64), "case2": (0.4153, 103.92)}
PAPER_OFFSETS.update({f"{name}_iiwa7": value for name, value in list(PAPER_OFFSETS.items())})


def pose(xyz, rot: Rotation) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = rot.as_matrix()
    X[:3, 3] = xyz
    return X


def rpy_pose(xyz_m, rpy_deg) -> np.ndarray:
    # Drake's RollPitchYaw: R = Rz(yaw) Ry(pitch) Rx(roll), i.e. intrinsic Z-Y-X.
    roll, pitch, yaw = rpy_deg
    return pose(xyz_m, Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True))


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def write(tmp_path: Path, text: str, name: str = "scenario.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def base_mapping() -> dict:
    """Case I as plain data (a valid starting point for the error cases)."""
    return yaml.safe_load(dump_scenario(load_scenario("case1")))


def write_mapping(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ----------------------------------------------------------------- built-in cases


@pytest.mark.parametrize("name", BUILT_IN_SCENARIOS)
def test_built_in_cases_load_by_name_with_the_papers_offsets(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    X_F1F0 = scenario.X_WF_desired().inverse() @ scenario.X_WF_start()
    straight, geodesic = PAPER_OFFSETS[name]
    assert np.linalg.norm(X_F1F0.translation()) == pytest.approx(straight, abs=5e-5)
    assert np.degrees(X_F1F0.rotation().ToAngleAxis().angle()) == pytest.approx(geodesic, abs=5e-3)
    # Near the stand-off and field of view the paper's cases need (1.0-1.2 m; 640x480, f ~ 300-380 px);
    # the built-in cases use f = 280 px, a little wider, to fit a larger target (longer rig edges
    # for the vanishing points) in every view.
    assert (scenario.camera.width, scenario.camera.height) == (640, 480)
    assert 260.0 <= min(scenario.camera.focal_px) <= max(scenario.camera.focal_px) <= 380.0
    stand_off = np.linalg.norm((scenario.X_WT().inverse() @ scenario.X_WC_desired()).translation())
    assert 1.0 <= stand_off <= 1.4  # 1.15 m above the plate, seen off centre
    # A non-trivial hand-eye transform: several cm of offset and a tilt.
    assert np.linalg.norm(scenario.X_FC().translation()) > 0.05
    assert np.degrees(scenario.X_FC().rotation().ToAngleAxis().angle()) > 5.0


def test_case_offsets_follow_the_paper_reading_exactly() -> None:
    # Translation of F0's origin in F1 and R_F1F0 = exp(theta k).
    for name, (xyz_mm, rotvec_deg) in {
        "case1": ([-250.0, -100.0, 100.0], [10.0, -10.0, 60.0]),
        "case2": ([-350.0, -200.0, 100.0], [20.0, -20.0, 100.0]),
    }.items():
        X_F1F0 = load_scenario(name).initial_offset.rigid_transform()
        np.testing.assert_allclose(X_F1F0.translation(), np.array(xyz_mm) / 1000.0, atol=1e-15)
        np.testing.assert_allclose(
            X_F1F0.rotation().matrix(), Rotation.from_rotvec(rotvec_deg, degrees=True).as_matrix(), atol=1e-14
        )


def test_unknown_name_is_not_found() -> None:
    with pytest.raises(FileNotFoundError, match="case3"):
        load_scenario("case3")


# -------------------------------------------------------------- public keys honoured

CUSTOM_YAML = """\
    name: custom_all_keys
    camera:
      width: 800
      height: 600
      focal_px: [420.0, 410.0]
      principal_px: [395.5, 310.25]
    hand_eye:
      xyz_m: [0.05, -0.03, -0.08]
      rpy_deg: [5.0, -4.0, 20.0]
    initial_offset:
      xyz_mm: [-120.0, 60.0, 40.0]
      rotvec_deg: [8.0, -6.0, 25.0]
    feature_noise_px: 0.7
    seed: 12345
    desired_camera:
      xyz_m: [0.5559, -0.3088, 1.05]
      rpy_deg: [180.0, 0.0, 0.0]
    target:
      pose:
        xyz_m: [0.40, 0.35, -0.55]
        rpy_deg: [0.0, 0.0, 180.0]
"""


def test_every_public_key_is_honoured_exactly(tmp_path: Path) -> None:
    scenario = load_scenario(write(tmp_path, CUSTOM_YAML))
    np.testing.assert_array_equal(
        scenario.camera.intrinsics(), [[420.0, 0.0, 395.5], [0.0, 410.0, 310.25], [0.0, 0.0, 1.0]]
    )
    assert (scenario.camera.width, scenario.camera.height) == (800, 600)
    X_FC = rpy_pose([0.05, -0.03, -0.08], [5.0, -4.0, 20.0])
    np.testing.assert_allclose(scenario.X_FC().GetAsMatrix4(), X_FC, atol=1e-14)
    X_F1F0 = pose([-0.120, 0.060, 0.040], Rotation.from_rotvec([8.0, -6.0, 25.0], degrees=True))
    np.testing.assert_allclose(scenario.initial_offset.rigid_transform().GetAsMatrix4(), X_F1F0, atol=1e-14)
    # The chain of poses: the taught camera pose fixes C1; F follows from the mount.
    X_WT = rpy_pose([0.40, 0.35, -0.55], [0.0, 0.0, 180.0])
    X_WC1 = X_WT @ rpy_pose([0.5559, -0.3088, 1.05], [180.0, 0.0, 0.0])
    X_WF1 = X_WC1 @ np.linalg.inv(X_FC)
    np.testing.assert_allclose(scenario.X_WC_desired().GetAsMatrix4(), X_WC1, atol=1e-12)
    np.testing.assert_allclose(scenario.X_WF_desired().GetAsMatrix4(), X_WF1, atol=1e-12)
    np.testing.assert_allclose(scenario.X_WF_start().GetAsMatrix4(), X_WF1 @ X_F1F0, atol=1e-12)
    np.testing.assert_allclose(scenario.X_WC_start().GetAsMatrix4(), X_WF1 @ X_F1F0 @ X_FC, atol=1e-12)
    assert scenario.feature_noise_px == 0.7
    assert scenario.seed == 12345
    assert scenario.name == "custom_all_keys"


def test_missing_keys_take_the_defaults(tmp_path: Path) -> None:
    scenario = load_scenario(write(tmp_path, "seed: 3\n", "mine.yaml"))
    assert scenario.name == "mine"  # the file name when the YAML has none
    assert scenario.seed == 3
    assert scenario.camera == Scenario().camera


def test_one_servo_key_keeps_the_servo_defaults_of_its_section(tmp_path: Path) -> None:
    """servo.jacobian starts from the ServoConfig's estimator (method "model"), not the bare class's."""
    text = "servo:\n  jacobian:\n    broyden_gain: 0.5\n  controller:\n    gain: 0.7\n"
    servo = load_scenario(write(tmp_path, text, "one_key.yaml")).servo
    default = Scenario().servo
    assert servo.jacobian.broyden_gain == 0.5 and servo.jacobian.method == default.jacobian.method == "model"
    assert servo.controller.gain == 0.7 and servo.controller.error_filter_s == default.controller.error_filter_s > 0
    assert servo.supervisor == default.supervisor


@pytest.mark.parametrize("name", BUILT_IN_SCENARIOS)
def test_dump_and_load_round_trip(tmp_path: Path, name: str) -> None:
    scenario = load_scenario(name)
    again = load_scenario(write(tmp_path, dump_scenario(scenario), "dumped.yaml"))
    assert again == scenario


def test_round_trip_of_a_custom_scenario(tmp_path: Path) -> None:
    scenario = load_scenario(write(tmp_path, CUSTOM_YAML))
    assert load_scenario(write(tmp_path, dump_scenario(scenario), "dumped.yaml")) == scenario


# ----------------------------------------------------------------- errors name fields


def edit(data: dict, dotted: str, value) -> dict:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node.setdefault(k, {})
    node[keys[-1]] = value
    return data


@pytest.mark.parametrize(
    "dotted, value, field",
    [
        # unknown keys, top level and nested
        ("colour", "red", "colour"),
        ("camera.focl_px", [340.0, 340.0], "camera.focl_px"),
        ("initial_offset.xyz_m", [0.0, 0.0, 0.0], "initial_offset.xyz_m"),
        ("simulation.gain", 1.0, "simulation.gain"),
        # wrong types
        ("camera.width", "640", "camera.width"),
        ("camera.width", 640.5, "camera.width"),
        ("camera.height", True, "camera.height"),
        ("camera.focal_px", [340.0, 340.0, 1.0], "camera.focal_px"),
        ("camera.focal_px", "wide", "camera.focal_px"),
        ("camera.principal_px", 320.0, "camera.principal_px"),
        ("feature_noise_px", True, "feature_noise_px"),
        ("hand_eye.xyz_m", [True, 0.0, 0.0], r"hand_eye.xyz_m\[0\]"),
        ("initial_offset.rotvec_deg", [10.0, "x", 0.0], r"initial_offset.rotvec_deg\[1\]"),
        ("seed", 1.5, "seed"),
        ("seed", "0", "seed"),
        ("camera", 5, "camera"),
        ("hand_eye", [0.0, 0.0, 0.0], "hand_eye"),
        ("feature_noise_px", float("nan"), "feature_noise_px"),
        ("name", 7, "name"),
        # out of range
        ("camera.focal_px", [-340.0, 340.0], "camera.focal_px"),
        ("camera.focal_px", [340.0, 0.0], "camera.focal_px"),
        ("camera.principal_px", [700.0, 240.0], "camera.principal_px"),
        ("camera.principal_px", [320.0, -1.0], "camera.principal_px"),
        ("camera.width", 0, "camera.width"),
        ("camera.supersampling", 0, "camera.supersampling"),
        ("initial_offset.rotvec_deg", [0.0, 0.0, 180.0], "initial_offset.rotvec_deg"),
        ("initial_offset.rotvec_deg", [130.0, 130.0, 0.0], "initial_offset.rotvec_deg"),
        ("initial_offset.xyz_mm", [4000.0, 0.0, 0.0], "initial_offset.xyz_mm"),  # > twice the reach
        ("feature_noise_px", -0.1, "feature_noise_px"),
        ("seed", -1, "seed"),
        ("simulation.time_step_s", 0.0, "simulation.time_step_s"),
        ("simulation.command_ramp_s", -0.1, "simulation.command_ramp_s"),
        ("simulation.acceleration_limit", 0.0, "simulation.acceleration_limit"),
        ("simulation.acceleration_limit", float("inf"), "simulation.acceleration_limit"),
        ("simulation.speed_limit_fraction", 1.1, "simulation.speed_limit_fraction"),
        ("simulation.speed_limit_fraction", 0.0, "simulation.speed_limit_fraction"),
        ("teach_frames", 0, "teach_frames"),
        ("teach_frames", 2.5, "teach_frames"),
        ("teach_frames", 5000, "teach_frames"),
    ],
)
def test_bad_values_are_refused_naming_the_field(tmp_path: Path, dotted: str, value, field: str) -> None:
    path = write_mapping(tmp_path, edit(base_mapping(), dotted, value))
    with pytest.raises(ConfigError, match=rf"^{field}: "):
        load_scenario(path)


def test_rotation_just_below_180_deg_is_accepted_by_the_config() -> None:
    data = edit(base_mapping(), "initial_offset.rotvec_deg", [0.0, 0.0, 179.9])
    scenario = scenario_from_mapping(data)  # views are not checked here
    assert scenario.initial_offset.rotvec_deg == (0.0, 0.0, 179.9)


@pytest.mark.parametrize("text", ["- 1\n- 2\n", "42\n", "just a string\n"])
def test_a_non_mapping_yaml_is_refused(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_scenario(write(tmp_path, text))


def test_scenario_from_mapping_refuses_non_mappings() -> None:
    for data in ([["seed", 1]], "seed", 3):
        with pytest.raises(ConfigError, match="expected a mapping"):
            scenario_from_mapping(data)


def test_invalid_yaml_syntax_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(write(tmp_path, "camera: [1, 2\n"))


def test_the_cli_reports_the_field_without_a_traceback(tmp_path: Path, capsys) -> None:
    path = write_mapping(tmp_path, edit(base_mapping(), "camera.focl_px", [1.0, 1.0]))
    assert uvs_main(["render", "--scenario", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "camera.focl_px: unknown key" in err and "Traceback" not in err


# ------------------------------------------------------------ views must be complete


def _rim(centre: np.ndarray, normal: np.ndarray, radius: float, count: int = 90) -> np.ndarray:
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    t = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return centre + radius * (np.outer(np.cos(t), a) + np.outer(np.sin(t), b))


def true_margins(data: dict, view: str) -> dict[str, float]:
    """Each mark's outline distance to the image border (px), from the config numbers alone."""
    cam = data["camera"]
    (fx, fy), (cx, cy) = cam["focal_px"], cam["principal_px"]
    X_WT = rpy_pose(data["target"]["pose"]["xyz_m"], data["target"]["pose"]["rpy_deg"])
    X_WC1 = X_WT @ rpy_pose(data["desired_camera"]["xyz_m"], data["desired_camera"]["rpy_deg"])
    X_FC = rpy_pose(data["hand_eye"]["xyz_m"], data["hand_eye"]["rpy_deg"])
    off = data["initial_offset"]
    X_F1F0 = pose(np.array(off["xyz_mm"]) / 1000.0, Rotation.from_rotvec(off["rotvec_deg"], degrees=True))
    X_WC = X_WC1 if view == "desired" else X_WC1 @ np.linalg.inv(X_FC) @ X_F1F0 @ X_FC
    X_CT = np.linalg.inv(X_WC) @ X_WT
    target = load_target_model()
    outlines = {m.name: _rim(m.p_TM, np.array([0.0, 0.0, 1.0]), m.radius_m) for m in target.plane_marks}
    for e in target.edge_marks:
        outlines[e.name] = np.vstack([_rim(e.p_TA, e.direction_T, e.radius_m), _rim(e.p_TB, e.direction_T, e.radius_m)])
    margins = {}
    for name, p_T in outlines.items():
        p_C = p_T @ X_CT[:3, :3].T + X_CT[:3, 3]
        if np.any(p_C[:, 2] <= 0.05):
            margins[name] = -np.inf
            continue
        u, v = fx * p_C[:, 0] / p_C[:, 2] + cx, fy * p_C[:, 1] / p_C[:, 2] + cy
        margins[name] = float(min(u.min(), cam["width"] - u.max(), v.min(), cam["height"] - v.max()))
    return margins


@pytest.mark.parametrize(
    "dotted, value, view",
    [
        # A longer focal length narrows the view: marks near the image edge leave it.
        ("camera.focal_px", [500.0, 500.0], "desired"),
        ("camera.focal_px", [520.0, 430.0], "desired"),
        # A huge start offset: the tool 0.7 m closer to the plate, or 0.86 m aside.
        ("initial_offset.xyz_mm", [0.0, 0.0, 700.0], "start"),
        ("initial_offset.xyz_mm", [-700.0, 0.0, 500.0], "start"),
        # Looking away: a 90 deg turn of the tool at the start.
        ("initial_offset.rotvec_deg", [90.0, 0.0, 0.0], "start"),
    ],
)
def test_a_view_that_loses_features_is_refused_naming_them(tmp_path: Path, dotted: str, value, view: str) -> None:
    data = edit(base_mapping(), dotted, value)
    margin = data["visibility_margin_px"]
    truth = true_margins(data, view)
    clearly_out = sorted(n for n, m in truth.items() if m < margin - 1.0)
    clearly_in = sorted(n for n, m in truth.items() if m > margin + 1.0)
    assert clearly_out, "the case must lose some marks"
    with pytest.raises(ConfigError) as info:
        load_scenario(write_mapping(tmp_path, data))
    message = str(info.value)
    assert f"{view} view misses" in message
    named = set(message.split(f"{view} view misses ")[1].split(" (")[0].split(", "))
    assert set(clearly_out) <= named
    assert not (set(clearly_in) & named)
    # Without the check the config itself is fine (it is the view that is refused).
    assert load_scenario(write_mapping(tmp_path, data), check_views=False).camera.focal_px == tuple(
        data["camera"]["focal_px"]
    )


@pytest.mark.parametrize("name", BUILT_IN_SCENARIOS)
def test_built_in_views_contain_every_mark_with_margin(name: str) -> None:
    data = yaml.safe_load(dump_scenario(load_scenario(name)))
    for view in ("desired", "start"):
        margins = true_margins(data, view)
        assert min(margins.values()) > data["visibility_margin_px"] + 5.0, (view, min(margins, key=margins.get))


def test_all_mark_names_are_distinct() -> None:
    target = load_target_model()
    names = [m.name for m in itertools.chain(target.plane_marks, target.edge_marks)]
    assert len(names) == len(set(names))
