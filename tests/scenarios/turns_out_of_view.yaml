# Start 0292 of the domain study (models/studies/domain.yaml): a 128 deg turn about an axis
# 5 deg off the optical one, 0.15 m of translation, another camera (f 321 px) and mount. The
# straight line + geodesic of the camera in step (IBUVS-C's shortest plan) takes plate marks
# 9 px out of the image; the same line with the camera turned ~2 deg off its geodesic at
# mid-path keeps them in, with no detour (so does the same line and geodesic with the
# translation held back, rotation_lag < 0, in a plan ~2.4x as long).
name: turns_out_of_view
camera:
  width: 640
  height: 480
  focal_px: [320.965, 329.585]
  principal_px: [305.74, 238.3]
  supersampling: 2
  clip_near_m: 0.02
  clip_far_m: 6.0
hand_eye:
  xyz_m: [0.07912, 0.03816, -0.10214]
  rpy_deg: [-12.9649, -3.686, 18.3557]
desired_camera:
  xyz_m: [0.6571, -0.3286, 1.15]
  rpy_deg: [180.0, 0.0, 0.0]
initial_offset:
  xyz_mm: [-75.077, 1.923, -135.149]
  rotvec_deg: [10.6773, -21.9054, -125.7002]
target:
  model: target.sdf
  pose:
    xyz_m: [0.5, 0.45, -0.55]
    rpy_deg: [0.0, 0.0, 180.0]
robot:
  model: ur10e.urdf
  base_frame: base_link
  tool_frame: tool
  ik_seed_deg: [114.0, -87.0, -108.0, -85.0, 88.0, 189.0]
