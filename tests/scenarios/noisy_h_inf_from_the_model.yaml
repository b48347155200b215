# Start 0015 of the noise study (models/studies/noise_levels.yaml) at 0.5 px, with its noise
# draw: IBUVS-C planned with H_inf from the rig's vanishing points on the version before,
# which the noise put far enough off that its camera travelled 4.53x its straight line.
# With H_inf from the camera model (fitted over the probe and the model rotations) it is
# 1.17x (ideal camera, kinematic arm).
name: noisy_h_inf_from_the_model
camera:
  width: 640
  height: 480
  focal_px: [295.431, 289.525]
  principal_px: [310.879, 251.226]
  supersampling: 2
  clip_near_m: 0.02
  clip_far_m: 6.0
hand_eye:
  xyz_m: [0.07385, 0.02894, -0.12889]
  rpy_deg: [-5.5076, -3.1562, 20.8175]
desired_camera:
  xyz_m: [0.6571, -0.3286, 1.15]
  rpy_deg: [180.0, 0.0, 0.0]
initial_offset:
  xyz_mm: [-8.736, 2.993, -3.721]
  rotvec_deg: [13.9395, -8.7776, -166.9067]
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
feature_noise_px: 0.5
seed: 1915048428
