# The convergence domain (README "Where it converges") under noise: the same 300
# random admissible starts as domain.yaml (the same draws), at 0.5 px feature noise.
#   uvs sweep models/studies/domain_noise.yaml --out results/domain_noise
name: domain_noise
methods: [ibuvs, ibuvs-c, ibuvs-r]
base: case1            # the taught view and the station; the rest is drawn
samples: 300
seed: 20261215
admissible_only: true  # every mark seen at the start and the taught pose
vary:
  start_rotation:
    axis: optical      # about the optical axis ...
    angle_deg: {uniform: [-170, 170]}
    tilt_deg: {uniform: [0, 25]}   # ... then tilted up to 25 deg
  start_translation:
    length_m: {uniform: [0, 0.3]}
    direction: random
  camera:
    focal_px: {uniform: [240, 340]}
    aspect: {uniform: [0.97, 1.03]}
    principal_offset_px: {uniform: [-15, 15]}
  hand_eye:            # a random mount around the station's
    offset_m: {uniform: [-0.03, 0.03]}
    rotation_deg: {uniform: [-10, 10]}
  feature_noise_px: 0.5
