model:
  kind: sgwam
  backbone:
    preset: tiny-2d
    pretrained: null
    embedding_init_std: 1.0
    tokenizer:
      kind: bytes
  n_dynamics_tokens: 8
  geometry:
    enabled: false
    lambda: 0.1
    teacher_dim: 64
    projector_hidden: null
  world_model:
    enabled: false
    lambda: 0.1
    latent_dim: 32
    depth: 2
    heads: 2
    delta: 8
    ema_momentum: 0.999
    null_actions: false
  action_expert:
    horizon: 8
    action_dim: 7
    width: 128
    depth: 4
    heads: 4
    interleave_self_attention: true
    tau_sampling:
      kind: beta
      alpha: 1.5
      beta: 1.0
      s: 0.999
    flow_samples: 16
    inference_steps: 10
    inference_noise_scale: 0.0
  baseline:
    hidden: 512
    depth: 3
    state_dim: 73
    random_shift: 4
    channels:
    - 32
    - 64
    - 128
    groups: 8
    keypoints: 32
    proprio_dim: 0
    text_dim: 64
    text_buckets: 4096
optim:
  lr_vlm: 0.0003
  lr_modules: 0.0005
  lr_action_expert: 0.001
  dynamics_tokens_group: modules
  weight_decay: 1e-8
  adamw:
    beta1: 0.9
    beta2: 0.95
    eps: 1e-8
    weight_decay: 1e-8
    implementation: auto
  grad_clip_norm: 1.0
  warmup_steps: 500
  min_lr_ratio: 0.039999999999999994
train:
  total_steps: 12000
  batch_size: 64
  seed: 0
  checkpoint_every: 500
  max_nonfinite_steps: 10
  checkpoint_retention:
    keep_last: 2
    keep_best: null
  precision: fp32
  prefetch_batches: 6
  preprocess_on_device: true
  pad_tokens_to_multiple: 1
  activation_checkpointing: off
data:
  kind: store
  url: runs/ladder/store
  image_size: 128
  threads: 12
  normalization: minmax
  augmentation:
    photometric: false
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    spatial: false
    crop_scale: 0.95
    main_view_spatial_allowed: false
  teacher_cache: runs/ladder/store/teacher-cache/80833f30c68b52d7
  teacher_sha256: null
