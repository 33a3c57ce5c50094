//! The SG-WAM policy: the Qwen3.5 VLM with N_q dynamics tokens, the flow-matching action
//! expert, and (for training only) the geometry projector, the world predictor and the EMA
//! target pathway. One forward of the online VLM over `[f_t^V, f^L, Q]` gives H_t, which all
//! three losses read.

use tch::{Device, Kind, Tensor, nn};

use super::action_expert::{ActionExpert, FlowDraws, InferenceSettings};
use super::config::SgWamConfig;
use super::ema::EmaTarget;
use super::geometry::{GeometryProjector, geometry_loss};
use super::world_predictor::{ActionEncoder, PredictionProjector, WorldPredictor, prediction_loss};
use crate::error::ModelError;
use crate::qwen3_5::checkpointing::{ActivationCheckpointing, Recompute};
use crate::qwen3_5::{MultimodalBatch, Qwen3_5Config, Qwen3_5Model, is_ignored_checkpoint_tensor};
use crate::weights::load_checkpoint_with_prefix;

/// Parameter-name prefixes of the policy's modules (HF-style names in checkpoints).
pub const VLM: &str = "vlm";
pub const DYNAMICS_TOKENS: &str = "dynamics_tokens";
pub const ACTION_EXPERT: &str = "action_expert";
pub const GEOMETRY_PROJECTOR: &str = "geometry_projector";
pub const PREDICTOR_PROJECTOR: &str = "predictor_projector";
pub const ACTION_ENCODER: &str = "action_encoder";
pub const WORLD_PREDICTOR: &str = "world_predictor";

/// One training batch, on any device.
#[derive(Debug)]
pub struct TrainingBatch {
    /// V_t (main then wrist view) and the instruction, left-padded.
    pub current: MultimodalBatch,
    /// V_{t+Δ} with the same instruction (same token layout as `current`).
    pub future: MultimodalBatch,
    /// `[B, N_v^m]` sequence indices of each row's main-view image tokens.
    pub main_view_tokens: Tensor,
    /// `[B, H, action_dim]` normalised action chunk a_t..a_{t+H−1}.
    pub actions: Tensor,
    /// `[B, H]`, 0 for chunk steps past the episode end.
    pub action_mask: Tensor,
    /// `[B, Δ, action_dim]` intervening actions a_t..a_{t+Δ−1} (zeros past the end).
    pub intervening_actions: Tensor,
    /// `[B, N_v^m, D_g]` frozen-teacher features of the main view, when a teacher is used.
    pub teacher_features: Option<Tensor>,
    /// Per-sample seeds of the flow-matching draws (τ, ε).
    pub noise_seeds: Vec<i64>,
    /// Those draws, when made ahead of the step ([`SgWamPolicy::draw_flow`]); otherwise the
    /// loss draws them from `noise_seeds` itself. The same values either way.
    pub flow_draws: Option<FlowDraws>,
}

/// The VLM's last-layer states over `[image/language tokens, dynamics tokens]`.
#[derive(Debug)]
pub struct PolicyContext {
    /// `[B, T + N_q, D]`.
    pub hidden: Tensor,
    /// `[B, T + N_q]`, or `None` when nothing is padded.
    pub mask: Option<Tensor>,
    pub prompt_len: i64,
    pub n_dynamics_tokens: i64,
}

impl PolicyContext {
    /// H_t^Q: `[B, N_q, D]`.
    pub fn dynamics_states(&self) -> Tensor {
        self.hidden
            .narrow(1, self.prompt_len, self.n_dynamics_tokens)
    }
}

/// Runs `vlm` over the batch with `tokens` `[N_q, D]` appended after every sequence. The
/// batch must be left-padded, so the tokens sit at the same indices in every row; their M-RoPE
/// positions continue from each sequence's last position on all three axes, and the mask
/// is extended with N_q valid entries.
pub fn encode_with_dynamics_tokens(
    vlm: &Qwen3_5Model,
    tokens: &Tensor,
    batch: &MultimodalBatch,
) -> Result<PolicyContext, ModelError> {
    encode_checkpointed(vlm, tokens, batch, ActivationCheckpointing::Off, None)
}

