# The video model's renders plus the 28 Cropped Yale B subjects in one closed-form fit (data.source mixed).
# facelight render-faces --config configs/synthetic-video.yaml --out runs/video-faces --workers 2
# facelight train --config configs/video-yale.yaml --out runs/video-yale   (4-fold CV over the Yale B subjects)
name: video-yale
data:
  source: mixed
  synthetic_dir: runs/video-faces
  render_config: configs/synthetic-video.yaml
  synthetic_landmarks: projected
  synthetic_landmark_noise: 0.01
  head_pose: known                 # renders: known pose (render_pose_frame); Yale B: tracked subject poses
  render_pose_frame: sfm
  use_mask: true
  landmarks: subject               # Yale B: per-subject median landmarks, as configs/refine-headpose.yaml
positions:
  frame: landmarks
  spacing: 0.05
  num_points: 800
  footprint: 0.06
fit:
  degree: 4
  ridge: 0.001
  black_level: 0.035
  runtime_gamma: 1.0
estimator:
  solver: single
cv:
  folds: 4
