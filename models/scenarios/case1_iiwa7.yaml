# The paper's Case I on the 7-DOF arm (iiwa7.urdf: KUKA LBR iiwa 7 R800 kinematics).
# Same camera, mount, taught view and offset as case1; the target sits lower and turned
# 30 deg so that the shorter arm reaches the taught and start poses with >= 26 deg of
# joint-limit margin all along the straight line.
# Lengths in m unless the key says mm, angles in degrees.
name: case1_iiwa7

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
  pose:                            # X_WT: on the floor, 0.65 m below the arm's base
    xyz_m: [0.50, 0.45, -0.65]
    rpy_deg: [0.0, 0.0, 210.0]
robot:
  model: iiwa7.urdf
  base_frame: iiwa_link_0
  tool_frame: tcp
  ik_seed_deg: [90.0, 13.0, 28.0, -93.0, -12.0, 84.0, 74.0]
