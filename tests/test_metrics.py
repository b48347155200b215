"""Path metrics: lengths against the straight line and the geodesic, ratios only where
they mean something."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from uvs.diagrams.metrics import MIN_GEODESIC_DEG, MIN_STRAIGHT_LINE_M, frame_path_metrics


def _path(p0, p1, rpy0, rpy1, bulge_m=0.0, n=101):
    s = np.linspace(0.0, 1.0, n)
    out = []
    for si in s:
        p = (1 - si) * np.asarray(p0) + si * np.asarray(p1) + np.array([0.0, 0.0, bulge_m * math.sin(math.pi * si)])
        rpy = (1 - si) * np.asarray(rpy0) + si * np.asarray(rpy1)
        out.append(RigidTransform(RollPitchYaw(rpy), p))
    return out


def test_a_straight_path_has_ratio_one_and_a_detour_more() -> None:
    goal = RigidTransform(RollPitchYaw([0.0, 0.0, 1.0]), [0.3, 0.0, 0.0])
    m = frame_path_metrics(_path([0, 0, 0], [0.3, 0, 0], [0, 0, 0], [0, 0, 1.0]), goal)
    assert m.path_ratio == pytest.approx(1.0, abs=1e-9) and m.rotation_ratio == pytest.approx(1.0, abs=1e-6)
    detour = frame_path_metrics(_path([0, 0, 0], [0.3, 0, 0], [0, 0, 0], [0, 0, 1.0], bulge_m=0.1), goal)
    assert detour.path_ratio > 1.2 and detour.path_length_m > 0.36


def test_ratios_against_a_near_zero_optimum_are_not_applicable() -> None:
    """A pure rotation's straight line (here 1 mm) and a pure translation's geodesic
    (0.2 deg) give no ratio (NaN, null in reports); the absolute figures remain."""
    goal = RigidTransform(RollPitchYaw([0.0, 0.0, 1.0]), [0.001, 0.0, 0.0])
    rotation = frame_path_metrics(_path([0, 0, 0], [0.001, 0, 0], [0, 0, 0], [0, 0, 1.0], bulge_m=0.02), goal)
    assert rotation.straight_line_m < MIN_STRAIGHT_LINE_M and math.isnan(rotation.path_ratio)
    assert rotation.path_length_m > 0.04 and rotation.rotation_ratio == pytest.approx(1.0, abs=1e-6)
    goal = RigidTransform(RollPitchYaw([0.0, 0.0, math.radians(0.2)]), [0.3, 0.0, 0.0])
    translation = frame_path_metrics(_path([0, 0, 0], [0.3, 0, 0], [0, 0, 0], [0, 0, math.radians(0.2)]), goal)
    assert translation.geodesic_deg < MIN_GEODESIC_DEG and math.isnan(translation.rotation_ratio)
    assert translation.path_ratio == pytest.approx(1.0, abs=1e-9)


def test_a_pure_rotation_run_reports_no_tool_path_ratio(tmp_path) -> None:
    import dataclasses

    from uvs.diagrams.runner import run_servo_task
    from uvs.diagrams.scenario import InitialOffsetConfig, load_scenario

    scenario = dataclasses.replace(load_scenario("case1"), initial_offset=InitialOffsetConfig((0.0, 0.0, 0.0), (0.0, 0.0, 30.0)))
    r = run_servo_task(scenario, "ibuvs-c", camera="ideal", arm="kinematic").report
    assert r["converged"], r["failure"]
    assert r["straight_line_m"] < MIN_STRAIGHT_LINE_M and r["ee_path_ratio"] is None
    assert r["ee_path_length_m"] is not None and r["camera_path_ratio"] is not None  # the camera does translate


def test_the_servo_segment_starts_after_the_last_preparation_phase() -> None:
    """A plan phase before a repeated probe (under noise) is preparation: the servo path
    starts at the last probe sample; the dithered refinement and what follows are left out."""
    from uvs.diagrams.metrics import servo_segment
    from uvs.systems.phase import Phase

    P = [Phase.TEACH, Phase.PROBE, Phase.PROBE, Phase.PLAN, Phase.PLAN, Phase.PROBE, Phase.PROBE, Phase.PLAN,
         Phase.TRACK, Phase.TRACK, Phase.SETTLE, Phase.REFINE, Phase.REFINE, Phase.DONE]
    seg = servo_segment(np.array([float(int(p)) for p in P]))
    np.testing.assert_array_equal(seg, np.arange(6, 11))  # the last probe sample, plan, track, settle
    once = [Phase.TEACH, Phase.PROBE, Phase.PLAN, Phase.TRACK, Phase.SETTLE, Phase.DONE]
    np.testing.assert_array_equal(servo_segment(np.array([float(int(p)) for p in once])), np.arange(1, 6))
