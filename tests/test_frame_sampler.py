"""FrameSampler: one frame per control period, taken just before the tick; a pass-through before."""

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
