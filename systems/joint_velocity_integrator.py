"""JointVelocityIntegrator: joint-velocity commands to a desired joint state."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem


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
    """Samples a joint-velocity command and ramps a desired state for the actuators.

    Every ``period_s`` the command is sampled, clipped to the velocity limits and
    held; joints stop at their position limits. Between samples the desired
    position ramps linearly, so the actuators see a continuous reference.

    Input ``velocity_command`` (n); output ``desired_state`` ([q_d, v_d], 2n).
    Discrete state [q_k, v_k, t_k]; set q_k with :meth:`set_position`.

    Args:
        q_lower, q_upper: joint position limits (rad).
        v_limit: joint speed limits (rad/s).
        period_s: sampling period of the command.
    """

    def __init__(self, q_lower: np.ndarray, q_upper: np.ndarray, v_limit: np.ndarray, period_s: float) -> None:
        super().__init__()
        n = len(q_lower)
        self._n = n
        self._q_lower = np.asarray(q_lower, dtype=float)
        self._q_upper = np.asarray(q_upper, dtype=float)
        self._v_limit = np.asarray(v_limit, dtype=float)
        self._period = float(period_s)
        self.DeclareVectorInputPort("velocity_command", n)
        self._state = self.DeclareDiscreteState(2 * n + 1)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        self.DeclareVectorOutputPort("desired_state", 2 * n, self._calc, {self.discrete_state_ticket(self._state), self.time_ticket()})

    @property
    def period_s(self) -> float:
        return self._period

    def set_position(self, context, q: np.ndarray) -> None:
        """Holds the arm at ``q`` (zero velocity) from the context's time on."""
        state = np.zeros(2 * self._n + 1)
        state[: self._n] = q
        state[-1] = context.get_time()
        context.SetDiscreteState(self._state, state)

    def _update(self, context, discrete_state) -> None:
        n = self._n
        x = context.get_discrete_state(self._state).get_value()
        q_k, v_k, t_k = x[:n], x[n : 2 * n], x[-1]
        t = context.get_time()
        q_now = np.clip(q_k + v_k * (t - t_k), self._q_lower, self._q_upper)
        v_cmd = self.get_input_port(0).Eval(context)
        v_held, _ = integrate_velocity_command(
            q_now, v_cmd, self._period, self._q_lower, self._q_upper, self._v_limit
        )
        discrete_state.set_value(self._state, np.concatenate([q_now, v_held, [t]]))

    def _calc(self, context, output: BasicVector) -> None:
        n = self._n
        x = context.get_discrete_state(self._state).get_value()
        q_k, v_k, t_k = x[:n], x[n : 2 * n], x[-1]
        dt = max(0.0, context.get_time() - t_k)
        q = np.clip(q_k + v_k * dt, self._q_lower, self._q_upper)
        output.SetFromVector(np.concatenate([q, v_k]))
