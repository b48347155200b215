"""The servo systems' settings: the ``servo:`` section of a scenario."""

from __future__ import annotations

from dataclasses import dataclass, field

from uvs.diagrams.config_io import require
from uvs.systems.feature_averager import FeatureAveragerConfig
from uvs.systems.feature_detector import DetectorConfig
from uvs.systems.jacobian_estimator import JacobianEstimatorConfig
from uvs.systems.servo_controller import ServoControllerConfig
from uvs.systems.supervision import SupervisorConfig
from uvs.systems.trajectory_generator import TrajectoryGeneratorConfig


@dataclass(frozen=True)
class ServoConfig:
    """Settings of the servo systems (the ``servo:`` section of a scenario).

    Attributes:
        rate_hz: control and camera sampling rate.
        plan_off_plane: also plan (plane + parallax) and track the rig-edge
            midpoints; False tracks the plane marks only and adds the midpoints
            when settling.
        detector, jacobian, controller, planner, supervisor, averager: the systems' configs
            (here the Jacobian estimator defaults to method "model" and the
            controller to error_filter_s 0.25 s).
    """

    rate_hz: float = 20.0
    plan_off_plane: bool = False
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    # The fitted camera model keeps the planar target's weak directions that
    # Broyden's rank-1 updates corrupt under detector noise (see the notes).
    jacobian: JacobianEstimatorConfig = field(default_factory=lambda: JacobianEstimatorConfig(method="model"))
    # Low-pass the feedback error (lambda tau = 0.25, critically damped): under 0.5 px of
    # noise the planned frame's path drops from 1.24-1.34 to 1.08-1.11 x its straight line.
    controller: ServoControllerConfig = field(default_factory=lambda: ServoControllerConfig(error_filter_s=0.25))
    planner: TrajectoryGeneratorConfig = field(
        default_factory=lambda: TrajectoryGeneratorConfig(max_image_speed_px_per_s=60.0, min_duration_s=3.0)
    )
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    averager: FeatureAveragerConfig = field(default_factory=FeatureAveragerConfig)

    def validate(self, path: str = "servo") -> None:
        require(1.0 <= self.rate_hz <= 200.0, f"{path}.rate_hz", f"must be in [1, 200] Hz, got {self.rate_hz}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz
