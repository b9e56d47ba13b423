# Synthetic training faces (facelight render-faces --config configs/synthetic.yaml --out DIR --workers 2).
# Every key is optional; these are the defaults of facelight_torch.synth.config.SyntheticConfig.
seed: 0
num_images: 20000          # 2500 identities x 8 images
images_per_identity: 8
shard_size: 256
detect_landmarks: true     # run FaceMesh on every render (NaN rows where it finds no face)
compress: true
camera:
  height: 192              # Cropped Yale B size (H x W)
  width: 168
  focal_px: 1500.0         # ~1 m from the face at the Yale framing below
  distance_mm: null        # null: distance from interocular_px; a number fixes the distance instead
  interocular_px: 97.0     # eye-centre distance in Yale crops (FaceMesh, frontal light)
  eye_center_px: [84.7, 49.5]
  shift_jitter_px: 2.0
  scale_jitter: 0.04
  colour: false            # false: grey like Yale B (stored as 3 equal BGR channels)
  gamma_range: [1.8, 2.4]
  exposure_target_range: [0.4, 0.9]
  exposure_jitter: 0.25
  max_gain: 5.0
  white_balance_jitter: 0.04
  shot_noise_range: [0.0, 0.004]
  read_noise_range: [0.001, 0.008]
  jpeg_prob: 0.3
  jpeg_quality_range: [60, 95]
  background_range: [0.0, 0.35]
  face_width_px_range: null  # full frames: face width in px [lo, hi] and its centre anywhere (configs/synthetic-video.yaml)
  textured_background_prob: 0.0
face:
  shape_sigma: 1.0
  num_shape_coeffs: 63
  expression_prob: 0.6
  expression_max: 1.0
  yaw_deg: 8.0
  pitch_deg: 6.0
  roll_deg: 4.0
  pose_frame: sfm          # or head: about the head frame's frontal (face/head_frame.py)
skin:
  tone_range: [0.0, 1.0]
  redness_range: [-0.08, 0.12]
  variation: 0.1
  pore_noise: 0.03
  brow_darkness_range: [0.35, 0.8]
  lip_darkness_range: [0.1, 0.35]
  freckles_prob: 0.2
  stubble_prob: 0.25
  makeup_prob: 0.25
  specular_range: [0.5, 1.6]
  roughness_range: [0.3, 0.6]
  subsurface_range: [0.3, 1.0]
light:
  yale_prob: 0.4           # one of the 64 Yale B directions
  sphere_prob: 0.3         # one direction uniform over the sphere (also behind the head)
  multi_prob: 0.3          # two or three lights
  intensity_range: [0.6, 1.0]
  secondary_range: [0.2, 1.0]
  env_prob: 0.9
  ambient_range: [0.02, 0.35]
  env_lobes_max: 2
  lobe_range: [0.0, 0.3]
  coloured: false          # tinted lights (needs camera.colour)
  tint: 0.15
  environment_prob: 0.0    # a fourth mode: environment light only (a broad main lobe + weaker ones, no delta light)
  environment_lobes_range: [1, 4]
occluders:                 # drawn over face and background, lit by the scene's light, removed from the mask
  hair_prob: 0.0
  hand_prob: 0.0
  microphone_prob: 0.0
render:
  subdivide: 1
  shadows: true
  specular: true
  subsurface: true
  ambient_occlusion: true
  ao_directions: 32
