# Rung 1 of the positive-control ladder (docs/replication.md): an MLP from the simulator's
# privileged state (gripper, every object's position, the task) to the 8 x 7 chunk. It shows
# that chunking, normalisation, execution and the grasp tolerance admit a learned policy.
#
#   sgwam-dataset synth --out runs/ladder/store --episodes 2000 --image-size 128
#   sgwam-trainer train --config examples/ladder/state_mlp.yaml --out runs/ladder/state_mlp
#   sgwam-policy eval runs/ladder/state_mlp/checkpoints/step-00004000 --episodes-per-task 10
model:
  kind: state_mlp
  action_expert: {horizon: 8, action_dim: 7}
  baseline: {hidden: 512, depth: 3, state_dim: 73}
optim:
  lr_action_expert: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 200
  min_lr_ratio: 0.01
train:
  total_steps: 4000
  batch_size: 256
  seed: 0
  checkpoint_every: 1000
data:
  kind: store
  url: runs/ladder/store
  # The views are neither read nor decoded; this only sizes what serving resizes.
  image_size: 32
  threads: 2