/// [`encode_with_dynamics_tokens`] with the activation checkpointing `mode` (its
/// recomputations registered in `recompute`, which must be given unless `mode` is off).
pub fn encode_checkpointed<'a>(
    vlm: &'a Qwen3_5Model,
    tokens: &Tensor,
    batch: &MultimodalBatch,
    mode: ActivationCheckpointing,
    mut recompute: Option<&mut Recompute<'a>>,
) -> Result<PolicyContext, ModelError> {
    let sequence = vlm.embed_with(batch, recompute.as_deref_mut().filter(|_| mode.vision()))?;
    let (b, t, d) = sequence.embeds.size3()?;
    let nq = tokens.size()[0];
    let device = sequence.embeds.device();
    let appended = tokens
        .to_kind(sequence.embeds.kind())
        .unsqueeze(0)
        .expand([b, nq, d], false);
    let embeds = Tensor::cat(&[&sequence.embeds, &appended], 1);
    let next = &sequence.next_position;
    let offsets = Tensor::arange(nq, (Kind::Int64, device));
    let token_positions = (next.unsqueeze(1) + offsets.unsqueeze(0))
        .unsqueeze(0)
        .expand([3, b, nq], false);
    let positions = Tensor::cat(&[&sequence.position_ids, &token_positions], 2);
    let mask = sequence
        .padding_mask
        .map(|m| Tensor::cat(&[m, Tensor::ones([b, nq], (Kind::Int64, device))], 1));
    let hidden = vlm.language_model.forward_embeds_with(
        &embeds,
        &positions,
        mask.as_ref(),
        recompute.filter(|_| mode.decoder()),
    );
    Ok(PolicyContext {
        hidden,
        mask,
        prompt_len: t,
        n_dynamics_tokens: nq,
    })
}

/// The three heads that exist only for the world-model objective.
#[derive(Debug)]
pub struct WorldModelHeads {
    pub projector: PredictionProjector,
    pub action_encoder: ActionEncoder,
    pub predictor: WorldPredictor,
}

/// The losses of one step. Disabled terms are `None` and absent from `total`.
#[derive(Debug)]
pub struct Losses {
    pub act: Tensor,
    pub geo: Option<Tensor>,
    pub pred: Option<Tensor>,
    pub total: Tensor,
}

#[derive(Debug)]
pub struct SgWamPolicy {
    pub config: SgWamConfig,
    pub backbone: Qwen3_5Config,
    /// The online parameters: everything the optimizer updates.
    pub vs: nn::VarStore,
    pub vlm: Qwen3_5Model,
    pub dynamics_tokens: Tensor,
    pub action_expert: ActionExpert,
    pub geometry: Option<GeometryProjector>,
    pub world_model: Option<WorldModelHeads>,
    pub ema: Option<EmaTarget>,
}

impl SgWamPolicy {
    /// Builds a policy on `device` with fresh heads and, if configured, a pretrained VLM (its
    /// weights read once, here; the EMA pathway starts as their copy).
    pub fn new(config: &SgWamConfig, device: Device) -> Result<Self, ModelError> {
        let backbone = config.backbone_config()?;
        let policy = Self::build(config, backbone, device)?;
        if let Some(dir) = &config.backbone.pretrained {
            load_checkpoint_with_prefix(
                &policy.vs,
                dir,
                &format!("{VLM}."),
                is_ignored_checkpoint_tensor,
            )?;
            if let Some(ema) = &policy.ema {
                ema.copy_from_online();
            }
        }
        Ok(policy)
    }

    /// Switches every module to bf16 compute. Master weights stay fp32 outside the modules:
    /// the optimizer keeps them for the online parameters ([`crate::optim::AdamW`]) and the
    /// EMA pathway for its copies ([`EmaTarget::convert_to_bf16`]).
    pub fn convert_to_bf16(&mut self) {
        self.vs.bfloat16();
        if let Some(ema) = &mut self.ema {
            ema.convert_to_bf16();
        }
    }

