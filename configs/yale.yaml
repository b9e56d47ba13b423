# The closed-form recipe with camera-frame lights: RTFs fitted on all 28 Cropped Yale B subjects (real photographs,
# single lights). The bundled default model is configs/refine-headpose.yaml (README, "The bundled models").
# Run: facelight train --config configs/yale.yaml --out runs/yale (CV printed)
name: yale-default
data:
  source: yale            # Cropped Extended Yale B from $FACELIGHT_SHARED/data/CroppedYale
  landmarks: subject      # median FaceMesh landmarks per subject (one still pose per subject)
positions:
  frame: landmarks        # registered by the 468 FaceMesh landmarks (alternative: eyes, the paper's baseline)
  spacing: 0.05           # dense candidate grid, in eye distances
  num_points: 800         # J kept by the reliability (percentile) rule (of about 1000 candidates)
  footprint: 0.06         # sampling radius, in eye distances
fit:
  degree: 4               # RTFs to L=4: the parametric solvers are not hurt by the ill-conditioning of high L
  ridge: 0.001
  black_level: 0.035
estimator:
  solver: single          # ambient + one directional light, global search over the sphere
cv:
  folds: 4                # subject-disjoint cross-validation, printed and written to cv.json
