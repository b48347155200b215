"""FrameSampler: one frame per control period, and the joint state it was seen at, taken just before the
tick; a pass-through before."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from uvs.systems.features import ImageFeatures
from uvs.systems.frame_sampler import FRAME_LEAD_S, FrameSampler

PERIOD = 0.05


def frame_at(t: float) -> ImageFeatures:
    """A frame whose first point's u is the time it was taken."""
    return ImageFeatures(points=np.array([[t, 1.0], [2.0, 3.0]]), point_valid=np.ones(2, bool))


class Clock(LeafSystem):
    """A camera whose frame says when it was taken; counts how often it is read."""

    def __init__(self) -> None:
        super().__init__()
        self.reads = 0
        self.DeclareAbstractOutputPort("features", lambda: AbstractValue.Make(frame_at(0.0)), self._calc,
                                       {self.time_ticket()})

    def _calc(self, context, output) -> None:
        self.reads += 1
        output.set_value(frame_at(context.get_time()))


def loop():
    builder = DiagramBuilder()
    clock = builder.AddSystem(Clock())
    sampler = builder.AddSystem(FrameSampler(PERIOD, frame_at(0.0)))
    builder.Connect(clock.get_output_port(), sampler.get_input_port())
    diagram = builder.Build()
    return diagram, clock, sampler


def test_before_any_sample_the_output_is_the_input() -> None:
    sampler = FrameSampler(PERIOD, frame_at(0.0))
    context = sampler.CreateDefaultContext()
    sampler.get_input_port().FixValue(context, frame_at(7.0))
    assert sampler.get_output_port().Eval(context).points[0, 0] == 7.0
    sampler.get_input_port().FixValue(context, frame_at(8.0))  # not a stale cache
    assert sampler.get_output_port().Eval(context).points[0, 0] == 8.0


@pytest.mark.parametrize("ticks", [1, 7, 20])
def test_at_each_tick_the_frame_was_taken_just_before_it(ticks: int) -> None:
    diagram, clock, sampler = loop()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    simulator.Initialize()
    sampler_context = sampler.GetMyContextFromRoot(context)
    assert sampler.get_output_port().Eval(sampler_context).points[0, 0] == 0.0  # initialization takes one
    simulator.AdvanceTo(ticks * PERIOD)
    taken = sampler.get_output_port().Eval(sampler_context).points[0, 0]
    assert taken == pytest.approx(ticks * PERIOD - FRAME_LEAD_S, abs=1e-12)
    # Between samples the frame is held, whatever the time.
    simulator.AdvanceTo(ticks * PERIOD + 0.6 * PERIOD)
    assert sampler.get_output_port().Eval(sampler_context).points[0, 0] == taken
    # One read of the camera per sample (and the initialization's).
    assert clock.reads == ticks + 1


def test_bad_settings_are_refused_naming_them() -> None:
    with pytest.raises(ValueError, match="period_s"):
        FrameSampler(0.0)
    with pytest.raises(ValueError, match="lead_s"):
        FrameSampler(PERIOD, lead_s=0.0)
    with pytest.raises(ValueError, match="lead_s"):
        FrameSampler(PERIOD, lead_s=PERIOD / 10)


class SteppedPlant(LeafSystem):
    """A discrete plant stepped every ``step_s`` (as a MultibodyPlant at its time step): its
    joint state [q, v] is (steps so far, 1), and its camera's frame says the steps it shows."""

    def __init__(self, step_s: float) -> None:
        super().__init__()
        self._steps = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(step_s, 0.0, self._step)
        self.DeclareVectorOutputPort("joint_state", 2, self._state, {self.discrete_state_ticket(self._steps)})
        self.DeclareAbstractOutputPort("features", lambda: AbstractValue.Make(frame_at(0.0)), self._frame,
                                       {self.discrete_state_ticket(self._steps)})

    def _step(self, context, discrete_state) -> None:
        discrete_state.set_value(0, context.get_discrete_state(0).get_value() + 1.0)

    def _state(self, context, output) -> None:
        output.SetFromVector([context.get_discrete_state(0).get_value()[0], 1.0])

    def _frame(self, context, output) -> None:
        output.set_value(frame_at(float(context.get_discrete_state(0).get_value()[0])))


class Tick(LeafSystem):
    """The servo's estimators at each tick: records the frame, the sampled joints and the live ones."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[float, float, float, float]] = []
        self._frame = self.DeclareAbstractInputPort("features", AbstractValue.Make(frame_at(0.0)))
        self._sampled = self.DeclareVectorInputPort("sampled", 2)
        self._live = self.DeclareVectorInputPort("live", 2)
        self.DeclarePeriodicUnrestrictedUpdateEvent(PERIOD, 0.0, self._record)

    def _record(self, context, state) -> None:
        self.seen.append((context.get_time(), self._frame.Eval(context).points[0, 0],
                          self._sampled.Eval(context)[0], self._live.Eval(context)[0]))


def test_the_joint_state_is_the_one_the_frame_was_seen_at_whenever_the_plant_steps() -> None:
    """A plant stepped every 1 ms reaches k x 0.001 in floating point a rounding error before
    some ticks (0.15 s, 0.3 s, ...) and steps first there: read live at the tick, its joints are
    one step ahead of the frame; sampled with the frame, they are the frame's."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(SteppedPlant(0.001))
    sampler = builder.AddSystem(FrameSampler(PERIOD, frame_at(0.0), joint_state_size=2))
    tick = builder.AddSystem(Tick())
    builder.Connect(plant.GetOutputPort("features"), sampler.GetInputPort("features"))
    builder.Connect(plant.GetOutputPort("joint_state"), sampler.GetInputPort("joint_state"))
    builder.Connect(sampler.GetOutputPort("features"), tick.GetInputPort("features"))
    builder.Connect(sampler.GetOutputPort("joint_state"), tick.GetInputPort("sampled"))
    builder.Connect(plant.GetOutputPort("joint_state"), tick.GetInputPort("live"))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(200 * PERIOD)
    assert len(tick.seen) >= 200
    ahead = [t for t, _, _, live in tick.seen if live != round(t / 0.001)]
    assert len(ahead) >= 10  # the hazard is there: the live joints are a step ahead on these ticks
    for t, frame, sampled, live in tick.seen:
        assert sampled == frame, f"t {t}: joints of step {sampled}, frame of step {frame}"
        assert frame == round(t / 0.001)  # the plant's state just before the tick


def test_the_joint_state_is_taken_with_the_frame_and_passed_through_before() -> None:
    sampler = FrameSampler(PERIOD, frame_at(0.0), joint_state_size=3)
    context = sampler.CreateDefaultContext()
    sampler.GetInputPort("features").FixValue(context, frame_at(7.0))
    sampler.GetInputPort("joint_state").FixValue(context, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(sampler.GetOutputPort("joint_state").Eval(context), [1.0, 2.0, 3.0])
    simulator = Simulator(sampler, context)
    simulator.Initialize()
    sampler.GetInputPort("joint_state").FixValue(simulator.get_mutable_context(), [4.0, 5.0, 6.0])
    # Held from the initialization's sample until the next one, just before the first tick.
    np.testing.assert_array_equal(sampler.GetOutputPort("joint_state").Eval(simulator.get_context()), [1.0, 2.0, 3.0])
    simulator.AdvanceTo(PERIOD)
    np.testing.assert_array_equal(sampler.GetOutputPort("joint_state").Eval(simulator.get_context()), [4.0, 5.0, 6.0])
    with pytest.raises(ValueError, match="joint_state_size"):
        FrameSampler(PERIOD, joint_state_size=-1)
