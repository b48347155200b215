"""JointPdAcceleration: the acceleration an inverse-dynamics controller asks of the joints."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem


def pd_acceleration(
    x: np.ndarray, x_desired: np.ndarray, a_desired: np.ndarray, kp: np.ndarray, kd: np.ndarray
) -> np.ndarray:
    """``a_desired + kp (q_desired - q) + kd (v_desired - v)`` for states ``x = [q, v]``."""
    n = len(a_desired)
    return a_desired + kp * (x_desired[:n] - x[:n]) + kd * (x_desired[n:] - x[n:])


class JointPdAcceleration(LeafSystem):
    """A PD law on the joints with the desired acceleration fed forward, without state.

    .. pydrake_system::

        name: JointPdAcceleration
        input_ports:
        - estimated_state
        - desired_state
        - desired_acceleration
        output_ports:
        - commanded_acceleration

    ``estimated_state`` and ``desired_state`` are ``[q, v]`` (2n), ``desired_acceleration``
    and ``commanded_acceleration`` n: ``a_d + kp (q_d - q) + kd (v_d - v)``
    (``pd_acceleration``). Followed by Drake's InverseDynamics it is Drake's
    InverseDynamicsController with no integral gain, minus the integral's continuous
    state: with it, a Diagram whose plant is discrete still makes the Simulator
    integrate (error-controlled Runge-Kutta steps between the plant's, each evaluating the
    controller at stage times that the plant never samples).
    """

    def __init__(self, kp: np.ndarray, kd: np.ndarray) -> None:
        """
        Args:
            kp: position gains per joint (1/s^2), n values, all >= 0.
            kd: velocity gains per joint (1/s), n values, all >= 0.
        """
        super().__init__()
        kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
        if kp.ndim != 1 or kp.shape != kd.shape or kp.size == 0:
            raise ValueError(f"kp and kd: must be equal-length vectors, got shapes {kp.shape} and {kd.shape}")
        if not (np.all(np.isfinite(kp)) and np.all(kp >= 0) and np.all(np.isfinite(kd)) and np.all(kd >= 0)):
            raise ValueError(f"kp and kd: must be finite and >= 0, got {kp} and {kd}")
        n = kp.size
        self._kp, self._kd = kp, kd
        self._x = self.DeclareVectorInputPort("estimated_state", 2 * n)
        self._x_d = self.DeclareVectorInputPort("desired_state", 2 * n)
        self._a_d = self.DeclareVectorInputPort("desired_acceleration", n)
        self.DeclareVectorOutputPort("commanded_acceleration", n, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        output.SetFromVector(pd_acceleration(
            self._x.Eval(context), self._x_d.Eval(context), self._a_d.Eval(context), self._kp, self._kd
        ))
