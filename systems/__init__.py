"""LeafSystems of the servo and the pure functions under them.

Every LeafSystem lives in its own module and is a thin wrapper over pure
numpy/scipy/OpenCV functions that are tested without a simulator.
"""

# vision geometry and planning (issue 3)
from .homography_estimator import (
    HomographyEstimate,
    HomographyEstimator,
    HomographyQuality,
    estimate_homographies,
)
from .trajectory_generator import (
    PlanStatus,
    TrajectoryGenerator,
    TrajectoryGeneratorConfig,
    plan_duration,
    time_scaling,
    time_scaling_peak_rate,
)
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
