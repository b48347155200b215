# A random start of the domain study (uvs sweep models/studies/domain.yaml, seed 20261215,
# sample 75): a 0.29 m move with little rotation, another camera and mount. With the
# plan's derivative as the feedforward of a command held over each 50 ms period, IBUVS-C's
# camera passed the end of its line by 4.6 mm (1.5 %) and came back.
name: long_translation
camera:
  width: 640
  height: 480
  focal_px: [283.126, 278.307]
  principal_px: [311.078, 249.191]
hand_eye:
  xyz_m: [0.04258, 0.05474, -0.0934]
  rpy_deg: [-12.1603, 1.2804, 21.758]
initial_offset:
  xyz_mm: [-34.373, 138.415, -253.459]
  rotvec_deg: [1.5609, -3.2517, 10.2458]
feature_noise_px: 0.0
seed: 1915048488
