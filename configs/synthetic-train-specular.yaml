# The first training set of the synthetic-only model, with the renderer's GGX specular on (the render-faces
# default): 6000 images, 1500 identities x 4 images. Kept for the report's "with specular" row and as the base of
# the ablations (configs/synthetic-ablations.yaml), whose no-specular result led to configs/synthetic-train.yaml.
# facelight render-faces --config configs/synthetic-train-specular.yaml --out runs/synthetic-train --workers 2
# Everything not listed is the default of facelight_torch.synth.config.SyntheticConfig (configs/synthetic.yaml):
# grey 192 x 168 Yale-like framing, gamma 1.8-2.4, noise, 30 % JPEG, Lambert + GGX + subsurface, cast shadows,
# ambient occlusion, 40 % Yale B directions / 30 % uniform over the sphere / 30 % two or three lights, 90 % with a
# smooth environment.
seed: 100
num_images: 6000
images_per_identity: 4
shard_size: 250
detect_landmarks: true
