"""The station's torque controller: PD + inverse dynamics, with no continuous state.

Ground truth: Drake's InverseDynamicsController with no integral gain on a copy of the
arm (the law the station's controller replaces), and the PD law written out.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.controllers import InverseDynamicsController

from uvs.diagrams.joint_pd_acceleration import JointPdAcceleration, pd_acceleration
from uvs.diagrams.scenario import load_scenario
from uvs.diagrams.simulation import build_simulation
from uvs.models import resolve_model_file

_vec = hnp.arrays(float, 3, elements=st.floats(-10.0, 10.0))


@settings(max_examples=50, deadline=None)
@given(q=_vec, v=_vec, q_d=_vec, v_d=_vec, a_d=_vec, kp=hnp.arrays(float, 3, elements=st.floats(0.0, 500.0)),
       kd=hnp.arrays(float, 3, elements=st.floats(0.0, 50.0)))
def test_pd_acceleration_is_the_pd_law_with_feedforward(q, v, q_d, v_d, a_d, kp, kd) -> None:
    got = pd_acceleration(np.r_[q, v], np.r_[q_d, v_d], a_d, kp, kd)
    for i in range(3):
        assert got[i] == pytest.approx(a_d[i] + kp[i] * (q_d[i] - q[i]) + kd[i] * (v_d[i] - v[i]), abs=1e-9)


@pytest.mark.parametrize("kp, kd", [([1.0, 2.0], [1.0]), ([-1.0], [1.0]), ([1.0], [np.nan]), ([], [])])
def test_bad_gains_are_refused_by_name(kp, kd) -> None:
    with pytest.raises(ValueError, match="kp and kd"):
        JointPdAcceleration(np.array(kp), np.array(kd))


@pytest.mark.parametrize("scenario_name", ["case1", "case1_iiwa7"])
def test_the_station_is_discrete_and_its_torques_are_drakes_inverse_dynamics_controller(scenario_name) -> None:
    scenario = load_scenario(scenario_name)
    sim = build_simulation(scenario)
    context = sim.diagram.CreateDefaultContext()
    # No continuous state: the Simulator steps from event to event, never integrating.
    assert context.num_continuous_states() == 0
    n = sim.num_joints
    robot = MultibodyPlant(0.0)
    (arm,) = Parser(robot).AddModels(str(resolve_model_file(scenario.robot.model)))
    robot.WeldFrames(robot.world_frame(), robot.GetFrameByName(scenario.robot.base_frame, arm))
    robot.Finalize()
    gains = scenario.simulation
    reference = InverseDynamicsController(
        robot, np.full(n, gains.position_gain), np.zeros(n), np.full(n, gains.velocity_gain), True
    )
    ref_context = reference.CreateDefaultContext()
    controller = sim.diagram.GetSubsystemByName("inverse_dynamics_controller")
    ctl_context = controller.GetMyMutableContextFromRoot(context)
    rng = np.random.default_rng(7)
    for _ in range(5):
        x, x_d, a_d = rng.normal(0, 1, 2 * n), rng.normal(0, 1, 2 * n), rng.normal(0, 3, n)
        for system, ctx in ((controller, ctl_context), (reference, ref_context)):
            system.GetInputPort("estimated_state").FixValue(ctx, x)
            system.GetInputPort("desired_state").FixValue(ctx, x_d)
            system.GetInputPort("desired_acceleration").FixValue(ctx, a_d)
        got = controller.GetOutputPort("generalized_force").Eval(ctl_context)
        want = reference.get_output_port_control().Eval(ref_context)
        assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_a_target_with_a_joint_is_refused_naming_the_model(tmp_path) -> None:
    from importlib.resources import files

    from uvs.diagrams.config_io import ConfigError

    sdf = (files("uvs.models") / "target.sdf").read_text()
    flap = """    <link name="flap"><pose>0 0 0.2 0 0 0</pose>
      <visual name="flap_visual"><geometry><box><size>0.05 0.05 0.01</size></box></geometry></visual>
    </link>
    <joint name="hinge" type="revolute"><parent>target</parent><child>flap</child>
      <axis><xyz>1 0 0</xyz></axis></joint>
  </model>"""
    path = tmp_path / "hinged_target.sdf"
    path.write_text(sdf.replace("  </model>", flap))
    scenario = load_scenario("case1")
    scenario = scenario.with_changes(target=dataclasses.replace(scenario.target, model=str(path)))
    with pytest.raises(ConfigError, match=r"target.model: .*hinged_target.sdf.* adds 1 degrees of freedom"):
        build_simulation(scenario)
