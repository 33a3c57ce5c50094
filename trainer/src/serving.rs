//! The deployed policy as a service uses it: loaded from a training checkpoint or an exported
//! policy directory, fed camera images and an instruction exactly as training fed them
//! (the store's image size, the same processor and tokenizer, left padding), answering with
//! action chunks in the dataset's own units (the store's normalisation undone).
//!
//! `sgwam-trainer predict`, the policy server and the closed-loop evaluator all go through
//! [`ServedPolicy::predict`], so what is evaluated is what is served.
//!
//! A policy is named by its location: a local directory or `file://` URL, or an object-store
//! URL (the object-store features of the build), which is copied to a temporary directory
//! for loading. A checkpoint is enough on its own: it holds the backbone's architecture and
//! tokenizer, so the pretrained backbone's folder need not exist where it is served.

use std::path::{Path, PathBuf};

use anyhow::Context;
use sgwam_dataset::{ImageSize, Normalizer, StoreLocation, StoreReader, local_path};
use tch::{Device, Kind};

use crate::baselines::{BaselineBatchBuilder, BaselinePolicy};
use crate::checkpoint::{Checkpoint, LocalCopy, open_checkpoint};
use crate::preprocess::{
    self, ImageProcessorConfig, PaddingSide, PixelStage, PromptSample, QwenTokenizer, RgbImage,
};
use crate::sgwam::action_expert::InferenceSettings;
use crate::sgwam::policy::{DEPLOYED_BACKBONE_CONFIG, DEPLOYED_CONFIG, DEPLOYED_WEIGHTS};
use crate::sgwam::{SgWamConfig, SgWamPolicy};
use crate::train::TrainConfig;
use crate::train::config::DataConfig;
use crate::train::model::Policy;
use crate::train::trainer::{
    NORMALIZER_FILE, ONLINE_FILE, TOKENIZER_FILE, checkpoint_architecture, checkpoint_config,
    checkpoint_tokenizer, copy_into, preset_tokenizer,
};

/// Camera views per request: the main view, then the wrist view (the order of training).
pub const VIEWS: usize = 2;

/// One observation to act on.
#[derive(Debug, Clone)]
pub struct PolicyInput {
    /// Main view, then wrist view, RGB of any size.
    pub images: Vec<sgwam_dataset::RgbImage>,
    pub instruction: String,
    /// The environment's state in the store's units (for a synthetic store: proprio, then
    /// the simulator's privileged state); empty when the client sends none. SG-WAM never
    /// reads it; the state baseline reads all of it, the pixel baseline its leading
    /// `model.baseline.proprio_dim` values when that is set.
    pub state: Vec<f32>,
}

/// Where the served policy came from, and how it maps its outputs back to actions.
#[derive(Debug, Clone)]
pub struct ServedPolicyInfo {
    /// The location it was loaded from, as given.
    pub source: String,
    /// Optimizer step of the checkpoint (0 for an exported directory).
    pub step: u64,
    /// Square side both views are resized to before the processor; `None` keeps them as
    /// they come (the generated source and exported policies without a store).
    pub image_size: Option<u32>,
    /// Undoes the store's action normalisation (and normalises a state baseline's input);
    /// `None` answers in normalised units.
    pub normalizer: Option<Normalizer>,
}

/// A deployed policy ready to answer observations.
pub struct ServedPolicy {
    pub policy: Policy,
    /// The model configuration (`model.kind`, the chunk's shape).
    pub model: SgWamConfig,
    pub info: ServedPolicyInfo,
    tokenizer: QwenTokenizer,
    image_config: ImageProcessorConfig,
}

/// The training-time SG-WAM policy of a checkpoint with its online parameters loaded, and
/// its config.
pub fn policy_from_checkpoint(
    checkpoint: &Checkpoint,
    device: Device,
) -> anyhow::Result<(SgWamPolicy, TrainConfig)> {
    match any_checkpoint_policy(checkpoint, device, true)? {
        (Policy::SgWam(policy), config) => Ok((policy, config)),
        (Policy::Baseline(_), config) => anyhow::bail!(
            "{} holds a {} baseline, not an SG-WAM policy",
            checkpoint.location,
            config.model.kind.name()
        ),
    }
}

/// A checkpoint's policy of any `model.kind` and its config; with `load_weights` false the
/// same architecture with fresh random weights (the evaluator's floor).
fn any_checkpoint_policy(
    checkpoint: &Checkpoint,
    device: Device,
    load_weights: bool,
) -> anyhow::Result<(Policy, TrainConfig)> {
    let config = checkpoint_config(checkpoint)?;
    let policy = if config.model.kind.is_baseline() {
        Policy::Baseline(BaselinePolicy::new(&config.model, device)?)
    } else {
        Policy::SgWam(checkpoint_architecture(checkpoint, device)?.0)
    };
    if load_weights {
        copy_into(
            &policy.variables(),
            &checkpoint.tensor_map(ONLINE_FILE)?,
            ONLINE_FILE,
        )?;
    }
    Ok((policy, config))
}

