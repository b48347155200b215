"""Inverse kinematics on the arm's own model: within the joint limits, or a message naming the cause."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from uvs.diagrams.arm_kinematics import UnreachablePoseError, pose_error, solve_frame_ik
from uvs.models import model_path

Q = np.radians([110.0, -97.0, -88.0, -95.0, 87.0, 150.0])


def ur10e(wrist_3_limits_deg: tuple[float, float] | None = None) -> tuple[MultibodyPlant, object]:
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(model_path("ur10e.urdf")))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link"))
    if wrist_3_limits_deg is not None:
        lo, hi = np.radians(wrist_3_limits_deg)
        plant.GetJointByName("wrist_3_joint").set_position_limits([lo], [hi])
    plant.Finalize()
    return plant, plant.GetFrameByName("tool")


def pose_at(plant: MultibodyPlant, frame, q: np.ndarray) -> RigidTransform:
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    return frame.CalcPoseInWorld(context)


def test_a_reachable_pose_is_solved_to_its_tolerance() -> None:
    plant, tool = ur10e()
    X = pose_at(plant, tool, Q)
    q = solve_frame_ik(plant, tool, X, Q + 0.05)
    err_m, err_rad = pose_error(X, pose_at(plant, tool, q))
    assert err_m < 1e-9 and err_rad < 1e-9


def test_a_joint_past_its_limit_is_named() -> None:
    # wrist_3 at 150 deg (or -210, or -30 on the flipped-wrist branch): all outside [-5, 5].
    plant, tool = ur10e(wrist_3_limits_deg=(-5.0, 5.0))
    X = pose_at(plant, tool, Q)
    with pytest.raises(UnreachablePoseError, match=r"the test pose: .*joint 5 \(wrist_3_joint\) would pass its limit"):
        solve_frame_ik(plant, tool, X, Q, what="the test pose")


def test_a_joint_a_turn_away_from_its_limits_is_wrapped() -> None:
    # wrist_3 limited to [-180, 170] deg: the pose at 150 deg seeded from 150 + 360 deg.
    plant, tool = ur10e(wrist_3_limits_deg=(-180.0, 170.0))
    X = pose_at(plant, tool, Q)
    seed = Q.copy()
    seed[5] += 2 * np.pi
    q = solve_frame_ik(plant, tool, X, seed)
    assert np.degrees(q[5]) == pytest.approx(150.0, abs=1e-6)
    assert pose_error(X, pose_at(plant, tool, q))[0] < 1e-9


def test_a_pose_out_of_reach_says_so() -> None:
    plant, tool = ur10e()
    X = pose_at(plant, tool, Q)
    far = RigidTransform(X.rotation(), X.translation() + np.array([3.0, 0.0, 0.0]))
    with pytest.raises(UnreachablePoseError, match="out of the arm's reach"):
        solve_frame_ik(plant, tool, far, Q)


@pytest.mark.parametrize("angle_deg", [170.0, 179.0])
def test_a_start_turned_nearly_half_a_turn_about_the_tool_axis_is_reached(angle_deg: float) -> None:
    # Case I's taught pose has wrist_3 at 185 deg: +179 deg more is 364 deg, past the +360 deg
    # limit, and 4 deg a whole turn away. It used to be refused ("IK failed: 0.000 mm").
    from uvs.diagrams.scenario import InitialOffsetConfig, load_scenario
    from uvs.diagrams.simulation import build_simulation

    scenario = load_scenario("case1").with_changes(
        initial_offset=InitialOffsetConfig((0.0, 0.0, 0.0), (0.0, 0.0, angle_deg)))
    sim = build_simulation(scenario)
    q = sim.start_positions()
    lower, upper = sim.plant.GetPositionLowerLimits(), sim.plant.GetPositionUpperLimits()
    assert np.all(q >= lower) and np.all(q <= upper)
    context = sim.plant.CreateDefaultContext()
    sim.plant.SetPositions(context, q)
    err_m, err_rad = pose_error(scenario.X_WF_start(), sim.tool_frame.CalcPoseInWorld(context))
    assert err_m < 1e-9 and err_rad < 1e-9
