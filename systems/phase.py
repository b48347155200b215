"""Servo phases, shared by the Supervisor and the systems that follow it."""

from __future__ import annotations

import enum
import math


class Phase(enum.IntEnum):
    """Where a servo task stands (the Supervisor's ``phase`` output, as a float).

    TEACH: check the taught (desired) image. PROBE: small joint motions initialise
    the image Jacobian. CALIBRATE: pure tool rotations for the hand-eye term
    (IBUVS-R only). PLAN: freeze an image trajectory. TRACK: follow the reference.
    SETTLE: regulate onto the desired image. REFINE: dithered refinement (small
    known motions around the pose average the detector's quantization away).
    DONE / FAILED: stopped, zero command.
    """

    TEACH = 0
    PROBE = 1
    CALIBRATE = 2
    PLAN = 3
    TRACK = 4
    SETTLE = 5
    DONE = 6
    FAILED = 7
    REFINE = 8

    @classmethod
    def from_value(cls, value: float) -> "Phase":
        """The phase carried by a vector port value (rounded)."""
        return cls(int(round(float(value))))

    @classmethod
    def read(cls, value: float) -> "Phase | None":
        """The phase a port value carries, or None for NaN or a number that is no phase."""
        value = float(value)
        if not math.isfinite(value):
            return None
        try:
            return cls.from_value(value)
        except ValueError:
            return None

    @property
    def moves_by_supervisor(self) -> bool:
        """Phases whose motion the Supervisor commands directly (not the servo law)."""
        return self in (Phase.PROBE, Phase.CALIBRATE, Phase.REFINE)

    @property
    def servoing(self) -> bool:
        """Phases where the servo law drives the arm."""
        return self in (Phase.TRACK, Phase.SETTLE)

    @property
    def stopped(self) -> bool:
        return self in (Phase.DONE, Phase.FAILED)
