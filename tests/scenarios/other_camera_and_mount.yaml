# A different camera (K), a different hand-eye mount and a different start than the
# built-in cases: the servo must work on it with no code change (it never reads them).
name: other_camera_and_mount
camera:
  width: 640
  height: 480
  focal_px: [300.0, 292.0]
  principal_px: [331.0, 236.5]
hand_eye:
  xyz_m: [-0.05, 0.07, -0.09]
  rpy_deg: [6.0, -9.0, -30.0]
initial_offset:
  xyz_mm: [-163.0, 134.0, 219.0]
  rotvec_deg: [3.0, -39.0, -35.0]
feature_noise_px: 0.0
seed: 7