/// Writes the deployed part of `policy` (see [`SgWamPolicy::export_deployed`]) to `url`: a
/// local directory, or an object-store prefix it is uploaded to with the weights last, so a
/// reader that finds `policy.safetensors` finds the whole export.
pub fn export_policy(
    policy: &SgWamPolicy,
    tokenizer: Option<&Path>,
    url: &str,
) -> anyhow::Result<()> {
    if let Some(dir) = local_path(url) {
        return Ok(policy.export_deployed(&dir, tokenizer)?);
    }
    let target = StoreLocation::open(url, false)?;
    let staging = LocalCopy::new("export").context("staging the export")?;
    policy.export_deployed(staging.path(), tokenizer)?;
    let mut files = vec![DEPLOYED_CONFIG, DEPLOYED_BACKBONE_CONFIG];
    if tokenizer.is_some() {
        files.push(TOKENIZER_FILE);
    }
    files.push(DEPLOYED_WEIGHTS);
    for file in files {
        target.put_file(file, &staging.path().join(file))?;
    }
    Ok(())
}

/// What a policy location holds, read into local files.
enum PolicySource {
    /// An exported policy directory; `_copy` keeps a remote export's local copy alive.
    Export {
        dir: PathBuf,
        _copy: Option<LocalCopy>,
    },
    Checkpoint(Checkpoint),
}

impl PolicySource {
    fn open(location: &str) -> anyhow::Result<PolicySource> {
        if let Some(dir) = local_path(location) {
            if dir.join(DEPLOYED_WEIGHTS).exists() {
                return Ok(PolicySource::Export { dir, _copy: None });
            }
            return Ok(PolicySource::Checkpoint(open_checkpoint(location)?));
        }
        let store = StoreLocation::open(location.trim_end_matches('/'), false)?;
        if !store.exists(DEPLOYED_WEIGHTS)? {
            return Ok(PolicySource::Checkpoint(open_checkpoint(location)?));
        }
        let copy = LocalCopy::new("policy").context("staging the exported policy")?;
        for file in [DEPLOYED_WEIGHTS, DEPLOYED_CONFIG, DEPLOYED_BACKBONE_CONFIG] {
            store.get_to_file(file, &copy.path().join(file))?;
        }
        if store.exists(TOKENIZER_FILE)? {
            store.get_to_file(TOKENIZER_FILE, &copy.path().join(TOKENIZER_FILE))?;
        }
        Ok(PolicySource::Export {
            dir: copy.path().to_path_buf(),
            _copy: Some(copy),
        })
    }
}

impl ServedPolicy {
    /// Loads the policy at `location` (a path or URL): an exported policy
    /// (`policy.safetensors`) or a training checkpoint. For a checkpoint trained on a store,
    /// the image size and the action normalisation come from its config and the store's
    /// statistics (`store_url` overrides where the store is now).
    pub fn load(location: &str, device: Device, store_url: Option<&str>) -> anyhow::Result<Self> {
        Self::load_with(
            PolicySource::open(location)?,
            location,
            device,
            store_url,
            true,
        )
    }

    /// A policy of the checkpoint's architecture, preprocessing and action units with random
    /// weights (from the current libtorch seed): the floor a trained policy must clear.
    pub fn random_like(
        location: &str,
        device: Device,
        store_url: Option<&str>,
    ) -> anyhow::Result<Self> {
        let source = PolicySource::open(location)?;
        anyhow::ensure!(
            matches!(source, PolicySource::Checkpoint(_)),
            "{location}: random weights need a training checkpoint (its config), not an exported policy"
        );
        Self::load_with(source, location, device, store_url, false)
    }

    fn load_with(
        source: PolicySource,
        location: &str,
        device: Device,
        store_url: Option<&str>,
        load_weights: bool,
    ) -> anyhow::Result<Self> {
        let (policy, model, info, tokenizer) = match source {
            PolicySource::Export { dir, _copy } => {
                let policy = SgWamPolicy::load_deployed(&dir, device)?;
                let model = policy.config.clone();
                let normalizer = store_url
                    .map(|url| store_normalizer(url, Default::default(), false))
                    .transpose()?;
                let info = ServedPolicyInfo {
                    source: location.to_string(),
                    step: 0,
                    image_size: None,
                    normalizer,
                };
                let tokenizer_file = dir.join(TOKENIZER_FILE);
                let tokenizer = match &model.backbone.pretrained {
                    _ if tokenizer_file.exists() => QwenTokenizer::from_file(&tokenizer_file)?,
                    Some(pretrained) => QwenTokenizer::from_file(&pretrained.join(TOKENIZER_FILE))?,
                    None => preset_tokenizer(&model, location)?,
                };
                (Policy::SgWam(policy), model, info, tokenizer)
            }
            PolicySource::Checkpoint(checkpoint) => {
                Self::checkpoint_parts(&checkpoint, device, store_url, load_weights)?
            }
        };
        Ok(Self {
            policy,
            model,
            info,
            tokenizer,
            image_config: ImageProcessorConfig::default(),
        })
    }

