# configs/refine-headpose.yaml (the default model's recipe) with RTFs of SH degree 6 instead of 4.
# Run: facelight train --config configs/refine-headpose-l6.yaml --out runs/refine-headpose-l6 (about 6 min: CV + fit)
# Degree 6 was chosen by a nested CV (python -m train.nested_cv --config configs/refine-headpose.yaml --key fit.degree
# --values 4 5 6 --out DIR: an inner 3-fold CV over each outer fold's training subjects picked 6 in all four outer
# folds); the outer CV: pooled 6.52 -> 6.27 deg, median 5.34 -> 5.07, per-image (pull removed) 6.97 -> 6.65. It is
# NOT the default: on the independent plain renders (facelight evaluate poses) its all-subject fit is worse at
# turned heads (|yaw| 45: 13.6 against 10.9 deg; reports/bench/hard_cases.md, issue 13 round 8). For frontal faces.
name: yale-refined-headpose-l6
data:
  source: yale
  landmarks: subject
  head_pose: tracked       # each subject's light in the head frame (train/head_pose.py)
positions:
  frame: landmarks
  spacing: 0.05
  num_points: 800
  footprint: 0.06
fit:
  degree: 6               # 49 SH coefficients per position (the default recipe: 4)
  ridge: 0.001
  black_level: 0.035
estimator:
  solver: single
  # the refinement grid 4x denser (1.1 deg; issue 13 round 6): CV pooled 6.557 -> 6.52 (this recipe re-fitted with
  # it: 6.53), demo raw frame-to-frame 1.66 -> 1.19 deg; its graph computes the fine rows' SH (1.6 MiB, not 4.0)
  fine_factor: 64
refine:
  enabled: true
  steps: 300
  lr: 0.001               # Adam on T (entries ~0.1-1)
  anchor: 1.0             # ||T - T0||^2 / ||T0||^2
  light_weight: 1.0       # 1 - cos(soft-argmin direction, true direction), labelled faces
  photometric_weight: 0.02 # Charbonnier (kornia) of T E vs observed, in noise units, labelled faces
  unlabeled_weight: 0.0   # the same on unlabeled faces (refine.unlabeled_subjects)
  temperature: 0.05
  batch_size: 128
cv:
  folds: 4                # subject-disjoint; compare with configs/yale.yaml (the same without refinement)
