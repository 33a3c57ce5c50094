# The small SG-WAM of scripts/gpu-long-run.sh: the tiny backbone with unit-scale token
# embeddings, N_q = 8, lambda_geo = lambda_pred = 0.1 against the simulator's geometry
# teacher (64-d), an expert of 4 blocks of width 128 with interleaved self-attention and
# tau ~ Beta(1.5, 1). The script sets the run's length, batch, store and teacher cache:
#
#   sgwam-trainer train --config examples/long-run/sgwam_small.yaml --out runs/long \
#       --set train.total_steps=N --set train.checkpoint_every=N --set optim.warmup_steps=W \
#       --set train.batch_size=B --set data.url=STORE --set data.teacher_cache=URL
model:
  backbone: {preset: tiny, embedding_init_std: 1.0}
  n_dynamics_tokens: 8
  geometry: {enabled: true, lambda: 0.1, teacher_dim: 64}
  world_model: {enabled: true, lambda: 0.1, latent_dim: 32, depth: 2, heads: 2, delta: 8, ema_momentum: 0.999}
  action_expert:
    horizon: 8
    action_dim: 7
    width: 128
    depth: 4
    heads: 4
    interleave_self_attention: true
    tau_sampling: {kind: beta, alpha: 1.5, beta: 1.0, s: 0.999}
    inference_steps: 10
optim:
  lr_vlm: 3.0e-4
  lr_modules: 5.0e-4
  lr_action_expert: 1.0e-3
  warmup_steps: 500
train:
  total_steps: 10000
  batch_size: 64
  seed: 0
  checkpoint_every: 10000
  precision: fp32
data: {kind: store, url: runs/long/store, image_size: 128, threads: 8}
