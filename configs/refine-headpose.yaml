# End-to-end refinement of the RTF layer after the closed-form Yale B fit (train/refine.py).
# Run: facelight train --config configs/refine-headpose.yaml --out runs/refine-headpose
# Experiment (subject-disjoint before/after): python -m train.refine_study --evaluate --config configs/refine-headpose.yaml
name: yale-refined-headpose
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
  degree: 4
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
