# Start 0172 of the domain study (models/studies/domain.yaml): a 51 deg turn over 18 mm of
# tool translation, another camera (f 250 px) and mount. The plan turns the image fast
# (the 3 s minimum duration) and its marks move on arcs. With the feedforward taken at the
# start of each 50 ms control period and mapped through J there, the held command fell
# 0.57 px behind the plan and IBUVS-R's tool path was 1.021 x its line; with both taken at
# the middle of the period (the midpoint rule) 0.05 px and 1.0004.
name: fast_turn_short_line
camera:
  width: 640
  height: 480
  focal_px: [249.731, 251.236]
  principal_px: [324.108, 229.746]
  supersampling: 2
  clip_near_m: 0.02
  clip_far_m: 6.0
hand_eye:
  xyz_m: [0.05863, 0.05794, -0.12969]
  rpy_deg: [-4.4231, 11.3022, 8.3424]
desired_camera:
  xyz_m: [0.6571, -0.3286, 1.15]
  rpy_deg: [180.0, 0.0, 0.0]
initial_offset:
  xyz_mm: [-16.157, -4.43, 5.683]
  rotvec_deg: [-12.707, -6.4047, 49.3376]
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
