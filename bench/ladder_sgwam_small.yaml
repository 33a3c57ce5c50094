# The ladder's small SG-WAM (examples/ladder/sgwam_small.yaml's model) on generated two-view
# 128 px demonstrations with stand-in teacher features, for `sgwam-trainer bench --config`;
# six batches built at once, as the ladder's config.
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
    inference_noise_scale: 0.0
train:
  prefetch_batches: 6
data:
  kind: synthetic
  episodes: 64
  image_size: 128
  seed: 0