    /// Builds a policy with freshly initialised parameters of a given backbone. Nothing is
    /// read: a checkpoint's weights (or the pretrained ones, in [`Self::new`]) are loaded into
    /// it afterwards.
    pub fn build(
        config: &SgWamConfig,
        backbone: Qwen3_5Config,
        device: Device,
    ) -> Result<Self, ModelError> {
        config.validate()?;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let d = backbone.text_config.hidden_size;
        let vlm = Qwen3_5Model::new(&(&root / VLM), &backbone);
        let dynamics_tokens = root.var(
            DYNAMICS_TOKENS,
            &[config.n_dynamics_tokens, d],
            nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        );
        let action_expert = ActionExpert::new(&root / ACTION_EXPERT, &config.action_expert, d);
        let geometry = config.geometry.enabled.then(|| {
            let hidden = config.geometry.projector_hidden.unwrap_or(d);
            GeometryProjector::new(
                &root / GEOMETRY_PROJECTOR,
                d,
                hidden,
                config.geometry.teacher_dim,
            )
        });
        let world_model = config.world_model.enabled.then(|| WorldModelHeads {
            projector: PredictionProjector::new(
                &root / PREDICTOR_PROJECTOR,
                d,
                config.world_model.latent_dim,
            ),
            action_encoder: ActionEncoder::new(
                &root / ACTION_ENCODER,
                config.action_expert.action_dim,
                &config.world_model,
            ),
            predictor: WorldPredictor::new(&root / WORLD_PREDICTOR, &config.world_model),
        });
        let ema = match config.world_model.enabled {
            true => Some(EmaTarget::new(config, &backbone, &vs, device)?),
            false => None,
        };
        Ok(Self {
            config: config.clone(),
            backbone,
            vs,
            vlm,
            dynamics_tokens,
            action_expert,
            geometry,
            world_model,
            ema,
        })
    }

    /// H_t for a batch (online VLM, online tokens).
    pub fn encode(&self, batch: &MultimodalBatch) -> Result<PolicyContext, ModelError> {
        encode_with_dynamics_tokens(&self.vlm, &self.dynamics_tokens, batch)
    }

    /// The flow-matching draws of `batch` (from its samples' seeds, on the host, then
    /// uploaded without waiting), which the loss reads from `batch.flow_draws` when set.
    pub fn draw_flow(&self, batch: &TrainingBatch) -> FlowDraws {
        self.action_expert
            .sample_flow_noise(&batch.noise_seeds, batch.actions.device())
    }

    /// L_act + λ_geo L_geo + λ_pred L_pred for one batch.
    pub fn losses(&self, batch: &TrainingBatch) -> Result<Losses, ModelError> {
        let targets = self.ema_targets(batch)?;
        self.losses_with_targets(batch, targets.as_ref())
    }

    /// The EMA pathway's targets z̄_{t+Δ} for `batch` (None without a world model): the
    /// forward-only half of [`Self::losses`], separate so a profiler can time it.
    pub fn ema_targets(&self, batch: &TrainingBatch) -> Result<Option<Tensor>, ModelError> {
        match (&self.world_model, &self.ema) {
            (Some(_), Some(ema)) => Ok(Some(ema.target_latents(&batch.future)?)),
            _ => Ok(None),
        }
    }

    /// [`Self::losses`] given the EMA targets from [`Self::ema_targets`].
    pub fn losses_with_targets(
        &self,
        batch: &TrainingBatch,
        targets: Option<&Tensor>,
    ) -> Result<Losses, ModelError> {
        self.losses_checkpointed(batch, targets, ActivationCheckpointing::Off, None)
    }

