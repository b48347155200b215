"""FrameSampler: the camera's features sampled once per control period, just before each tick.

A control tick is a batch of events at one time t_k: the servo's estimators update
(unrestricted updates), then its command is latched (a discrete update). A
discrete-time MultibodyPlant with sampled output ports (Drake's default) steps by an
unrestricted update in the same batch, so between the two the arm moves on by one
plant step: a camera read live then gives the estimators one image and the command
another, and a rendering camera renders twice per tick. Sampling the features
``lead_s`` before the tick gives every system of the tick the same frame, detected
once, however the user's plant orders its updates at t_k. With a plant that steps at
t_k and not within the ``lead_s`` before it, the frame is the image of the arm's
state at t_k, before that step. (The joint state is read live, as before.)

A Simulator initialised as usual takes a frame at once (an initialization event):
after editing a Context between runs, initialise it again, or the first tick sees
the previous run's last frame.
"""

from __future__ import annotations

import math

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from uvs.systems.features import ImageFeatures, empty_features
from uvs.systems.ports import TypedInputPort

__all__ = ["FRAME_LEAD_S", "FrameSampler"]

#: How long before each control tick the frame is taken (s): far below any control
#: period or plant step, far above the rounding of event times.
FRAME_LEAD_S = 1e-6


class FrameSampler(LeafSystem):
    """Holds the features of one camera frame per control period, taken just before the tick.

    .. pydrake_system::

        name: FrameSampler
        input_ports:
        - features
        output_ports:
        - features

    ``features`` in and out are ImageFeatures. A periodic unrestricted update at
    ``k period_s - lead_s`` (k = 1, 2, ...), and an initialization event, store the
    input; the output is the stored frame. Until the first sample (a Context no
    Simulator has initialised, as in a unit test that fixes the input and evaluates
    the output) the output is the input itself, so the output depends on the input
    (direct feedthrough) as well as on the stored frame.
    """

    def __init__(self, period_s: float, features_model: ImageFeatures | None = None,
                 lead_s: float = FRAME_LEAD_S) -> None:
        """
        Args:
            period_s: the control period.
            features_model: an ImageFeatures with the right sizes (for the ports' model values).
            lead_s: how long before each tick the frame is taken; in (0, period_s / 100].
        """
        super().__init__()
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be positive, got {period_s!r}")
        if not (math.isfinite(lead_s) and 0 < lead_s <= period_s / 100):
            raise ValueError(f"lead_s must be in (0, period_s / 100], got {lead_s!r}")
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

    def _calc(self, context, output) -> None:
        frame = context.get_abstract_state(self._state).get_value()
        output.set_value(self._input.Eval(context) if frame is None else frame)

    def _sample(self, context, state) -> None:
        state.get_mutable_abstract_state(self._state).set_value(self._input.Eval(context))
