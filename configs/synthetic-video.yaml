# Synthetic faces for the video model (issue 10 item 3): full 640 x 480 colour frames as a webcam sees them.
# facelight render-faces --config configs/synthetic-video.yaml --out runs/video-faces --workers 2
#   (more faces: raise num_images and add --ray [ADDRESS]; a render resumes from its finished shards)
# then: facelight train --config configs/video.yaml --out runs/video
# Everything not listed is the default of facelight_torch.synth.config.SyntheticConfig (configs/synthetic.yaml).
seed: 300
num_images: 3000
images_per_identity: 4
shard_size: 100
detect_landmarks: true       # FaceMesh per render (kept for the detected/debiased training options)
camera:
  height: 480
  width: 640
  focal_px: 640.0            # the tracker's default focal max(W, H)
  face_width_px_range: [80, 300]   # face mask width (ear to ear), log-uniform; centre anywhere in the frame
  textured_background_prob: 0.8
  background_range: [0.02, 0.5]
  colour: true
  gamma_range: [1.8, 2.6]    # webcam response
  exposure_target_range: [0.3, 0.9]
  white_balance_jitter: 0.06
  shot_noise_range: [0.0, 0.006]
  read_noise_range: [0.002, 0.015]
  jpeg_prob: 0.8             # video compression
  jpeg_quality_range: [35, 92]
face:
  yaw_deg: 60.0
  pitch_deg: 30.0
  roll_deg: 20.0
  pose_frame: head           # about the tracker's frontal (the head frame), not the SFM mesh's
light:
  yale_prob: 0.3             # the current presets' lights ...
  sphere_prob: 0.25
  multi_prob: 0.25
  environment_prob: 0.2      # ... plus environment-only light (a broad window / sky lobe and weaker ones)
  coloured: true
occluders:
  hair_prob: 0.45
  hand_prob: 0.12
  microphone_prob: 0.12
