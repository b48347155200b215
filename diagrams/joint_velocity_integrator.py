"""JointVelocityIntegrator: joint-velocity commands to a desired joint trajectory."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from uvs.systems.servo_controller import limit_joint_velocity


def integrate_velocity_command(
    q: np.ndarray,
    v_command: np.ndarray,
    dt: float,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    v_limit: np.ndarray,
    v_start: np.ndarray | None = None,
    ramp_s: float = 0.0,
    a_limit: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One control step: clips the command and stops joints at their limits.

    Without ``v_start`` (or with neither a ramp nor an acceleration limit) the velocity
    steps to the command at once and is held over the step. A command beyond the speed
    limits is scaled down as a whole (its direction kept). With ``v_start``, the velocity
    goes from ``v_start`` to the command linearly, all joints together (the change of
    velocity keeps its direction), over ``ramp_s`` (at most the step) or, where that would
    accelerate a joint faster than ``a_limit``, over the longer time the limit allows
    (which may last past the step: the next step goes on from the velocity reached, at
    the same rate). The desired velocity is
    then continuous and its acceleration bounded, as on an arm's speed interface with an
    acceleration setting; with an acceleration limit a joint also slows down toward a
    position limit in time to stop there (at its own pace, out of step with the others). A joint that would still pass a position limit
    stops exactly at it (the desired position is clipped there, see
    :class:`JointVelocityIntegrator`).

    Args:
        q: the positions at the start of the step.
        v_command: the commanded velocities (NaN: 0, the joint is brought to rest).
        dt: the step's length (s).
        q_lower, q_upper, v_limit: the joints' limits.
        v_start: the velocities at the start of the step (None: step at once).
        ramp_s: the shortest time a change of velocity takes (s; longer than ``dt``: ``dt``).
        a_limit: the joints' acceleration limits (rad/s^2, finite; None: none).

    Returns:
        (v_target, q_next, ramp): the velocity ramped to, the position reached at the end
        of the step (within the position limits) and each joint's ramp time (0: a step;
        see :func:`velocity_ramp_state`).
    """
    v = limit_joint_velocity(np.nan_to_num(v_command, nan=0.0), v_limit)
    v0 = None if v_start is None else np.asarray(v_start, dtype=float)
    braking = np.zeros(v.shape, dtype=bool)
    if v0 is not None and a_limit is not None:
        a = np.asarray(a_limit, dtype=float)
        v_up, v_down = _stopping_speed(q_upper - q, a, dt), _stopping_speed(q - q_lower, a, dt)
        # A joint braking for a position limit (by its command's clip, or because it is
        # already faster toward the limit than the stop allows) brakes at its own pace.
        braking = (v > v_up) | (v < -v_down) | (v0 > v_up) | (v0 < -v_down)
        v = np.clip(v, -v_down, v_up)
        own = np.abs(v - v0) / a  # each joint's shortest ramp at the acceleration limit
    q_step = np.clip(q + v * dt, q_lower, q_upper)
    r = 0.0 if v0 is None else min(float(ramp_s), float(dt))
    if v0 is not None and a_limit is not None and np.any(~braking):
        r = max(r, float(np.max(own[~braking])))
    if r <= 0.0 and not np.any(braking):
        return (q_step - q) / dt, q_step, np.zeros_like(v)
    ramp = np.full_like(v, r)
    if np.any(braking):
        ramp[braking] = own[braking]  # no ramp_s floor: the stop assumes the full acceleration
    q_end, _, _ = velocity_ramp_state(q, v0, v, ramp, dt)
    return v, np.clip(q_end, q_lower, q_upper), ramp


