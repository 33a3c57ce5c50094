//! The training configuration: model, optimization, loop and data, as one typed document
//! (YAML or JSON). Every field has the paper's default where it gives one; unknown fields
//! are errors naming the field.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::adamw::{AdamWConfig, AdamWImplementation};
use crate::data::{AugmentationConfig, Normalization};
use crate::error::ConfigError;
use crate::model::SgWamConfig;
use crate::overrides::apply_overrides;
use crate::retention::RetentionPolicy;
use crate::schedule::LrSchedule;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub model: SgWamConfig,
    pub optim: OptimConfig,
    pub train: LoopConfig,
    pub data: DataConfig,
}

/// Which learning-rate group the dynamics tokens Q join.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DynamicsTokenGroup {
    /// The VLM's rate (1e-5): Q becomes part of the backbone's context.
    Vlm,
    /// The train-only modules' rate (2.5e-5), the default: Q starts from random values, not
    /// from pretrained weights, so the VLM's small fine-tuning rate would leave it near its
    /// initialisation for thousands of steps; starVLA also gives modules it does not list the
    /// base rate.
    Modules,
    /// The action expert's rate (1e-4).
    ActionExpert,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Peak learning rate of the VLM (paper: 1e-5).
    pub lr_vlm: f64,
    /// Peak learning rate of the train-only modules: G, P, A, F (paper: 2.5e-5).
    pub lr_modules: f64,
    /// Peak learning rate of the action expert (paper: 1e-4).
    pub lr_action_expert: f64,
    pub dynamics_tokens_group: DynamicsTokenGroup,
    /// Decoupled weight decay on matrices and embeddings (not on norms, biases or Q):
    /// starVLA's LIBERO recipe uses 1e-8, i.e. effectively none.
    pub weight_decay: f64,
    pub adamw: AdamWConfig,
    /// Global gradient-norm clip (starVLA: 1.0).
    pub grad_clip_norm: f64,
    /// Linear warmup steps before the cosine decay (paper: 5k).
    pub warmup_steps: u64,
    /// The cosine's floor as a fraction of each group's peak (see [`LrSchedule`]).
    pub min_lr_ratio: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr_vlm: 1e-5,
            lr_modules: 2.5e-5,
            lr_action_expert: 1e-4,
            dynamics_tokens_group: DynamicsTokenGroup::Modules,
            weight_decay: 1e-8,
            adamw: AdamWConfig::default(),
            grad_clip_norm: 1.0,
            warmup_steps: 5000,
            min_lr_ratio: 1e-6 / 2.5e-5,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Optimizer steps (paper: 40k).
    pub total_steps: u64,
    /// Samples per step on each rank (paper: 96 global, i.e. 12 on each of 8 GPUs).
    pub batch_size: usize,
    pub seed: i64,
    /// Steps between checkpoints; 0 writes only the final one.
    pub checkpoint_every: u64,
    /// After this many skipped steps with a non-finite loss or gradient the run fails.
    pub max_nonfinite_steps: u64,
    /// Which checkpoints survive (latest N, best K by a metric); applied after each one.
    pub checkpoint_retention: RetentionPolicy,
    /// Compute precision of the policy and its EMA pathway.
    pub precision: Precision,
    /// Batches read, preprocessed (resize, patches, tokens) and pinned ahead on a thread of
    /// their own while the device trains; 0 prepares each batch on the training thread.
    /// Either way the batches, their order and the resume cursor are the same.
    pub prefetch_batches: usize,
    /// On a GPU, send the views' bytes and resize, normalise and patchify them there (the
    /// same patches within two levels of 255 on under 1 % of values); false patchifies on the host, as the CPU
    /// always does.
    pub preprocess_on_device: bool,
    /// Each batch's token sequences are left-padded to a multiple of this many tokens (1: to
    /// the longest only). Batches then come in a few lengths instead of one per instruction
    /// mix, so the device meets each shape's kernels once, as a CUDA graph's replays need.
    pub pad_tokens_to_multiple: usize,
    /// Which activations the online forward keeps for the backward pass.
    pub activation_checkpointing: ActivationCheckpointing,
    /// Where a step decides to skip a non-finite update, and so when the host reads its
    /// values: `host` (the default) reads them at the step's end; `device` gates AdamW and
    /// the EMA update on the device and reads them a step late; `cuda_graph` also captures
    /// the whole SG-WAM step per batch shape as a CUDA graph and replays it (CUDA devices).
    pub step_execution: StepExecution,
    /// How many batch shapes get a graph of their own under `step_execution: cuda_graph`;
    /// later shapes run eagerly. `pad_tokens_to_multiple` keeps the shapes few.
    pub cuda_graph_max_shapes: usize,
}

