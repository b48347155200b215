"""The calibrated baselines (PBVS, 2½-D VS of a free camera), against the geometry they claim."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvs.diagrams.baselines import pbvs_trajectory, run_baseline, two_half_d_trajectory
from uvs.diagrams.metrics import path_length_m, pose_errors, rotation_traveled_deg
from uvs.diagrams.scenario import load_scenario
from uvs.diagrams.views import project
from uvs.models.target_model import load_target_model

LEAVES_VIEW = Path(__file__).parent / "scenarios" / "leaves_view_on_the_line.yaml"


def test_pbvs_moves_the_camera_on_its_straight_line_and_geodesic() -> None:
    scenario = load_scenario("case2")
    X0, X1 = scenario.X_WC_start(), scenario.X_WC_desired()
    poses = pbvs_trajectory(X0, X1, num_steps=100)
    line = np.linalg.norm(X1.translation() - X0.translation())
    geodesic = pose_errors(X0, X1)[1]
    assert path_length_m(poses) == pytest.approx(line, rel=1e-9)
    assert rotation_traveled_deg(poses) == pytest.approx(geodesic, rel=1e-6)
    assert pose_errors(poses[0], X0) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert pose_errors(poses[-1], X1) == pytest.approx((0.0, 0.0), abs=1e-6)
    # Every pose lies on the line, at the pace of the rotation.
    d = (X1.translation() - X0.translation()) / line
    for k, X in enumerate(poses):
        off = X.translation() - X0.translation()
        assert np.linalg.norm(off - (off @ d) * d) < 1e-12
        assert pose_errors(X0, X)[1] == pytest.approx(geodesic * k / 100, abs=1e-6)


def test_two_half_d_translates_straight_keeps_its_point_on_a_line_and_turns_off_the_geodesic() -> None:
    scenario = load_scenario("case2")
    target = load_target_model(scenario.target.model)
    K = scenario.camera.intrinsics()
    X0, X1 = scenario.X_WC_start(), scenario.X_WC_desired()
    point = scenario.X_WT().multiply(target.plane_points_T().T).T[0]
    poses, converged = two_half_d_trajectory(X0, X1, point, dt=0.005)
    assert converged
    assert pose_errors(poses[-1], X1)[0] < 1e-4 and pose_errors(poses[-1], X1)[1] < 0.01
    line = np.linalg.norm(X1.translation() - X0.translation())
    assert path_length_m(poses) == pytest.approx(line, rel=1e-3)  # t decays on its straight line
    uv = np.array([project(K, X, point)[0] for X in poses])
    chord = (uv[-1] - uv[0]) / np.linalg.norm(uv[-1] - uv[0])
    normal = np.array([-chord[1], chord[0]])
    # px: the point's image on its straight line (Euler steps leave 0.26 px over 153 px at this dt,
    # halving with it)
    assert np.max(np.abs((uv - uv[0]) @ normal)) < 0.3
    # The rotation is not the geodesic (x, y drive the rotation about the image axes).
    assert rotation_traveled_deg(poses) > 1.01 * pose_errors(X0, X1)[1]


@pytest.mark.parametrize("method", ["pbvs", "2.5d"])
def test_baselines_report_the_servo_metrics(method: str) -> None:
    r = run_baseline(load_scenario("case1"), method)
    assert r["converged"] and r["failure"] is None
    assert r["camera_path_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert r["final_translation_error_m"] < 1e-4
    if method == "pbvs":
        assert r["camera_rotation_ratio"] == pytest.approx(1.0, abs=1e-6)
    else:
        assert 1.0 < r["camera_rotation_ratio"] < 1.1
    assert r["min_margin_px"] > 3.0


def test_pbvs_leaves_the_view_where_the_straight_line_sweeps_the_target_out_and_2_5d_does_not() -> None:
    scenario = load_scenario(str(LEAVES_VIEW))
    pbvs = run_baseline(scenario, "pbvs")
    assert not pbvs["converged"] and pbvs["failure"].startswith("left the view: ")
    assert pbvs["min_margin_px"] < -20.0  # far out, half-way (measured: four marks, -41 px)
    two = run_baseline(scenario, "2.5d")
    assert two["converged"], two["failure"]
    assert two["min_margin_px"] > 3.0 and two["camera_rotation_ratio"] > 1.02


def test_a_study_runs_the_baselines_beside_the_methods(tmp_path: Path) -> None:
    from uvs.diagrams.sweep import run_case
    from uvs.diagrams.sweep_spec import spec_from_mapping, study_cases

    spec = spec_from_mapping({"methods": ["pbvs", "2.5d"], "scenarios": [str(LEAVES_VIEW)]}, folder=tmp_path)
    cases, _ = study_cases(spec)
    rows = {m: run_case(cases[0], m, "ideal", "kinematic") for m in spec.methods}
    assert rows["pbvs"]["status"] == "failed" and "left the view" in rows["pbvs"]["failure"]
    assert rows["2.5d"]["status"] == "converged" and rows["2.5d"]["camera_rotation_ratio"] > 1.02
    assert rows["2.5d"]["min_margin_px"] > 3.0
