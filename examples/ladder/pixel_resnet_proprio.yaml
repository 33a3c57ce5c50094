# Rung 2b of the ladder (docs/replication.md): the pixel baseline of pixel_resnet.yaml that
# also reads the 8-D proprio state (gripper pose and opening), as robomimic's image policies
# do. Still no object positions: where to go comes from the views.
#
#   sgwam-trainer train --config examples/ladder/pixel_resnet_proprio.yaml --out runs/ladder/pixel-proprio
model:
  kind: pixel_resnet
  action_expert: {horizon: 8, action_dim: 7}
  baseline:
    hidden: 512
    depth: 2
    random_shift: 4
    channels: [32, 64, 128]
    groups: 8
    keypoints: 32
    proprio_dim: 8
    text_dim: 64
    text_buckets: 4096
optim:
  lr_action_expert: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 500
  min_lr_ratio: 0.01
train:
  total_steps: 20000
  batch_size: 64
  seed: 0
  checkpoint_every: 2000
data:
  kind: store
  url: runs/ladder/store
  image_size: 84
  threads: 2
