# The small-scale replication of the paper's ablations on the synthetic LIBERO-shaped suites:
# one base job, and the sweeps over it that `sgwam replicate` runs on a local cluster
# (scripts/replicate-ablations.sh is its wrapper; docs/replication.md the protocol).
#
#   sgwam replicate examples/replication/ablations.yaml --out runs/replication --steps 2000
#
# `base` is a job in the job-file format (proto field names of sgwam.v1.JobSpec).
# `sgwam replicate` sets on it what depends on the run: the store and its teacher cache,
# the device, total_steps, warmup_steps (total / 20), batch_size, checkpoint_every, and any
# --set KEY=VALUE override. Each sweep is a grid (the sweep-file format without `base`);
# `variants` names its trials, by index in grid order (the first parameter varies slowest),
# in the order the tables list them.
base:
  name: replication
  world_size: 1
  device: cpu
  training:
    backbone_preset: tiny
    n_dynamics_tokens: 8
    geometry_enabled: true
    world_model_enabled: true
    null_actions: false
    lambda_geo: 0.1
    lambda_pred: 0.1
    lr_vlm: 3.0e-4
    lr_modules: 5.0e-4
    lr_action_expert: 1.0e-3
    seed: 0
  overrides:
    # The simulator's geometry teacher (sgwam-dataset synth --geometry-teacher 64) and the
    # store's 128 x 128 frames.
    model.geometry.teacher_dim: "64"
    data.image_size: "128"
    data.threads: "2"
# The action loss: the one loss every variant shares (the total sums different terms).
objective_metric: loss/act
objective_goal: minimize
# The sweeps run when --sweeps names none.
default_sweeps: [modules, tokens, null_action]
# The variant whose architecture the random-weight floor is evaluated with (when that sweep
# runs; else the first trial's).
floor: SG-WAM
sweeps:
  # Geometric supervision x self-guided world modelling (the paper's module ablation).
  - name: modules
    method: grid
    parameters:
      - path: geometry_enabled
        values: [false, true]
      - path: world_model_enabled
        values: [false, true]
    max_concurrent_trials: 4
    variants:
      - {trial: 3, name: SG-WAM}
      - {trial: 1, name: no geo}
      - {trial: 2, name: no WM}
      - {trial: 0, name: neither}
  # The number of dynamics tokens N_q (8 is the full model).
  - name: tokens
    method: grid
    parameters:
      - path: n_dynamics_tokens
        values: [1, 4, 16]
    max_concurrent_trials: 3
    variants:
      - {trial: 0, name: N_q=1}
      - {trial: 1, name: N_q=4}
      - {trial: 2, name: N_q=16}
  # The world model predicts from null actions instead of the real ones.
  - name: null_action
    method: grid
    parameters:
      - path: null_actions
        values: [true]
    max_concurrent_trials: 1
    variants:
      - {trial: 0, name: null-action}
  # What makes the small policy read its instruction: token-embedding scale x expert depth x
  # interleaved self-attention.
  - name: conditioning
    method: grid
    parameters:
      - path: model.backbone.embedding_init_std
        values: [0.02, 1.0]
      - path: model.action_expert.depth
        values: [2, 4]
      - path: model.action_expert.interleave_self_attention
        values: [true, false]
    max_concurrent_trials: 8
    variants:
      - {trial: 0, name: "emb 0.02, depth 2, interleaved"}
      - {trial: 1, name: "emb 0.02, depth 2, all cross"}
      - {trial: 2, name: "emb 0.02, depth 4, interleaved"}
      - {trial: 3, name: "emb 0.02, depth 4, all cross"}
      - {trial: 4, name: "emb 1.0, depth 2, interleaved"}
      - {trial: 5, name: "emb 1.0, depth 2, all cross"}
      - {trial: 6, name: "emb 1.0, depth 4, interleaved"}
      - {trial: 7, name: "emb 1.0, depth 4, all cross"}
