# A small colour dataset for tests and quick looks (512 images, coloured lights).
seed: 1
num_images: 512
images_per_identity: 8
shard_size: 128
camera:
  colour: true
light:
  coloured: true
