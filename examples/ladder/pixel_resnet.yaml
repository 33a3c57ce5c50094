# Rung 2 of the positive-control ladder (docs/replication.md): both views through small
# GroupNorm ResNets with spatial-softmax keypoints (robomimic / Diffusion Policy style) and a
# learned instruction embedding, to the same chunk head as the state MLP. It shows the suites
# are learnable from pixels and the demonstrations.
#
#   sgwam-trainer train --config examples/ladder/pixel_resnet.yaml --out runs/ladder/pixel
#   sgwam-policy eval runs/ladder/pixel/checkpoints/step-00020000 --episodes-per-task 10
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
