# A small SG-WAM job: the tiny backbone on the embedded synthetic demonstrations, 2 CPU ranks.
# Keys are the proto field names of sgwam.v1.JobSpec (proto/sgwam/v1/job.proto); unset
# training fields take the trainer's defaults (the paper's values where it gives them).
#   sgwam submit services/cli/examples/demo-job.yaml
name: demo
priority: 0
world_size: 2
device: cpu
max_restarts: 5
checkpoint_every: 100
# dataset_url: empty means the embedded synthetic demo set
# teacher_cache_url: the URL `sgwam-dataset teacher-cache` prints for the store; the geometry
#   loss on a store needs it (`sgwam demo` builds one from a random-weight VGGT teacher)
# output_url: where checkpoints go: a path, file://, or s3:// (gs://, az://) when the workers are
#   built with that feature (cargo --features sgwam-dataset/s3); empty means
#   <coordinator output_root>/job-<id>
training:
  backbone_preset: tiny
  n_dynamics_tokens: 8
  geometry_enabled: false
  world_model_enabled: true
  lambda_pred: 0.1
  total_steps: 300
  warmup_steps: 30
  batch_size: 4
  seed: 0
