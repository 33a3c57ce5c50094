# The module ablation at the scale where the small SG-WAM acts (docs/replication.md): the
# committed examples/ladder/sgwam_small.yaml (backbone tiny-2d, K = 16 flow draws per chunk)
# trained 12,000 steps of 64 on the 40-task recovery store, geometry and world model each on
# or off, every trial evaluated closed loop on its final checkpoint (100 episodes a suite, the
# held-out layouts), so the table is `sgwam sweep show` / `sgwam sweep export`:
#   sgwam-dataset synth --out /data/ladder/store --episodes 2000 --image-size 128 \
#       --perturbation 0.05 --geometry-teacher 64
#   sgwam sweep submit examples/sweeps/small_module_ablation.yaml
#   sgwam sweep show <id>        # success and grasp per suite, with Wilson intervals
# Point dataset_url and teacher_cache_url at that store and the cache URL synth prints. A
# trial takes one GPU (about 620 s of H100 training at 1,070-1,450 samples/s when it ran
# alone); two side by side share one card.
name: small-module-ablation
method: grid
parameters:
  - path: geometry_enabled
    values: [false, true]
  - path: world_model_enabled
    values: [false, true]
max_concurrent_trials: 2
objective_metric: eval/success
objective_goal: maximize
base:
  name: sgwam-small
  world_size: 1
  device: cuda
  checkpoint_every: 2000
  dataset_url: /data/ladder/store
  # The URL synth prints: <store>/teacher-cache/<key id>.
  teacher_cache_url: /data/ladder/store/teacher-cache/KEY_ID
  training:
    backbone_preset: tiny-2d
    n_dynamics_tokens: 8
    lambda_geo: 0.1
    lambda_pred: 0.1
    latent_dim: 32
    predictor_depth: 2
    delta: 8
    horizon: 8
    expert_width: 128
    expert_depth: 4
    lr_vlm: 3.0e-4
    lr_modules: 5.0e-4
    lr_action_expert: 1.0e-3
    warmup_steps: 500
    total_steps: 12000
    batch_size: 64
    seed: 0
  overrides:
    # The rest of examples/ladder/sgwam_small.yaml.
    model.backbone.embedding_init_std: "1.0"
    model.geometry.teacher_dim: "64"
    model.world_model.heads: "2"
    model.action_expert.heads: "4"
    model.action_expert.tau_sampling: "{kind: beta, alpha: 1.5, beta: 1.0, s: 0.999}"
    model.action_expert.flow_samples: "16"
    model.action_expert.inference_noise_scale: "0.0"
    train.prefetch_batches: "6"
    data.image_size: "128"
    data.threads: "12"
  evaluation:
    episodes_per_task: 10
