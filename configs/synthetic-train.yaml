# Render config of the synthetic-only model's training set: 6000 images, 1500 identities x 4 images, the same
# scenes as configs/synthetic-train-specular.yaml (same seed) but diffuse skin (no GGX specular): the specular
# ablation of reports/sim2real.md transferred better to Yale B without it.
# facelight render-faces --config configs/synthetic-train.yaml --out runs/synthetic-train-diffuse --workers 2
# (facelight train --config configs/synthetic-only.yaml renders it itself when the folder is missing, ~5 min.)
# Everything not listed is the default of facelight_torch.synth.config.SyntheticConfig (configs/synthetic.yaml):
# grey 192 x 168 Yale-like framing, gamma 1.8-2.4, noise, 30 % JPEG, Lambert + subsurface, cast shadows, ambient
# occlusion, 40 % Yale B directions / 30 % uniform over the sphere / 30 % two or three lights, 90 % with a smooth
# environment.
seed: 100
num_images: 6000
images_per_identity: 4
shard_size: 250
detect_landmarks: true
render:
  specular: false