    /// A checkpoint's policy, model configuration, what maps its outputs to actions, and its
    /// tokenizer.
    fn checkpoint_parts(
        checkpoint: &Checkpoint,
        device: Device,
        store_url: Option<&str>,
        load_weights: bool,
    ) -> anyhow::Result<(Policy, SgWamConfig, ServedPolicyInfo, QwenTokenizer)> {
        let (policy, config) = any_checkpoint_policy(checkpoint, device, load_weights)?;
        let tokenizer = match &policy {
            Policy::SgWam(_) => checkpoint_tokenizer(checkpoint, &config)?,
            // A baseline hashes its words; the tokenizer is never used.
            Policy::Baseline(_) => QwenTokenizer::byte_level(),
        };
        let step = checkpoint.step;
        let model = config.model.clone();
        let with_state = config.model.kind.reads_state(&config.model.baseline);
        let (image_size, normalizer) = match config.data {
            DataConfig::Store {
                url,
                image_size,
                normalization,
                ..
            } => {
                // The normaliser training used, kept in the checkpoint; `--store` (or a
                // checkpoint written before checkpoints kept it) reads the store's manifest.
                let normalizer = match store_url {
                    None if checkpoint.has_file(NORMALIZER_FILE) => serde_json::from_value(
                        checkpoint.json(NORMALIZER_FILE)?,
                    )
                    .with_context(|| format!("{}: {NORMALIZER_FILE}", checkpoint.location))?,
                    store => {
                        store_normalizer(store.unwrap_or(url.as_str()), normalization, with_state)?
                    }
                };
                (Some(image_size), Some(normalizer))
            }
            DataConfig::Synthetic { image_size, .. } => (Some(image_size), None),
        };
        let info = ServedPolicyInfo {
            source: checkpoint.location.clone(),
            step,
            image_size,
            normalizer,
        };
        Ok((policy, model, info, tokenizer))
    }

    /// Steps per chunk (H).
    /// Applies the `--noise-scale` and `--inference-steps` flags: how every chunk is
    /// integrated (what is `None` keeps the checkpoint's `model.action_expert` value).
    pub fn set_inference_flags(&mut self, settings: InferenceSettings) -> anyhow::Result<()> {
        if settings.is_empty() {
            return Ok(());
        }
        match &mut self.policy {
            Policy::SgWam(policy) => policy
                .set_inference(settings)
                .map_err(|err| anyhow::anyhow!("--noise-scale / --inference-steps: {err}"))?,
            Policy::Baseline(_) => anyhow::bail!(
                "--noise-scale / --inference-steps: the {} baseline regresses its chunk; there \
                 is no flow to integrate",
                self.model.kind.name()
            ),
        }
        if let Some(scale) = settings.noise_scale {
            self.model.action_expert.inference_noise_scale = scale;
        }
        if let Some(steps) = settings.steps {
            self.model.action_expert.inference_steps = steps;
        }
        Ok(())
    }

    pub fn horizon(&self) -> usize {
        self.model.action_expert.horizon as usize
    }

    /// Values per action.
    pub fn action_dim(&self) -> usize {
        self.model.action_expert.action_dim as usize
    }

    /// Flow-matching integration steps per prediction (1 for a baseline: one forward pass).
    pub fn integration_steps(&self) -> usize {
        match self.policy {
            Policy::SgWam(_) => self.model.action_expert.inference_steps as usize,
            Policy::Baseline(_) => 1,
        }
    }

    /// The device the policy computes on.
    pub fn device(&self) -> Device {
        match &self.policy {
            Policy::SgWam(policy) => policy.vs.device(),
            Policy::Baseline(policy) => policy.vs.device(),
        }
    }

