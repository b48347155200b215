"""Run metrics, computed from logged joint positions and ground truth.

Metrics side only: these functions use the true tool and camera poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from uvs.systems.phase import Phase

SERVO_PHASES = (Phase.PLAN, Phase.TRACK, Phase.SETTLE, Phase.DONE, Phase.FAILED)
# The dithered refinement is a measurement motion, like the probe: reported apart.
REFINE_PHASES = (Phase.REFINE,)
PREPARATION_PHASES = (Phase.TEACH, Phase.PROBE, Phase.CALIBRATE)


def rotation_angle_deg(R_AB: np.ndarray) -> float:
    """Angle of a rotation matrix, robust near 0 and 180 deg."""
    cos = np.clip((np.trace(R_AB) - 1.0) / 2.0, -1.0, 1.0)
    sin = np.linalg.norm([R_AB[2, 1] - R_AB[1, 2], R_AB[0, 2] - R_AB[2, 0], R_AB[1, 0] - R_AB[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def path_length_m(poses: list[RigidTransform]) -> float:
    """Sum of |dp| of the frame origin over consecutive poses."""
    p = np.array([X.translation() for X in poses])
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def rotation_traveled_deg(poses: list[RigidTransform]) -> float:
    """Sum of the incremental rotation angles over consecutive poses."""
    total = 0.0
    for a, b in zip(poses[:-1], poses[1:]):
        total += rotation_angle_deg(a.rotation().matrix().T @ b.rotation().matrix())
    return total


def pose_errors(X_WA: RigidTransform, X_WB: RigidTransform) -> tuple[float, float]:
    """(|p_A - p_B| in m (eq. 21), rotation angle of R_AB in deg (eq. 22))."""
    return (
        float(np.linalg.norm(X_WA.translation() - X_WB.translation())),
        rotation_angle_deg(X_WA.rotation().matrix().T @ X_WB.rotation().matrix()),
    )


#: Below these the optimum is too short for a ratio to mean anything (a pure rotation's
#: straight line, a pure translation's geodesic): the ratio is reported as not
#: applicable (null), the absolute figures still are.
MIN_STRAIGHT_LINE_M = 5e-3
MIN_GEODESIC_DEG = 1.0


@dataclass(frozen=True)
class FramePathMetrics:
    """How one frame moved over a stretch of the run, against the optimum.

    The ratios are NaN (null in reports) where the optimum is shorter than
    ``MIN_STRAIGHT_LINE_M`` or ``MIN_GEODESIC_DEG``.
    """

    path_length_m: float
    rotation_traveled_deg: float
    straight_line_m: float
    geodesic_deg: float

    @property
    def path_ratio(self) -> float:
        return self.path_length_m / self.straight_line_m if self.straight_line_m >= MIN_STRAIGHT_LINE_M else float("nan")

    @property
    def rotation_ratio(self) -> float:
        return self.rotation_traveled_deg / self.geodesic_deg if self.geodesic_deg >= MIN_GEODESIC_DEG else float("nan")


def frame_path_metrics(poses: list[RigidTransform], X_W_goal: RigidTransform) -> FramePathMetrics:
    """Traveled length and rotation of a frame, and the optimum from its first pose to the goal."""
    if not poses:
        nan = float("nan")
        return FramePathMetrics(nan, nan, nan, nan)
    straight, geodesic = pose_errors(poses[0], X_W_goal)
    return FramePathMetrics(path_length_m(poses), rotation_traveled_deg(poses), straight, geodesic)


def phase_mask(phases: np.ndarray, wanted: tuple[Phase, ...]) -> np.ndarray:
    """Samples whose phase is one of ``wanted`` (phases as logged floats)."""
    p = np.rint(np.asarray(phases, dtype=float)).astype(int)
    return np.isin(p, [int(w) for w in wanted])


def servo_segment(phases: np.ndarray) -> np.ndarray:
    """Sample indices of the servo phases (plan, track, settle, and done/failed when they
    follow them), from the last preparation sample on, so the path starts where
    servoing starts (a plan phase before a repeated probe is left out with it); the
    dithered refinement and what follows it are left out."""
    servo = np.flatnonzero(phase_mask(phases, SERVO_PHASES))
    prep = np.flatnonzero(phase_mask(phases, PREPARATION_PHASES))
    if prep.size:  # a probe repeated from PLAN (under noise) is preparation, not servoing
        servo = servo[servo > prep[-1]]
    if servo.size == 0:
        return servo
    first = servo[0]
    refine = np.flatnonzero(phase_mask(phases, REFINE_PHASES))
    last = refine[0] if refine.size and refine[0] > first else len(phases)
    return np.arange(max(first - 1, 0), last)
