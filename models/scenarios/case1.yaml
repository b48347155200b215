# The paper's Case I: both classical IBUVS and the planned methods should converge
# (Fu et al., Sec. IV). Lengths in m unless the key says mm, angles in degrees.
name: case1

# Public keys -----------------------------------------------------------------
camera:
  width: 640
  height: 480
  focal_px: [280.0, 280.0]        # ~98 x 81 deg field of view (wide angle)
  principal_px: [320.0, 240.0]
hand_eye:                          # camera pose C in the tool frame F (X_FC)
  xyz_m: [0.06, 0.04, -0.10]
  rpy_deg: [-8.0, 6.0, 15.0]
initial_offset:                    # start tool pose in the desired tool frame (X_F1F0)
  xyz_mm: [-250.0, -100.0, 100.0]
  rotvec_deg: [10.0, -10.0, 60.0]
feature_noise_px: 0.0
seed: 0

# Scene (simulator side) -------------------------------------------------------
desired_camera:                    # camera pose in the target frame at the taught image
  xyz_m: [0.6571, -0.3286, 1.15]   # 1.15 m above the plate, target seen off centre
  rpy_deg: [180.0, 0.0, 0.0]       # looking straight down
target:
  model: target.sdf
  pose:                            # X_WT: on the floor, 0.55 m below the arm's base
    xyz_m: [0.50, 0.45, -0.55]
    rpy_deg: [0.0, 0.0, 180.0]