    /// [`Self::losses_with_targets`] with activation checkpointing: back-propagate the total
    /// with [`Recompute::backward`] instead of `Tensor::backward`.
    pub fn losses_checkpointed<'a>(
        &'a self,
        batch: &TrainingBatch,
        targets: Option<&Tensor>,
        mode: ActivationCheckpointing,
        recompute: Option<&mut Recompute<'a>>,
    ) -> Result<Losses, ModelError> {
        let context = encode_checkpointed(
            &self.vlm,
            &self.dynamics_tokens,
            &batch.current,
            mode,
            recompute,
        )?;
        let drawn;
        let draws = match &batch.flow_draws {
            Some(draws) => draws,
            None => {
                drawn = self.draw_flow(batch);
                &drawn
            }
        };
        let act = self.action_expert.loss(
            &batch.actions,
            &batch.action_mask,
            draws,
            &context.hidden,
            context.mask.as_ref(),
        );
        let mut total = act.shallow_clone();
        let geo = match &self.geometry {
            Some(projector) => {
                let teacher = batch
                    .teacher_features
                    .as_ref()
                    .ok_or_else(|| ModelError::Input {
                        name: "teacher_features".into(),
                        message:
                            "the geometry loss is enabled but the batch has no teacher features"
                                .into(),
                    })?;
                let states = main_view_states(&context.hidden, &batch.main_view_tokens);
                if states.size()[..2] != teacher.size()[..2] {
                    return Err(ModelError::Input {
                        name: "teacher_features".into(),
                        message: format!(
                            "shape {:?} does not match the {:?} main-view tokens",
                            teacher.size(),
                            states.size()
                        ),
                    });
                }
                let loss = geometry_loss(&projector.forward(&states), teacher);
                total = total + &loss * self.config.geometry.lambda;
                Some(loss)
            }
            None => None,
        };
        let pred = match (&self.world_model, targets) {
            (Some(heads), Some(target)) => {
                let latents = heads.projector.forward(&context.dynamics_states());
                let actions = if self.config.world_model.null_actions {
                    batch.intervening_actions.zeros_like()
                } else {
                    batch.intervening_actions.shallow_clone()
                };
                let predicted = heads
                    .predictor
                    .forward(&latents, &heads.action_encoder.forward(&actions));
                let loss = prediction_loss(&predicted, target);
                total = total + &loss * self.config.world_model.lambda;
                Some(loss)
            }
            _ => None,
        };
        Ok(Losses {
            act,
            geo,
            pred,
            total,
        })
    }

    /// Applies the EMA rule after an optimizer step (no-op without a world model).
    pub fn update_ema(&self) -> Result<(), crate::optim::OptimError> {
        match &self.ema {
            Some(ema) => ema.update(),
            None => Ok(()),
        }
    }

    /// [`Self::update_ema`] skipped on the device where `found_inf` is 1
    /// ([`EmaTarget::update_gated`]).
    pub fn update_ema_gated(&self, found_inf: &Tensor) -> Result<(), crate::optim::OptimError> {
        match &self.ema {
            Some(ema) => ema.update_gated(found_inf),
            None => Ok(()),
        }
    }

    /// Sets how the deployed policy's chunks are integrated (the noise scale and the Euler
    /// steps of `model.action_expert`); checked as the config checks them.
    pub fn set_inference(&mut self, settings: InferenceSettings) -> Result<(), ModelError> {
        let mut config = self.config.clone();
        if let Some(scale) = settings.noise_scale {
            config.action_expert.inference_noise_scale = scale;
        }
        if let Some(steps) = settings.steps {
            config.action_expert.inference_steps = steps;
        }
        config.validate()?;
        self.config = config;
        self.action_expert.set_inference(settings);
        Ok(())
    }

    /// An action chunk `[B, H, action_dim]` (normalised units) from images and instructions:
    /// the deployed path, which uses only the VLM, the dynamics tokens and the action expert.
    pub fn predict_actions(&self, batch: &MultimodalBatch) -> Result<Tensor, ModelError> {
        tch::no_grad(|| {
            let context = self.encode(batch)?;
            Ok(self
                .action_expert
                .sample(&context.hidden, context.mask.as_ref()))
        })
    }

    /// Whether a parameter belongs to the deployed policy (VLM, dynamics tokens, expert).
    pub fn is_deployed_parameter(name: &str) -> bool {
        name == DYNAMICS_TOKENS
            || name.starts_with(&format!("{VLM}."))
            || name.starts_with(&format!("{ACTION_EXPERT}."))
    }
}