    /// One action chunk `[H][action_dim]` per input, in one forward pass, in the dataset's
    /// units when the store's normalisation is known.
    pub fn predict(&self, inputs: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        let views: Vec<Vec<RgbImage>> = inputs
            .iter()
            .enumerate()
            .map(|(i, input)| {
                self.prepare_views(input)
                    .with_context(|| format!("request {i}"))
            })
            .collect::<anyhow::Result<_>>()?;
        let chunk = match &self.policy {
            Policy::SgWam(policy) => self.sgwam_chunks(policy, &views, inputs)?,
            Policy::Baseline(policy) => self.baseline_chunks(policy, &views, inputs)?,
        };
        let values = Vec::<f32>::try_from(
            chunk
                .to_kind(Kind::Float)
                .to_device(Device::Cpu)
                .flatten(0, -1),
        )?;
        let (horizon, dim) = (self.horizon(), self.action_dim());
        Ok(values
            .chunks(horizon * dim)
            .map(|chunk| {
                chunk
                    .chunks(dim)
                    .map(|action| self.denormalize(action))
                    .collect()
            })
            .collect())
    }

    fn sgwam_chunks(
        &self,
        policy: &SgWamPolicy,
        views: &[Vec<RgbImage>],
        inputs: &[PolicyInput],
    ) -> anyhow::Result<tch::Tensor> {
        let prompts: Vec<PromptSample> = views
            .iter()
            .zip(inputs)
            .map(|(images, input)| PromptSample {
                images,
                instruction: &input.instruction,
            })
            .collect();
        // On a GPU the views are patchified there, as training on a GPU does.
        let batch = preprocess::build_batch_with(
            &prompts,
            &self.tokenizer,
            &self.image_config,
            PaddingSide::Left,
            PixelStage::for_device(policy.vs.device(), true),
        )?;
        Ok(policy.predict_actions(&batch)?)
    }

    fn baseline_chunks(
        &self,
        policy: &BaselinePolicy,
        views: &[Vec<RgbImage>],
        inputs: &[PolicyInput],
    ) -> anyhow::Result<tch::Tensor> {
        // A longer state would be cut to the store's width by the normaliser unnoticed.
        if policy.kind == crate::baselines::PolicyKind::StateMlp
            && let Some((i, input)) = inputs
                .iter()
                .enumerate()
                .find(|(_, input)| input.state.len() as i64 != policy.config.state_dim)
        {
            anyhow::bail!(
                "request {i}: state has {} values, the {} policy reads {}",
                input.state.len(),
                policy.kind.name(),
                policy.config.state_dim
            );
        }
        let states: Vec<Vec<f32>> = inputs
            .iter()
            .map(|input| match &self.info.normalizer {
                Some(normalizer) => normalizer.normalize_state(&input.state),
                None => input.state.clone(),
            })
            .collect();
        let states: Vec<&[f32]> = states.iter().map(Vec::as_slice).collect();
        let pairs: Vec<[&RgbImage; 2]> = views.iter().map(|v| [&v[0], &v[1]]).collect();
        let instructions: Vec<&str> = inputs.iter().map(|i| i.instruction.as_str()).collect();
        let built = BaselineBatchBuilder::new(&self.model)
            .inputs(&states, &pairs, &instructions)?
            .to_device(policy.vs.device());
        Ok(tch::no_grad(|| policy.forward(&built, false))?)
    }

    fn prepare_views(&self, input: &PolicyInput) -> anyhow::Result<Vec<RgbImage>> {
        anyhow::ensure!(
            input.images.len() == VIEWS,
            "images: expected {VIEWS} views (main, wrist), got {}",
            input.images.len()
        );
        input
            .images
            .iter()
            .enumerate()
            .map(|(view, image)| {
                let expected = image.width as usize * image.height as usize * 3;
                anyhow::ensure!(
                    image.width > 0 && image.height > 0 && image.data.len() == expected,
                    "images[{view}]: {}x{} RGB needs {expected} bytes, got {}",
                    image.width,
                    image.height,
                    image.data.len()
                );
                let image = match self.info.image_size {
                    Some(side) => image.resize(ImageSize::square(side)),
                    None => image.clone(),
                };
                Ok(RgbImage {
                    height: image.height as i64,
                    width: image.width as i64,
                    pixels: image.data,
                })
            })
            .collect()
    }

    fn denormalize(&self, action: &[f32]) -> Vec<f32> {
        match (&self.info.normalizer, <[f32; 7]>::try_from(action)) {
            (Some(normalizer), Ok(action)) => normalizer.denormalize_action(&action).to_vec(),
            _ => action.to_vec(),
        }
    }
}

/// The action normaliser training used on the store at `url`, normalising states too when
/// the policy reads them.
fn store_normalizer(
    url: &str,
    mode: sgwam_dataset::Normalization,
    with_state: bool,
) -> anyhow::Result<Normalizer> {
    let manifest = StoreReader::read_manifest(url).map_err(|err| {
        anyhow::anyhow!("reading the store {url} for its action statistics: {err}")
    })?;
    Ok(Normalizer::new(
        mode,
        &manifest.action_stats,
        with_state.then_some(&manifest.state_stats),
    ))
}
