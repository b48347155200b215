# Start 0021 of the noise study (models/studies/noise_levels.yaml) at 0.5 px of feature noise, with
# its noise draw (seed): a 53 deg turn tilted 13 deg, 0.11 m of translation, another camera (f 273
# px) and mount. The first probe's camera model cannot be fitted ("puts a fixed point behind it");
# J then came from the probe's noisy samples alone and IBUVS-C crawled from re-plan to re-plan
# until the 120 s limit (IBUVS-R: a calibration rotation reached only 7 deg in view). A model that
# is not fitted now repeats the probe at its largest amplitude, as a noisy one does.
name: probe_model_not_fitted
camera:
  clip_far_m: 6.0
  clip_near_m: 0.02
  focal_px: [272.543, 278.221]
  height: 480
  principal_px: [323.805, 245.025]
  supersampling: 2
  width: 640
hand_eye:
  rpy_deg: [-5.4836, -3.0938, 17.2925]
  xyz_m: [0.05913, 0.03789, -0.08566]
desired_camera:
  rpy_deg: [180.0, 0.0, 0.0]
  xyz_m: [0.6571, -0.3286, 1.15]
initial_offset:
  rotvec_deg: [8.7942, 8.275, 53.2964]
  xyz_mm: [42.751, 89.804, 42.905]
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
feature_noise_px: 0.5
seed: 1915048434
