# The video model: RTFs fitted on full-frame renders of configs/synthetic-video.yaml (yaw +-60, pitch +-30,
# roll +-20 deg, colour 640 x 480 frames, faces 80-300 px, textured backgrounds, hair / hand / microphone,
# webcam gamma, noise, JPEG, the current presets' lights plus environment-only light).
# facelight render-faces --config configs/synthetic-video.yaml --out runs/video-faces --workers 2
# facelight train --config configs/video.yaml --out runs/video
#   (train renders runs/video-faces itself first if it is missing or unfinished)
name: video
data:
  source: synthetic
  synthetic_dir: runs/video-faces
  render_config: configs/synthetic-video.yaml
  synthetic_landmarks: projected   # the mesh's own points (FaceMesh misses 19 % of these frames, see README)
  synthetic_landmark_noise: 0.01   # tracker-like jitter, eye distances
  head_pose: known                 # each render's light in the head frame with its known pose ...
  render_pose_frame: head          # ... the one head frame (sfm, the mesh's own frame, is the ablation: README)
  use_mask: true                   # drop positions on background, hair, hands, microphones
positions:
  frame: landmarks
  spacing: 0.05
  num_points: 800
  footprint: 0.06
fit:
  degree: 4
  ridge: 0.001
  black_level: 0.035
  runtime_gamma: 1.0               # linear model; facelight run linearises webcam frames with --gamma 2.2
estimator:
  solver: single
  min_light_response: 0.1          # search only lights the fitted transfer responds to (README: pose set 11.8 -> 9.6 mean)
