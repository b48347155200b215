# A random start of the domain study (uvs sweep models/studies/domain.yaml, sample 15):
# 167 deg about the optical axis, tilted, and only 10 mm of tool translation, another
# camera and mount. IBUVS-R's tool bowed 3 mm off that line (path 1.2 x) when the camera
# model let the rig edges' image midpoints pull its mount estimate (6 mm off).
name: large_rotation_short_line
camera:
  width: 640
  height: 480
  focal_px: [295.431, 289.525]
  principal_px: [310.879, 251.226]
hand_eye:
  xyz_m: [0.07385, 0.02894, -0.12889]
  rpy_deg: [-5.5076, -3.1562, 20.8175]
initial_offset:
  xyz_mm: [-8.736, 2.993, -3.721]
  rotvec_deg: [13.9395, -8.7776, -166.9067]
feature_noise_px: 0.0
seed: 1915048428
