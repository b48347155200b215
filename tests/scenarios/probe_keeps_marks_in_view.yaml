# Start 0016 of the noise study (models/studies/noise_levels.yaml) at 1.0 px of feature noise, with
# its noise draw (seed): the target near the image's left border (P3 55 px in). The probe repeated
# at 6 deg under this noise turned P3 out of view ("feature lost: P3"); each joint's repeated probe
# now turns to the side, and by the amplitude, that the first probe's J predicts keeps every mark
# in view.
name: probe_keeps_marks_in_view
camera:
  clip_far_m: 6.0
  clip_near_m: 0.02
  focal_px: [278.327, 285.406]
  height: 480
  principal_px: [318.45, 242.945]
  supersampling: 2
  width: 640
hand_eye:
  rpy_deg: [-10.0443, 9.5125, 17.4373]
  xyz_m: [0.08077, 0.04445, -0.08929]
desired_camera:
  rpy_deg: [180.0, 0.0, 0.0]
  xyz_m: [0.6571, -0.3286, 1.15]
initial_offset:
  rotvec_deg: [10.5475, 9.4074, 1.7013]
  xyz_mm: [25.615, 76.968, 50.506]
target:
  model: target.sdf
  pose:
    rpy_deg: [0.0, 0.0, 180.0]
    xyz_m: [0.5, 0.45, -0.55]
robot:
  base_frame: base_link
  ik_seed_deg: [114.0, -87.0, -108.0, -85.0, 88.0, 189.0]
  model: ur10e.urdf
  tool_frame: tool
feature_noise_px: 1.0
seed: 1915048429
