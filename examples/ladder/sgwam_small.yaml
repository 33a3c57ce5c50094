# Rung 3 of the ladder (docs/replication.md): the small SG-WAM with a backbone that can
# localise (`tiny-2d`: every head dimension rotates, base 1e4, t/h/w sections [6, 5, 5]; the
# vision position embedding starts at the scale of its patch features), an expert of 4 blocks
# (2 cross-attending to the VLM context) trained on 16 flow draws per chunk, and the paper's
# inputs: both views and the instruction, no proprioception.
#
#   sgwam-dataset synth --out runs/ladder/store --episodes 2000 --image-size 128 --geometry-teacher 64
#   sgwam-trainer train --config examples/ladder/sgwam_small.yaml --out runs/ladder/sgwam \
#       --set data.teacher_cache=URL   # the teacher cache URL synth prints
model:
  kind: sgwam
  backbone: {preset: tiny-2d, embedding_init_std: 1.0}
  n_dynamics_tokens: 8
  geometry: {enabled: true, lambda: 0.1, teacher_dim: 64}
  world_model: {enabled: true, lambda: 0.1, latent_dim: 32, depth: 2, heads: 2, delta: 8}
  action_expert:
    horizon: 8
    action_dim: 7
    width: 128
    depth: 4
    heads: 4
    tau_sampling: {kind: beta, alpha: 1.5, beta: 1.0, s: 0.999}
    # 16 (τ, ε) draws per chunk against one VLM context: the same objective as the paper's one
    # draw, with grasp 30 % against 8 % in the moved one-scene check (docs/replication.md).
    flow_samples: 16
    inference_noise_scale: 0.0
optim:
  lr_vlm: 3.0e-4
  lr_modules: 5.0e-4
  lr_action_expert: 1.0e-3
  warmup_steps: 500
train:
  total_steps: 20000
  batch_size: 64
  seed: 0
  checkpoint_every: 2000
  # Batches built at once: one takes ~4x the model step on an H200 (docs/measurements.md).
  prefetch_batches: 6
data:
  kind: store
  url: runs/ladder/store
  image_size: 128
  threads: 2
