"""FrameSampler: the camera's features, and the joints they were seen at, sampled once per
control period, just before each tick.

A control tick is a batch of events at one time t_k: the servo's estimators update
(unrestricted updates), then its command is latched (a discrete update). A
discrete-time MultibodyPlant with sampled output ports (Drake's default) steps by an
unrestricted update in the same batch, so between the two the arm moves on by one
plant step: a camera read live then gives the estimators one image and the command
another, and a rendering camera renders twice per tick. Sampling the features
``lead_s`` before the tick gives every system of the tick the same frame, detected
once, however the user's plant orders its updates at t_k. With a plant that steps at
t_k and not within the ``lead_s`` before it, the frame is the image of the arm's
state at t_k, before that step.

The joint state is sampled at the same instant, so that a frame and the joints it was
seen at belong to the same plant step. Read live at t_k instead, it is one plant step
ahead of the frame whenever the plant's step time falls a rounding error before the
tick: a MultibodyPlant stepped every 1 ms reaches k x 0.001 in floating point below
the tick's 0.15 s, 0.3 s, 0.6 s, ... (32 of 183 moving ticks of a measured task),
steps first, and the estimators paired the image of one pose with the joints of the
next. At 0.5 rad/s that is 0.1-0.5 px, and the camera model fitted to such pairs put
the camera 2.8 mm from where it is on the tool with exact features (0.00 mm with a
kinematic arm): IBUVS-R's tool bowed off its line on a short translation under a
large rotation.

A Simulator initialised as usual takes a frame at once (an initialization event):
after editing a Context between runs, initialise it again, or the first tick sees
the previous run's last frame.
"""

from __future__ import annotations

import math

import numpy as np

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from uvs.systems.features import ImageFeatures, empty_features
from uvs.systems.ports import TypedInputPort

__all__ = ["FRAME_LEAD_S", "FrameSampler"]

#: How long before each control tick the frame is taken (s): far below any control
#: period or plant step, far above the rounding of event times.
FRAME_LEAD_S = 1e-6


class FrameSampler(LeafSystem):
    """Holds one camera frame per control period, and the joint state it was seen at,
    both taken just before the tick.

    .. pydrake_system::

        name: FrameSampler
        input_ports:
        - features
        - joint_state (optional)
        output_ports:
        - features
        - joint_state (optional)

    ``features`` in and out are ImageFeatures; ``joint_state`` in and out (with
    ``joint_state_size``) a vector, e.g. the arm's [q; v]. A periodic unrestricted
    update at ``k period_s - lead_s`` (k = 1, 2, ...), and an initialization event,
    store both inputs; the outputs are the stored values. Until the first sample (a
    Context no Simulator has initialised, as in a unit test that fixes the inputs and
    evaluates the outputs) each output is its input, so the outputs depend on the
    inputs (direct feedthrough) as well as on the stored values.
    """

    def __init__(self, period_s: float, features_model: ImageFeatures | None = None,
                 lead_s: float = FRAME_LEAD_S, joint_state_size: int = 0) -> None:
        """
        Args:
            period_s: the control period.
            features_model: an ImageFeatures with the right sizes (for the ports' model values).
            lead_s: how long before each tick the frame is taken; in (0, period_s / 100].
            joint_state_size: the size of the ``joint_state`` ports (0: no such ports).
        """
        super().__init__()
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be positive, got {period_s!r}")
        if not (math.isfinite(lead_s) and 0 < lead_s <= period_s / 100):
            raise ValueError(f"lead_s must be in (0, period_s / 100], got {lead_s!r}")
        if not (isinstance(joint_state_size, (int, np.integer)) and joint_state_size >= 0):
            raise ValueError(f"joint_state_size must be an integer >= 0, got {joint_state_size!r}")
        model = features_model or empty_features(0)
        self._input = TypedInputPort(self, "features", model)
        self._state = self.DeclareAbstractState(AbstractValue.Make(None))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, period_s - lead_s, self._sample)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._sample)
        # The input is a prerequisite only for the pass-through before the first sample.
        self.DeclareAbstractOutputPort(
            "features", lambda: AbstractValue.Make(model), self._calc,
            {self.abstract_state_ticket(self._state), self._input.ticket()},
        )
        self._joint_input = None
        if joint_state_size:
            self._joint_input = self.DeclareVectorInputPort("joint_state", int(joint_state_size))
            self._joint_state = self.DeclareAbstractState(AbstractValue.Make(None))
            self.DeclareVectorOutputPort(
                "joint_state", int(joint_state_size), self._calc_joint_state,
                {self.abstract_state_ticket(self._joint_state), self._joint_input.ticket()},
            )

    def _calc(self, context, output) -> None:
        frame = context.get_abstract_state(self._state).get_value()
        output.set_value(self._input.Eval(context) if frame is None else frame)

    def _calc_joint_state(self, context, output) -> None:
        x = context.get_abstract_state(self._joint_state).get_value()
        output.SetFromVector(self._joint_input.Eval(context) if x is None else x)

    def _sample(self, context, state) -> None:
        state.get_mutable_abstract_state(self._state).set_value(self._input.Eval(context))
        if self._joint_input is not None:
            x = np.array(self._joint_input.Eval(context), dtype=float)
            x.setflags(write=False)
            state.get_mutable_abstract_state(self._joint_state).set_value(x)