/// Where a training step decides to skip a non-finite update (`train.step_execution`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepExecution {
    /// The host reads the losses and the gradient norm at the step's end and skips the
    /// optimizer and EMA updates itself (any policy, any optimizer).
    #[default]
    Host,
    /// The device decides: AdamW's update and counts and the EMA update are gated by a
    /// non-finite flag, so the step reads nothing back; its values are read after the next
    /// step is queued. SG-WAM with the fused AdamW.
    Device,
    /// `device`, each batch shape's step captured as a CUDA graph on its second batch and
    /// replayed from then on: one launch a step instead of thousands. CUDA devices only.
    CudaGraph,
}

/// How the policy computes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// Everything in fp32 (CPU default; bit-comparable with the PyTorch references).
    #[default]
    Fp32,
    /// bf16 parameters, activations and gradients (so SDPA picks its flash kernels on
    /// GPUs), with fp32 master weights in AdamW and fp32 EMA masters; losses, gradient norms
    /// and the optimizer math in fp32. The bf16 gradients are all-reduced as they are.
    Bf16,
}

/// Which activations the online forward keeps for the backward pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActivationCheckpointing {
    /// Keep every activation (fastest).
    #[default]
    Off,
    /// Recompute the VLM's decoder layers.
    Decoder,
    /// Recompute the decoder layers and the vision tower's blocks.
    DecoderAndVision,
}

impl ActivationCheckpointing {
    pub fn decoder(self) -> bool {
        self != Self::Off
    }

    pub fn vision(self) -> bool {
        self == Self::DecoderAndVision
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            total_steps: 40_000,
            batch_size: 12,
            seed: 0,
            checkpoint_every: 1000,
            max_nonfinite_steps: 10,
            checkpoint_retention: RetentionPolicy::default(),
            precision: Precision::Fp32,
            prefetch_batches: 2,
            preprocess_on_device: true,
            pad_tokens_to_multiple: 1,
            activation_checkpointing: ActivationCheckpointing::Off,
            step_execution: StepExecution::Host,
            cuda_graph_max_shapes: 4,
        }
    }
}

/// Where training samples come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DataConfig {
    /// Procedurally generated demonstrations (the embedded default).
    Synthetic {
        /// Distinct episodes in the pool the sampler draws from.
        episodes: u64,
        /// Side of the square camera images.
        image_size: u32,
        seed: u64,
    },
    /// A `sgwam-dataset` store (local path or file:// URL), read by its loader: per-rank
    /// shards of every epoch, decoded on a thread pool, resumable.
    Store {
        url: String,
        /// Both views are resized to this square before the VLM processor (starVLA: 224).
        #[serde(default = "default_store_image_size")]
        image_size: u32,
        /// Decoding threads.
        #[serde(default = "default_store_threads")]
        threads: usize,
        /// Action normalisation (min-max to [-1, 1] as starVLA, or q01/q99); gripper raw.
        #[serde(default)]
        normalization: Normalization,
        /// Photometric augmentation (no spatial augmentation of the main view while the
        /// geometry loss uses cached teacher features of the uncropped frame).
        #[serde(default)]
        augmentation: AugmentationConfig,
        /// URL of the store's teacher-feature cache (what `sgwam-dataset teacher-cache`
        /// prints): the geometry loss's targets. Required while `model.geometry.enabled`.
        #[serde(default)]
        teacher_cache: Option<String>,
        /// When set, the cache must have been built by this teacher (`teacher_sha256`).
        #[serde(default)]
        teacher_sha256: Option<String>,
    },
}

fn default_store_image_size() -> u32 {
    224
}

fn default_store_threads() -> usize {
    4
}

impl Default for DataConfig {
    fn default() -> Self {
        Self::Synthetic {
            episodes: 64,
            image_size: 64,
            seed: 0,
        }
    }
}

impl TrainConfig {
    /// The learning-rate schedule of this run.
    pub fn schedule(&self) -> LrSchedule {
        LrSchedule {
            warmup_steps: self.optim.warmup_steps,
            total_steps: self.train.total_steps,
            min_lr_ratio: self.optim.min_lr_ratio,
        }
    }

