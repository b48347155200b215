# Start 16 of models/studies/noise_levels.yaml at 0.5 px (its noise draw, seed included).
# The camera model placed rig edge E7's midpoint so badly that its J row predicted +-270 px
# for REFINE's dither, which moved it +-3 px: that row made each cycle's noise 24 px per
# frame, REFINE averaged all 60 cycles as noise and IBUVS-R ended 8.2 mm off (IBUVS-C 1.15
# mm). REFINE now leaves out the rows J does not explain: 0.27 mm / 0.23 mm.
name: refine_row_j_does_not_explain
camera:
  width: 640
  height: 480
  focal_px:
  - 278.327
  - 285.406
  principal_px:
  - 318.45
  - 242.945
  supersampling: 2
  clip_near_m: 0.02
  clip_far_m: 6.0
hand_eye:
  xyz_m:
  - 0.08077
  - 0.04445
  - -0.08929
  rpy_deg:
  - -10.0443
  - 9.5125
  - 17.4373
desired_camera:
  xyz_m:
  - 0.6571
  - -0.3286
  - 1.15
  rpy_deg:
  - 180.0
  - 0.0
  - 0.0
initial_offset:
  xyz_mm:
  - 25.615
  - 76.968
  - 50.506
  rotvec_deg:
  - 10.5475
  - 9.4074
  - 1.7013
target:
  model: target.sdf
  pose:
    xyz_m:
    - 0.5
    - 0.45
    - -0.55
    rpy_deg:
    - 0.0
    - 0.0
    - 180.0
robot:
  model: ur10e.urdf
  base_frame: base_link
  tool_frame: tool
  ik_seed_deg:
  - 114.0
  - -87.0
  - -108.0
  - -85.0
  - 88.0
  - 189.0
simulation:
  time_step_s: 0.001
  position_gain: 400.0
  velocity_gain: 40.0
  command_ramp_s: 0.0
  acceleration_limit: 10.0
  speed_limit_fraction: 0.97
servo:
  rate_hz: 20.0
  plan_off_plane: false
  detector:
    min_chroma: 0.08
    min_saturation: 0.25
    hue_tolerance_deg: 7.0
    min_area_px: 4
    max_area_fraction: 0.05
    min_point_solidity: 0.8
    max_point_elongation: 3.0
    min_edge_elongation: 2.5
    border_px: 1.0
    weight_radius_px: 2
  gate:
    enabled: true
    outlier_px: 4.0
    max_outliers: 2
  jacobian:
    method: model
    space: tool
    broyden_gain: 0.5
    forgetting: 0.98
    process_noise: 1.0
    measurement_noise_px: 0.5
    min_joint_step_rad: 0.001
    min_twist_step: 0.001
    initial_covariance: 10000.0
    max_covariance: 1000000000.0
    max_condition: 1000000.0
    model_refit_period_s: 0.5
    model_refit_growth: 0.5
    model_refit_tolerance_px: 0.1
    model_max_rms_px: 1.5
    model_loss_scale_px: 0.5
    model_sample_step: 0.001
    model_max_samples: 300
    model_iterations: 60
    model_refit_iterations: 8
  controller:
    gain: 1.0
    settle_gain: null
    sigma_threshold: 2.0
    max_damping: 2.0
    max_feature_speed_px_per_s: .inf
    min_valid_points: 4
    error_filter_s: 0.25
    noise_gain_px: 0.3
    null_space_gain: 0.5
  planner:
    max_image_speed_px_per_s: 60.0
    min_duration_s: 3.0
    time_scaling: quintic
    max_rotation_deg: 175.0
    keep_in_view_px: 10.0
    visibility: true
    velocity: period
  supervisor:
    time_limit_s: 120.0
    probe_step_deg: 1.5
    probe_leg_s: 0.4
    probe_noise_px: 0.25
    probe_max_step_deg: 6.0
    calibration_axes:
    - - 0.0
      - 0.0
      - 1.0
    - - 1.0
      - 0.0
      - 0.0
    calibration_angle_deg: 25.0
    min_calibration_angle_deg: 8.0
    calibration_rate_deg_per_s: 30.0
    keep_in_view_px: 15.0
    motion_gain: 5.0
    max_motion_speed_rad_s: 0.6
    rest_speed_rad_s: 0.002
    rest_joint_tol_rad: 5.0e-05
    rest_pose_tol_m: 2.0e-05
    rest_angle_tol_rad: 5.0e-05
    move_timeout_s: 10.0
    min_visible_points: 5
    lost_hold_s: 3.0
    frame_timeout_s: 0.2
    max_frozen_s: 1.0
    frozen_motion_px: 0.5
    replan_error_px: 5.0
    replan_border_px: 5.0
    replan_min_interval_s: 1.0
    settle_enter_px: 2.0
    converged_rms_px: 0.15
    settle_hold_s: 0.5
    settle_timeout_s: 10.0
    lost_feature_steps: 3
    left_image_px: 15.0
    diverge_factor: 1.5
    diverge_margin_px: 10.0
    diverge_s: 1.5
    max_condition: 10000.0
    replan_period_s: 0.0
    replan_min_remaining_s: 1.0
    refine_cycles: 60
    refine_samples: 16
    refine_amplitude_deg: 0.25
    refine_gain: 0.8
    refine_tolerance_px: 0.02
    refine_noise_ratio: 3.0
    hand_eye_source: auto
    hand_eye_model_max_rms_px: 3.0
    plan_hold_s: 0.5
  averager:
    max_frames: 10
    still_rms_px: 2.0
feature_noise_px: 0.5
seed: 1915048429
visibility_margin_px: 3.0
teach_frames: 100
faults: []
