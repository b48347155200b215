"""JointVelocityIntegrator: joint-velocity commands to a desired joint state."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer


def integrate_velocity_command(
    q: np.ndarray,
    v_command: np.ndarray,
    dt: float,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    v_limit: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One zero-order-hold step: clips the command and stops joints at their limits.

    Returns:
        (v_held, q_next): the velocity actually held over the step and the
        position it reaches.
    """
    v = np.clip(np.nan_to_num(v_command, nan=0.0), -v_limit, v_limit)
    q_next = np.clip(q + v * dt, q_lower, q_upper)
    v_held = (q_next - q) / dt
    return v_held, q_next


class JointVelocityIntegrator(LeafSystem):
    """Integrates a held joint-velocity command into a desired state for the actuators.

    .. pydrake_system::

        name: JointVelocityIntegrator
        input_ports:
        - velocity_command
        output_ports:
        - desired_state

    The command is expected to be held between control ticks (the servo block's
    output is): over [t_k, t_k + period) the desired position ramps from q_k at
    the command's speed, clipped to the velocity limits; a joint stops at its
    position limit. Every ``period_s`` the position reached becomes q_k. Reading
    the command in the output (not sampling it at t_k) takes the command of the
    tick that has just been computed, with no extra period of delay.

    Input ``velocity_command`` (n); output ``desired_state`` ([q_d, v_d], 2n).
    Discrete state [q_k, t_k]; set q_k with :meth:`set_position`.

    Args:
        q_lower, q_upper: joint position limits (rad).
        v_limit: joint speed limits (rad/s).
        period_s: the control period.
    """

    def __init__(self, q_lower: np.ndarray, q_upper: np.ndarray, v_limit: np.ndarray, period_s: float) -> None:
        super().__init__()
        n = len(q_lower)
        self._n = n
        self._q_lower = np.asarray(q_lower, dtype=float)
        self._q_upper = np.asarray(q_upper, dtype=float)
        self._v_limit = np.asarray(v_limit, dtype=float)
        self._period = float(period_s)
        self._command = self.DeclareVectorInputPort("velocity_command", n)
        self._state = self.DeclareDiscreteState(n + 1)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        # The velocity held over the period: computed once per command and tick, not at
        # every evaluation of the output by the actuators' integrator.
        self._held = self.DeclareCacheEntry(
            "held_velocity",
            ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros(n)), calc=self._calc_held),
            prerequisites_of_calc={self.discrete_state_ticket(self._state), self._command.ticket()},
        )
        self.DeclareVectorOutputPort(
            "desired_state", 2 * n, self._calc,
            {self.discrete_state_ticket(self._state), self.time_ticket(), self._held.ticket()},
        )

    @property
    def period_s(self) -> float:
        return self._period

    def set_position(self, context, q: np.ndarray) -> None:
        """Holds the arm at ``q`` from the context's time on (until the command moves it)."""
        context.SetDiscreteState(self._state, np.concatenate([np.asarray(q, dtype=float), [context.get_time()]]))

    def _calc_held(self, context, value) -> None:
        q_k = context.get_discrete_state(self._state).get_value()[: self._n]
        v_held, _ = integrate_velocity_command(
            q_k, self._command.Eval(context), self._period, self._q_lower, self._q_upper, self._v_limit
        )
        value.set_value(v_held)

    def _desired(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = context.get_discrete_state(self._state).get_value()
        q_k, t_k = x[: self._n], x[-1]
        v_held = self._held.Eval(context)
        dt = min(max(0.0, context.get_time() - t_k), self._period)
        return np.clip(q_k + v_held * dt, self._q_lower, self._q_upper), v_held

    def _update(self, context, discrete_state) -> None:
        q, _ = self._desired(context)
        discrete_state.set_value(self._state, np.concatenate([q, [context.get_time()]]))

    def _calc(self, context, output: BasicVector) -> None:
        q, v = self._desired(context)
        output.SetFromVector(np.concatenate([q, v]))
