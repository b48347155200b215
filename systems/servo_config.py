"""ServoConfig: the settings of every servo system, in one frozen dataclass.

Each field's class default is the product default, and ``rate_hz`` is the one
source of the control period: the servo block hands ``period_s`` to every system.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from uvs.systems.feature_averager import FeatureAveragerConfig
from uvs.systems.feature_detector import DetectorConfig
from uvs.systems.feature_gate import FeatureGateConfig
from uvs.systems.jacobian_estimator import JacobianEstimatorConfig
from uvs.systems.servo_controller import ServoControllerConfig
from uvs.systems.supervision import SupervisorConfig
from uvs.systems.trajectory_generator import TrajectoryGeneratorConfig


@dataclass(frozen=True)
class ServoConfig:
    """Settings of the servo systems (the ``servo:`` section of a scenario).

    Attributes:
        rate_hz: control and camera sampling rate (1..200 Hz); the period of every
            servo system's update and of the held command.
        plan_off_plane: also plan (plane + parallax) and track the rig-edge
            midpoints; False tracks the plane marks only and adds the midpoints
            when settling.
        detector, gate, jacobian, controller, planner, supervisor, averager: the
            systems' own configs (``gate``: the FeatureGate's outlier rejection).
    """

    rate_hz: float = 20.0
    plan_off_plane: bool = False
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    gate: FeatureGateConfig = field(default_factory=FeatureGateConfig)
    jacobian: JacobianEstimatorConfig = field(default_factory=JacobianEstimatorConfig)
    controller: ServoControllerConfig = field(default_factory=ServoControllerConfig)
    planner: TrajectoryGeneratorConfig = field(default_factory=TrajectoryGeneratorConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    averager: FeatureAveragerConfig = field(default_factory=FeatureAveragerConfig)

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"rate_hz: must be in [1, 200] Hz, got {self.rate_hz}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz
