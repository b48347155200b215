# Faults on random starts (README "Faults and bad input"): 60 random admissible starts
# like the domain study's (smaller rotations and translations), each with an outlier of
# 10-50 px on one or two marks for 2 s, a push of 2-4 deg and a 0.5 s frozen camera,
# all during TRACK, exact features otherwise.
#   uvs sweep models/studies/faults.yaml --out results/faults
name: faults
methods: [ibuvs-c, ibuvs-r]
base: case1
samples: 60
seed: 20261216
admissible_only: true
vary:
  start_rotation:
    axis: optical
    angle_deg: {uniform: [-120, 120]}
    tilt_deg: {uniform: [0, 20]}
  start_translation:
    length_m: {uniform: [0.05, 0.25]}
    direction: random
  camera:
    focal_px: {uniform: [240, 340]}
    aspect: {uniform: [0.97, 1.03]}
    principal_offset_px: {uniform: [-15, 15]}
  hand_eye:
    offset_m: {uniform: [-0.03, 0.03]}
    rotation_deg: {uniform: [-10, 10]}
  faults:
    - kind: outlier
      features: {choose: 2, from: [dot_0, dot_1, dot_2, dot_3, dot_4, dot_5, dot_6, dot_7]}
      offset_px: {uniform: [10, 50]}
      phase: track
      after_s: {uniform: [0.3, 1.5]}
      duration_s: 2.0
    - kind: push
      joint_offsets_deg: {uniform: [2, 4]}
      phase: track
      after_s: {uniform: [2.0, 4.0]}
    - kind: freeze_frames
      phase: track
      after_s: {uniform: [4.5, 6.0]}
      duration_s: 0.5