/// Gathers `[B, N_v^m, D]` main-view image-token states from `[B, T', D]`.
pub fn main_view_states(hidden: &Tensor, main_view_tokens: &Tensor) -> Tensor {
    let (b, n) = main_view_tokens.size2().expect("[B, N] indices");
    let d = hidden.size()[2];
    let index = main_view_tokens
        .to_device(hidden.device())
        .unsqueeze(-1)
        .expand([b, n, d], false);
    hidden.gather(1, &index, false)
}

/// File names of an exported (deployed) policy directory.
pub const DEPLOYED_WEIGHTS: &str = "policy.safetensors";
pub const DEPLOYED_CONFIG: &str = "policy_config.json";
pub const DEPLOYED_BACKBONE_CONFIG: &str = "backbone_config.json";

impl SgWamPolicy {
    /// The model configuration of the deployed policy: the same VLM, tokens and expert, with
    /// the training-only branches (geometry projector, SGWP, EMA pathway) removed.
    pub fn deployed_config(config: &SgWamConfig) -> SgWamConfig {
        let mut deployed = config.clone();
        deployed.geometry.enabled = false;
        deployed.world_model.enabled = false;
        deployed
    }

    /// Writes the deployed policy (online VLM + dynamics tokens + action expert) to `dir`:
    /// `policy.safetensors` with HF-style names, `policy_config.json`, `backbone_config.json`
    /// and, for a pretrained backbone, a copy of its `tokenizer` file (the checkpoint's).
    pub fn export_deployed(
        &self,
        dir: &std::path::Path,
        tokenizer: Option<&std::path::Path>,
    ) -> Result<(), ModelError> {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut named: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .filter(|(name, _)| Self::is_deployed_parameter(name))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let refs: Vec<(&str, Tensor)> = named
            .iter()
            .map(|(n, t)| (n.as_str(), t.to_device(Device::Cpu).contiguous()))
            .collect();
        Tensor::write_safetensors(&refs, dir.join(DEPLOYED_WEIGHTS))?;
        let config = serde_json::to_string_pretty(&Self::deployed_config(&self.config))
            .expect("a config serializes");
        let path = dir.join(DEPLOYED_CONFIG);
        std::fs::write(&path, config).map_err(|source| ModelError::Io { path, source })?;
        let backbone = serde_json::to_string_pretty(&self.backbone).expect("a config serializes");
        let path = dir.join(DEPLOYED_BACKBONE_CONFIG);
        std::fs::write(&path, backbone).map_err(|source| ModelError::Io { path, source })?;
        if let Some(tokenizer) = tokenizer {
            std::fs::copy(tokenizer, dir.join("tokenizer.json")).map_err(|source| {
                ModelError::Io {
                    path: tokenizer.to_path_buf(),
                    source,
                }
            })?;
        }
        Ok(())
    }

    /// Loads a policy exported by [`Self::export_deployed`]; every tensor must be present.
    pub fn load_deployed(dir: &std::path::Path, device: Device) -> Result<Self, ModelError> {
        let path = dir.join(DEPLOYED_CONFIG);
        let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Io {
            path: path.clone(),
            source,
        })?;
        let config: SgWamConfig =
            serde_json::from_str(&text).map_err(|err| ModelError::Config {
                file: Some(path.clone()),
                key: "<root>".into(),
                message: err.to_string(),
            })?;
        let backbone_path = dir.join(DEPLOYED_BACKBONE_CONFIG);
        let backbone = Qwen3_5Config::from_file(&backbone_path)?;
        let policy = Self::build(&Self::deployed_config(&config), backbone, device)?;
        crate::weights::load_safetensors_file(&policy.vs, &dir.join(DEPLOYED_WEIGHTS))?;
        Ok(policy)
    }
}