    /// The embedded demo configuration: the tiny model on synthetic data, on the CPU.
    pub fn demo() -> Self {
        let mut config = Self {
            model: SgWamConfig::tiny(),
            ..Default::default()
        };
        config.train.total_steps = 300;
        config.train.batch_size = 4;
        config.train.checkpoint_every = 100;
        config.optim.warmup_steps = 20;
        config.optim.lr_vlm = 3e-4;
        config.optim.lr_modules = 5e-4;
        config.optim.lr_action_expert = 1e-3;
        config
    }

    /// Reads a YAML (or JSON) file; errors name the file and the key.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_yaml_str(&text).map_err(|err| err.in_file(path))
    }

    pub fn from_yaml_str(text: &str) -> Result<Self, ConfigError> {
        Self::checked(serde_yaml::Deserializer::from_str(text))
    }

    /// Parses and checks a JSON document (what a worker receives from the coordinator).
    pub fn from_json_str(text: &str) -> Result<Self, ConfigError> {
        Self::checked(&mut serde_json::Deserializer::from_str(text))
    }

    /// Checks a config tree (e.g. a resolved job's), naming any bad key by its path.
    pub fn from_tree(tree: serde_json::Value) -> Result<Self, ConfigError> {
        Self::checked(tree)
    }

    /// A config from any serde source, its errors named by path, then validated.
    fn checked<'de, D>(deserializer: D) -> Result<Self, ConfigError>
    where
        D: serde::Deserializer<'de>,
        D::Error: std::fmt::Display,
    {
        let config: Self = ConfigError::deserialize_keyed(deserializer, "")?;
        config.validate()?;
        Ok(config)
    }

    /// This config with `path = value` overrides laid over it (`train.batch_size=32`,
    /// `model.kind=pixel_resnet`; each value parsed by [`crate::overrides::parse_value`]),
    /// checked as a whole. Errors name the path.
    pub fn with_overrides(&self, overrides: &[(String, String)]) -> Result<Self, ConfigError> {
        let mut tree = serde_json::to_value(self).expect("a config serializes");
        apply_overrides(&mut tree, overrides)?;
        Self::checked(tree)
    }

    /// [`Self::from_file`] with overrides laid over the file before anything is checked, so
    /// an override may supply what the file leaves to the command line (a store's teacher
    /// cache, say).
    pub fn from_file_with_overrides(
        path: &Path,
        overrides: &[(String, String)],
    ) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut tree: serde_json::Value = serde_yaml::from_str(&text)
            .map_err(|err| ConfigError::invalid("", err.to_string()).in_file(path))?;
        if tree.is_null() {
            tree = serde_json::Value::Object(Default::default());
        }
        apply_overrides(&mut tree, overrides)?;
        Self::checked(tree).map_err(|err| err.in_file(path))
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.model.validate()?;
        let invalid = ConfigError::invalid;
        for (key, lr) in [
            ("optim.lr_vlm", self.optim.lr_vlm),
            ("optim.lr_modules", self.optim.lr_modules),
            ("optim.lr_action_expert", self.optim.lr_action_expert),
        ] {
            if !lr.is_finite() || lr < 0.0 {
                return Err(invalid(
                    key,
                    format!("must be a finite non-negative rate, got {lr}"),
                ));
            }
        }
        let clip = self.optim.grad_clip_norm;
        if !(clip.is_finite() && clip > 0.0) {
            return Err(invalid(
                "optim.grad_clip_norm",
                format!("must be a finite positive norm, got {clip}"),
            ));
        }
        if self.train.batch_size == 0 {
            return Err(invalid("train.batch_size", "must be at least 1".into()));
        }
        if self.train.pad_tokens_to_multiple == 0 {
            return Err(invalid(
                "train.pad_tokens_to_multiple",
                "must be at least 1 (1 pads to the longest sequence only)".into(),
            ));
        }
        self.check_step_execution()?;
        if self.train.total_steps == 0 {
            return Err(invalid("train.total_steps", "must be at least 1".into()));
        }
        // Steps are stored and reported as signed 64-bit integers.
        if self.train.total_steps > i64::MAX as u64 {
            return Err(invalid(
                "train.total_steps",
                format!("must be at most {}", i64::MAX),
            ));
        }
        if let DataConfig::Store { augmentation, .. } = &self.data {
            augmentation.validate().map_err(|(field, message)| {
                invalid(&format!("data.augmentation.{field}"), message.to_string())
            })?;
        }
        self.train
            .checkpoint_retention
            .validate()
            .map_err(|(field, message)| {
                invalid(
                    &format!("train.checkpoint_retention.{field}"),
                    message.to_string(),
                )
            })?;
        if let DataConfig::Store {
            teacher_cache: None,
            ..
        } = &self.data
            && self.model.geometry.enabled
            && !self.model.kind.is_baseline()
        {
            return Err(invalid(
                "data.teacher_cache",
                "the geometry loss (model.geometry.enabled) needs the store's teacher-feature \
                 cache: build it with `sgwam-dataset teacher-cache --store URL --teacher DIR` \
                 and set data.teacher_cache to the URL it prints (or set \
                 model.geometry.enabled: false)"
                    .into(),
            ));
        }
        if self.model.kind.is_baseline() && self.train.precision == Precision::Bf16 {
            return Err(invalid(
                "train.precision",
                format!(
                    "bf16 is SG-WAM's mixed precision; the {} baseline trains in fp32",
                    self.model.kind.name()
                ),
            ));
        }
        if self.model.kind.reads_state(&self.model.baseline)
            && matches!(self.data, DataConfig::Synthetic { .. })
        {
            return Err(invalid(
                "data.kind",
                "this baseline reads the store's state vector; the generated source has none \
                 (train it on a `sgwam-dataset synth` store)"
                    .into(),
            ));
        }
        self.optim.adamw.validate()?;
        self.schedule().validate()?;
        Ok(())
    }

    /// What a step decided on the device needs of the rest of the config (the device itself
    /// is checked where it is known, when the trainer starts).
    fn check_step_execution(&self) -> Result<(), ConfigError> {
        let execution = self.train.step_execution;
        if execution == StepExecution::Host {
            return Ok(());
        }
        if self.model.kind.is_baseline() {
            return Err(ConfigError::invalid(
                "train.step_execution",
                format!(
                    "{execution:?} decides SG-WAM's step on the device; the {} baseline's \
                     runs on the host",
                    self.model.kind.name()
                ),
            ));
        }
        if self.optim.adamw.implementation == AdamWImplementation::PerParameter {
            return Err(ConfigError::invalid(
                "optim.adamw.implementation",
                "train.step_execution other than host needs the fused AdamW (auto on a GPU, or \
                 fused): its step reads the learning rate and the skip flag from the device",
            ));
        }
        if execution == StepExecution::CudaGraph && self.train.cuda_graph_max_shapes == 0 {
            return Err(ConfigError::invalid(
                "train.cuda_graph_max_shapes",
                "must be at least 1 with train.step_execution: cuda_graph",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed training configs (examples/ladder, examples/long-run) parse and pass the
    /// checks a job's config passes, with the teacher cache their commands set (`--set
    /// data.teacher_cache=URL`), so a doc's command that names one does not fail on it.
    #[test]
    fn every_committed_training_config_is_valid() {
        let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let with_cache = |path: &Path| {
            let text = std::fs::read_to_string(path).unwrap();
            let baseline = ["kind: state_mlp", "kind: pixel_resnet"];
            let overrides = if !baseline.iter().any(|kind| text.contains(kind)) {
                vec![("data.teacher_cache".to_string(), "runs/cache".to_string())]
            } else {
                Vec::new()
            };
            TrainConfig::from_file_with_overrides(path, &overrides)
                .unwrap_or_else(|err| panic!("{err}"))
        };
        let mut checked = Vec::new();
        for dir in ["ladder", "long-run"] {
            for entry in std::fs::read_dir(examples.join(dir)).unwrap() {
                let path = entry.unwrap().path();
                if path.extension().is_some_and(|ext| ext == "yaml") {
                    with_cache(&path);
                    checked.push(path);
                }
            }
        }
        assert!(checked.len() >= 5, "{checked:?}");
        let ladder = with_cache(&examples.join("ladder/sgwam_small.yaml"));
        assert_eq!(ladder.model.action_expert.flow_samples, 16);
    }

    /// The demo config with dotted overrides.
    fn demo_with(pairs: &[(&str, &str)]) -> Result<TrainConfig, ConfigError> {
        let pairs: Vec<(String, String)> = pairs
            .iter()
            .map(|(p, v)| (p.to_string(), v.to_string()))
            .collect();
        TrainConfig::demo().with_overrides(&pairs)
    }

    #[test]
    fn a_step_decided_on_the_device_needs_sg_wam_and_the_fused_optimizer() {
        let set = demo_with;
        for value in ["device", "cuda_graph"] {
            let on = ("train.step_execution", value);
            let execution = set(&[on]).unwrap().train.step_execution;
            assert_ne!(execution, StepExecution::Host);
            let err = set(&[on, ("optim.adamw.implementation", "per_parameter")]).unwrap_err();
            assert!(
                err.to_string().contains("optim.adamw.implementation"),
                "{err}"
            );
            let err = set(&[on, ("model.kind", "pixel_resnet")]).unwrap_err();
            assert!(err.to_string().contains("train.step_execution"), "{err}");
        }
        let graph = ("train.step_execution", "cuda_graph");
        let err = set(&[graph, ("train.cuda_graph_max_shapes", "0")]).unwrap_err();
        assert!(
            err.to_string().contains("train.cuda_graph_max_shapes"),
            "{err}"
        );
        let err = set(&[("train.step_execution", "graph")]).unwrap_err();
        assert!(err.to_string().contains("step_execution"), "{err}");
        // On the host, the other settings are free.
        set(&[("optim.adamw.implementation", "per_parameter")]).unwrap();
    }

    #[test]
    fn yaml_overrides_keep_the_other_defaults() {
        let config = TrainConfig::from_yaml_str(
            "model:\n  n_dynamics_tokens: 4\n  world_model:\n    null_actions: true\ntrain:\n  batch_size: 2\n",
        )
        .unwrap();
        assert_eq!(config.model.n_dynamics_tokens, 4);
        assert!(config.model.world_model.null_actions);
        assert_eq!(config.model.world_model.lambda, 0.1);
        assert_eq!(config.train.batch_size, 2);
        assert_eq!(config.optim.lr_action_expert, 1e-4);
    }

    #[test]
    fn dotted_overrides_set_one_value_and_bad_ones_are_named() {
        let set = demo_with;
        let config = set(&[("optim.warmup_steps", "5"), ("model.kind", "pixel_resnet")]).unwrap();
        assert_eq!(config.optim.warmup_steps, 5);
        assert_eq!(config.model.kind, crate::baseline::PolicyKind::PixelResnet);
        assert_eq!(
            config.train.total_steps,
            TrainConfig::demo().train.total_steps
        );
        let err = set(&[("optim.warmup_step", "5")]).unwrap_err().to_string();
        assert!(err.contains("warmup_step"), "{err}");
        let err = set(&[("train.batch_size", "many")])
            .unwrap_err()
            .to_string();
        assert!(err.contains("train.batch_size"), "{err}");
        // The whole result is checked: warm-up longer than the run.
        let err = set(&[("optim.warmup_steps", "5000")])
            .unwrap_err()
            .to_string();
        assert!(err.contains("optim.warmup_steps"), "{err}");
    }

    #[test]
    fn unknown_or_bad_fields_are_named() {
        let err =
            TrainConfig::from_yaml_str("model:\n  world_model:\n    lamda: 0.3\n").unwrap_err();
        assert!(err.to_string().contains("model.world_model"), "{err}");
        assert!(err.to_string().contains("lamda"), "{err}");
        let err = TrainConfig::from_yaml_str("optim:\n  lr_vlm: fast\n").unwrap_err();
        assert!(err.to_string().contains("optim.lr_vlm"), "{err}");
        let err = TrainConfig::from_yaml_str("train:\n  batch_size: 0\n").unwrap_err();
        assert!(err.to_string().contains("train.batch_size"), "{err}");
        let err = TrainConfig::from_yaml_str("train:\n  pad_tokens_to_multiple: 0\n").unwrap_err();
        assert!(
            err.to_string().contains("train.pad_tokens_to_multiple"),
            "{err}"
        );
    }

    #[test]
    fn the_demo_config_is_valid_and_round_trips() {
        let config = TrainConfig::demo();
        config.validate().unwrap();
        let yaml = serde_yaml::to_string(&config).unwrap();
        assert_eq!(TrainConfig::from_yaml_str(&yaml).unwrap(), config);
    }
}
