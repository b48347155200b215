# Start 0282 of the domain study (models/studies/domain.yaml): a 136 deg turn about an axis
# 3 deg off the optical one, 0.11 m of translation, another camera (f 334 px, principal
# point 14 px off) and mount. The shortest plan of either frame takes marks tens of px out
# of the image and no retiming keeps them in. The planner of the version before backed away
# along the optical axis (IBUVS-C path 3.38x its line, IBUVS-R 5.02x); now the camera turns
# off its geodesic on the way (~5-6 deg at mid-path, in step) and the frame keeps its line.
name: looks_back_at_the_target
camera:
  width: 640
  height: 480
  focal_px: [333.527, 338.516]
  principal_px: [317.99, 226.52]
  supersampling: 2
  clip_near_m: 0.02
  clip_far_m: 6.0
hand_eye:
  xyz_m: [0.06214, 0.04823, -0.07232]
  rpy_deg: [-15.7157, 14.231, 10.8556]
desired_camera:
  xyz_m: [0.6571, -0.3286, 1.15]
  rpy_deg: [180.0, 0.0, 0.0]
initial_offset:
  xyz_mm: [3.884, 104.524, 12.204]
  rotvec_deg: [-26.49, -45.5356, -125.619]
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
