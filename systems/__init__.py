"""The servo side: the UncalibratedServo block, its LeafSystems, and the pure functions under them.

Every LeafSystem lives in its own module and is a thin wrapper over pure
numpy/scipy/OpenCV functions that are tested without a simulator. Nothing here
reads ground truth: no module of ``uvs.systems`` imports the simulator side
(``uvs.diagrams``), which a test checks.
"""

from .feature_averager import FeatureAverager, FeatureAveragerConfig, average_still_frames
from .feature_detector import DetectorConfig, FeatureDetector, FeatureExtractor
from .feature_vectorizer import FeatureVectorizer, feature_vector
from .features import ImageFeatures, MarkAppearance, empty_features, servo_features
from .homography_estimator import (
    HomographyEstimate,
    HomographyEstimator,
    HomographyQuality,
    estimate_homographies,
)
from .jacobian_estimator import JacobianEstimate, JacobianEstimator, JacobianEstimatorConfig
from .phase import Phase
from .robot_kinematics import RobotKinematics
from .servo_config import ServoConfig
from .servo_controller import ServoController, ServoControllerConfig, servo_law
from .servo_feature_selector import ServoFeatureSelector
from .supervision import METHODS, SupervisorConfig, SupervisorStatus
from .supervisor import Supervisor
from .trajectory_generator import (
    PlanStatus,
    TrajectoryGenerator,
    TrajectoryGeneratorConfig,
    image_speed_bound,
    peak_image_rate,
    plan_duration,
    reference_velocity,
    time_scaling,
    time_scaling_peak_rate,
)
from .uncalibrated_servo import UncalibratedServo, taught_dither_offsets
from .vision_geometry import (
    DEFAULT_MAX_ROTATION_DEG,
    HandEyeEstimate,
    HandEyeRankWarning,
    HomographyFit,
    ImageTrajectoryPlan,
    InfiniteHomographyFit,
    estimate_hand_eye_term,
    estimate_homography,
    estimate_infinite_homography,
    fit_homography,
    fit_infinite_homography,
    infinite_homography_power,
    make_trajectory_plan,
    max_image_speed,
    normalize_infinite_homography,
    plan_camera_trajectory,
    plan_tool_trajectory,
    rotation_angle_deg,
    scale_homography,
    solve_hand_eye_term,
    vanishing_point,
)

#: The servo's LeafSystems (each in its own module) and the block that wires them.
LEAF_SYSTEMS = (
    FeatureAverager,
    FeatureDetector,
    FeatureVectorizer,
    HomographyEstimator,
    JacobianEstimator,
    ServoController,
    ServoFeatureSelector,
    Supervisor,
    TrajectoryGenerator,
)

__all__ = [name for name in dir() if not name.startswith("_")]
