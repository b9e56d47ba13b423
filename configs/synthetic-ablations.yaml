# Ablations of the sim-to-real report (python -m train.sim2real --out reports).
# Every ablation re-renders a small set = render_base + render + the ablation's render overrides (same seed),
# and re-fits it with configs/synthetic-only.yaml's training settings + train + the ablation's train overrides.
render_base: configs/synthetic-train-specular.yaml   # the default renderer (GGX specular on)
render:
  seed: 200                 # new identities and scenes, disjoint from the 6000-image training set's seed
  num_images: 1500
  images_per_identity: 4    # 375 identities
train: {}
ablations:
  baseline:
    description: default switches
  no-shadows:
    description: no cast shadows
    render: {render: {shadows: false}}
  no-specular:
    description: Lambert only
    render: {render: {specular: false}}
  no-albedo-variation:
    description: one uniform skin for all
    render:
      skin: {tone_range: [0.4, 0.4], redness_range: [0.0, 0.0], variation: 0.0, pore_noise: 0.0,
             brow_darkness_range: [0.0, 0.0], lip_darkness_range: [0.0, 0.0], freckles_prob: 0.0,
             stubble_prob: 0.0, makeup_prob: 0.0}
  linear-camera:
    description: gamma 1, no noise, no JPEG
    render:
      camera: {gamma_range: [1.0, 1.0], shot_noise_range: [0.0, 0.0], read_noise_range: [0.0, 0.0], jpeg_prob: 0.0}
  yale-lights-only:
    description: the 64 Yale directions only
    render: {light: {yale_prob: 1.0, sphere_prob: 0.0, multi_prob: 0.0}}
  random-lights-only:
    description: no Yale directions
    render: {light: {yale_prob: 0.0, sphere_prob: 0.5, multi_prob: 0.5}}
  few-identities:
    description: 30 identities x 50 images
    render: {images_per_identity: 50}