def _stopping_speed(room: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """The fastest speed toward a limit ``room`` away from which two whole steps (this one,
    and the one a stop may take to begin) and then a stop at ``a`` end there:
    2 u dt + u^2 / 2a = room."""
    return np.sqrt((2.0 * a * dt) ** 2 + 2.0 * a * np.maximum(room, 0.0)) - 2.0 * a * dt


def velocity_ramp_state(
    q_k: np.ndarray, v_k: np.ndarray, v_held: np.ndarray, ramp: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The desired position, velocity and acceleration ``dt`` into a step that starts at
    (``q_k``, ``v_k``) and ramps linearly to ``v_held`` over ``ramp`` (per joint, s; 0: a
    step; longer than the step: the ramp is cut where the step ends)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = np.where(ramp > 0.0, np.minimum(dt / ramp, 1.0), 1.0)
        a = np.where((ramp > 0.0) & (dt < ramp), (v_held - v_k) / ramp, 0.0)
    tr = np.minimum(dt, ramp)  # time spent on the ramp so far
    q = q_k + v_k * tr + (v_held - v_k) * f * tr / 2 + v_held * (dt - tr)
    v = v_k + (v_held - v_k) * f
    return q, v, a


class JointVelocityIntegrator(LeafSystem):
    """Integrates a held joint-velocity command into a desired trajectory for the actuators.

    .. pydrake_system::

        name: JointVelocityIntegrator
        input_ports:
        - velocity_command
        output_ports:
        - desired_state
        - desired_acceleration

    The command is expected to be held between control ticks, changing only at
    them (the servo block's ZeroOrderHold does): a command that changes within a
    period re-plans that period from its start, and the desired state jumps. From t_k
    the desired velocity goes from the one reached at t_k to the command (scaled down
    as a whole to the speed limits), linearly and all joints together, over ``ramp_s``
    (at most a period) or the longer time that keeps every joint within its
    acceleration limit (0 and no limit: at once), and is held; the desired position is
    its integral. With an acceleration limit a joint slows down toward a position limit
    in time to stop there; a joint that would pass one stops exactly at it. Every
    ``period_s`` the state reached becomes (q_k, v_k). Reading the command in the output
    (not sampling it at t_k) takes the command of the tick that has just been
    computed, with no extra period of delay.

    With a ramp, the desired trajectory is continuously differentiable (but where a
    joint stops at a position limit) and ``desired_acceleration`` is its acceleration:
    fed forward to an inverse-dynamics controller, a model-exact arm follows it without
    overshooting the commanded speed (a velocity step through a PD controller overshoots
    by up to 13.5 % of the step at critical damping), and an acceleration limit within
    what the actuators' efforts give keeps it from falling behind and catching up
    faster than the limit.

    Input ``velocity_command`` (n); outputs ``desired_state`` ([q_d, v_d], 2n) and
    ``desired_acceleration`` (n). Discrete state [q_k, v_k, t_k]; set q_k (at rest)
    with :meth:`set_position`.

    Args:
        q_lower, q_upper: joint position limits (rad).
        v_limit: joint speed limits (rad/s).
        period_s: the control period.
        ramp_s: the shortest time a change of command takes to reach full effect (s, >= 0;
            longer than the period: the period).
        a_limit: the joints' acceleration limits (rad/s^2, positive and finite; None: none).
    """

    def __init__(
        self,
        q_lower: np.ndarray,
        q_upper: np.ndarray,
        v_limit: np.ndarray,
        period_s: float,
        ramp_s: float = 0.0,
        a_limit: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if not ramp_s >= 0.0:
            raise ValueError(f"ramp_s: must be >= 0, got {ramp_s}")
        n = len(q_lower)
        if not (period_s > 0.0 and np.isfinite(period_s)):
            raise ValueError(f"period_s: must be positive and finite, got {period_s}")
        if a_limit is not None:
            a_limit = np.broadcast_to(np.asarray(a_limit, dtype=float), (n,)).copy()
            if not np.all((a_limit > 0.0) & np.isfinite(a_limit)):
                raise ValueError(f"a_limit: must be positive and finite (rad/s^2), got {a_limit}")
        self._a_limit = a_limit
        self._n = n
        self._q_lower = np.asarray(q_lower, dtype=float)
        self._q_upper = np.asarray(q_upper, dtype=float)
        self._v_limit = np.asarray(v_limit, dtype=float)
        self._period = float(period_s)
        self._ramp = float(ramp_s)
        self._command = self.DeclareVectorInputPort("velocity_command", n)
        self._state = self.DeclareDiscreteState(2 * n + 1)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)
        # The velocity held over the period and the joints' ramps: computed once per
        # command and tick, not at every evaluation of the output by the actuators.
        self._held = self.DeclareCacheEntry(
            "held_velocity",
            ValueProducer(allocate=lambda: AbstractValue.Make((np.zeros(n), np.zeros(n))), calc=self._calc_held),
            prerequisites_of_calc={self.discrete_state_ticket(self._state), self._command.ticket()},
        )
        # The desired (q, v, a) now: computed once per time and tick for both outputs.
        self._now = self.DeclareCacheEntry(
            "desired_now",
            ValueProducer(
                allocate=lambda: AbstractValue.Make((np.zeros(n), np.zeros(n), np.zeros(n))),
                calc=lambda context, value: value.set_value(self._desired(context)),
            ),
            prerequisites_of_calc={self.discrete_state_ticket(self._state), self.time_ticket(), self._held.ticket()},
        )
        self.DeclareVectorOutputPort("desired_state", 2 * n, self._calc, {self._now.ticket()})
        self.DeclareVectorOutputPort("desired_acceleration", n, self._calc_acceleration, {self._now.ticket()})

    @property
    def period_s(self) -> float:
        return self._period

    def get_desired_state_output_port(self):
        return self.GetOutputPort("desired_state")

    def get_desired_acceleration_output_port(self):
        return self.GetOutputPort("desired_acceleration")

    def set_position(self, context, q: np.ndarray) -> None:
        """Holds the arm at rest at ``q`` from the context's time on (until the command moves it)."""
        context.SetDiscreteState(
            self._state, np.concatenate([np.asarray(q, dtype=float), np.zeros(self._n), [context.get_time()]])
        )

    def _split(self, context) -> tuple[np.ndarray, np.ndarray, float]:
        x = context.get_discrete_state(self._state).get_value()
        return x[: self._n], x[self._n : 2 * self._n], x[-1]

    def _calc_held(self, context, value) -> None:
        q_k, v_k, _ = self._split(context)
        v_held, _, ramp = integrate_velocity_command(
            q_k, self._command.Eval(context), self._period, self._q_lower, self._q_upper, self._v_limit,
            v_start=v_k, ramp_s=self._ramp, a_limit=self._a_limit,
        )
        value.set_value((v_held, ramp))

    def _desired(self, context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q_k, v_k, t_k = self._split(context)
        v_held, ramp = self._held.Eval(context)
        dt = min(max(0.0, context.get_time() - t_k), self._period)
        q, v, a = velocity_ramp_state(q_k, v_k, v_held, ramp, dt)
        q_clipped = np.clip(q, self._q_lower, self._q_upper)
        at_limit = q_clipped != q
        return q_clipped, np.where(at_limit, 0.0, v), np.where(at_limit, 0.0, a)

    def _update(self, context, discrete_state) -> None:
        q, v, _ = self._now.Eval(context)
        discrete_state.set_value(self._state, np.concatenate([q, v, [context.get_time()]]))

    def _calc(self, context, output: BasicVector) -> None:
        q, v, _ = self._now.Eval(context)
        output.SetFromVector(np.concatenate([q, v]))

    def _calc_acceleration(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._now.Eval(context)[2])
