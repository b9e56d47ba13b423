# The synthetic-only model (models/synthetic-only.npz): RTFs fitted on renders only, it never saw a real face.
# facelight train --config configs/synthetic-only.yaml --out runs/synthetic-only
#   (renders runs/synthetic-train from configs/synthetic-train.yaml first if it is missing, ~5 min on 2 cores)
# then:  cp runs/synthetic-only/model.npz models/synthetic-only.npz
#        facelight evaluate yale --model models/synthetic-only.npz --json runs/synthetic-only/yale.json
# Positions, footprint, degree and solver are those of configs/yale.yaml, so the two models differ only in data.
name: synthetic-only
data:
  source: synthetic
  synthetic_dir: runs/synthetic-train
  render_config: configs/synthetic-train.yaml
  synthetic_landmarks: detected   # FaceMesh on the renders: the registration real images get (see reports/sim2real.md)
positions:
  frame: landmarks
  spacing: 0.05
  num_points: 600
  footprint: 0.06
fit:
  degree: 4
  ridge: 0.001
  black_level: 0.035
  runtime_gamma: 1.0              # the model runs on linear images (Yale B); renders are linearised by their own gamma
estimator:
  solver: single
