//! The positive controls: policies that are not SG-WAM, trained by the same trainer on the
//! same stores, checkpointed, served and evaluated the same way, so that a success rate of
//! SG-WAM can be read against what this benchmark admits (see [`config`] for the two kinds).
//!
//! Both end in the same chunk head, an MLP regressing the normalised chunk,
//!
//!     â = MLP(features) ∈ R^{H×A},   L_act = Σ m_h ||â_h − a_h||² / (A Σ m_h),
//!
//! with m the chunk's padding mask (the same masked mean SG-WAM's flow loss takes).

pub mod config;
pub mod instruction;
pub mod pixel;

use std::collections::HashMap;

use tch::{Device, Kind, Tensor, nn, nn::Module};

pub use config::{BaselineConfig, PolicyKind};
use instruction::{InstructionEmbedding, instruction_ids};
use pixel::{KeypointEncoder, random_shift};

use crate::error::ModelError;
use crate::preprocess::RgbImage;
use crate::sgwam::SgWamConfig;
use crate::sgwam::batch::TrainingSample;

/// Prefix of every baseline parameter.
pub const BASELINE: &str = "baseline";

/// What a baseline reads of one observation, batched.
#[derive(Debug)]
pub struct BaselineInputs {
    /// `[B, state_dim]` normalised states (`state_mlp`), or their leading `proprio_dim`
    /// values (`pixel_resnet` with proprio).
    pub states: Option<Tensor>,
    /// `[B, 2, 3, S, S]` uint8 main and wrist views (`pixel_resnet`).
    pub views: Option<Tensor>,
    /// `[B, L]` instruction feature ids and their 0/1 mask (`pixel_resnet`).
    pub text: Option<(Tensor, Tensor)>,
}

/// A training batch of a baseline.
#[derive(Debug)]
pub struct BaselineBatch {
    pub inputs: BaselineInputs,
    /// `[B, H, A]` normalised chunk (zeros past the episode end).
    pub actions: Tensor,
    /// `[B, H]` 1 for real chunk steps.
    pub action_mask: Tensor,
}

/// Turns samples (or served observations) into baseline inputs.
#[derive(Debug, Clone)]
pub struct BaselineBatchBuilder {
    pub kind: PolicyKind,
    pub state_dim: i64,
    /// Leading state values the pixel baseline reads (0: none).
    pub proprio_dim: i64,
    pub text_buckets: i64,
}

impl BaselineBatchBuilder {
    pub fn new(model: &SgWamConfig) -> Self {
        Self {
            kind: model.kind,
            state_dim: model.baseline.state_dim,
            proprio_dim: model.baseline.proprio_dim,
            text_buckets: model.baseline.text_buckets,
        }
    }

    /// Inputs from per-sample states (normalised), views and instructions.
    pub fn inputs(
        &self,
        states: &[&[f32]],
        views: &[[&RgbImage; 2]],
        instructions: &[&str],
    ) -> Result<BaselineInputs, ModelError> {
        match self.kind {
            PolicyKind::StateMlp => Ok(BaselineInputs {
                states: Some(self.state_tensor(states)?),
                views: None,
                text: None,
            }),
            PolicyKind::PixelResnet => Ok(BaselineInputs {
                states: (self.proprio_dim > 0)
                    .then(|| self.proprio_tensor(states))
                    .transpose()?,
                views: Some(view_tensor(views)?),
                text: Some(instruction_ids(instructions, self.text_buckets)),
            }),
            PolicyKind::Sgwam => Err(ModelError::invalid_config(
                "model.kind",
                "sgwam batches come from the SG-WAM batch builder",
            )),
        }
    }

    /// A training batch: the inputs, the chunk and its mask.
    pub fn build(&self, samples: &[TrainingSample]) -> Result<BaselineBatch, ModelError> {
        let input_error = |message: &str| ModelError::Input {
            name: "batch".into(),
            message: message.into(),
        };
        let first = samples.first().ok_or_else(|| input_error("no samples"))?;
        let (horizon, dim) = (first.actions.len(), first.actions[0].len());
        let mut actions: Vec<f32> = Vec::with_capacity(samples.len() * horizon * dim);
        let mut mask = Vec::with_capacity(samples.len() * horizon);
        for (index, sample) in samples.iter().enumerate() {
            if sample.actions.len() != horizon || sample.action_mask.len() != horizon {
                return Err(ModelError::Input {
                    name: format!("sample {index} actions"),
                    message: format!("expected a chunk of {horizon} steps"),
                });
            }
            actions.extend(sample.actions.iter().flatten());
            mask.extend(sample.action_mask.iter().map(|&m| f32::from(u8::from(m))));
        }
        let states: Vec<&[f32]> = samples.iter().map(|s| s.state.as_slice()).collect();
        let views: Vec<[&RgbImage; 2]> = samples
            .iter()
            .map(|s| [&s.main_image, &s.wrist_image])
            .collect();
        let instructions: Vec<&str> = samples.iter().map(|s| s.instruction.as_str()).collect();
        let b = samples.len() as i64;
        Ok(BaselineBatch {
            inputs: self.inputs(&states, &views, &instructions)?,
            actions: Tensor::from_slice(&actions).view([b, horizon as i64, dim as i64]),
            action_mask: Tensor::from_slice(&mask).view([b, horizon as i64]),
        })
    }

    /// `[B, proprio_dim]`: the leading values of each state, which may be longer.
    fn proprio_tensor(&self, states: &[&[f32]]) -> Result<Tensor, ModelError> {
        let n = self.proprio_dim as usize;
        let mut flat = Vec::with_capacity(states.len() * n);
        for (index, state) in states.iter().enumerate() {
            if state.len() < n {
                return Err(ModelError::Input {
                    name: format!("sample {index} state"),
                    message: format!(
                        "has {} values, model.baseline.proprio_dim reads {n}",
                        state.len()
                    ),
                });
            }
            flat.extend_from_slice(&state[..n]);
        }
        Ok(Tensor::from_slice(&flat).view([states.len() as i64, self.proprio_dim]))
    }

    fn state_tensor(&self, states: &[&[f32]]) -> Result<Tensor, ModelError> {
        let mut flat = Vec::with_capacity(states.len() * self.state_dim as usize);
        for (index, state) in states.iter().enumerate() {
            if state.len() as i64 != self.state_dim {
                return Err(ModelError::Input {
                    name: format!("sample {index} state"),
                    message: format!(
                        "has {} values, model.baseline.state_dim is {} (a synthetic store's \
                         states hold the proprio and the simulator's privileged state)",
                        state.len(),
                        self.state_dim
                    ),
                });
            }
            flat.extend_from_slice(state);
        }
        Ok(Tensor::from_slice(&flat).view([states.len() as i64, self.state_dim]))
    }
}

/// `[B, 2, 3, S, S]` uint8 from pairs of equally sized square RGB views.
fn view_tensor(views: &[[&RgbImage; 2]]) -> Result<Tensor, ModelError> {
    let (h, w) = (views[0][0].height, views[0][0].width);
    let mut flat = Vec::with_capacity(views.len() * 2 * (h * w * 3) as usize);
    for (index, pair) in views.iter().enumerate() {
        for image in pair {
            if (image.height, image.width) != (h, w) || image.pixels.len() as i64 != h * w * 3 {
                return Err(ModelError::Input {
                    name: format!("sample {index} images"),
                    message: format!("every view must be {w}x{h} RGB"),
                });
            }
            flat.extend_from_slice(&image.pixels);
        }
    }
    // HWC bytes → CHW.
    Ok(Tensor::from_slice(&flat)
        .view([views.len() as i64, 2, h, w, 3])
        .permute([0, 1, 4, 2, 3])
        .contiguous())
}

impl BaselineInputs {
    /// Every tensor on `device`.
    pub fn to_device(self, device: Device) -> Self {
        Self {
            states: self.states.map(|t| t.to_device(device)),
            views: self.views.map(|t| t.to_device(device)),
            text: self
                .text
                .map(|(ids, mask)| (ids.to_device(device), mask.to_device(device))),
        }
    }

    fn map(self, f: impl Fn(Tensor) -> Tensor) -> Self {
        Self {
            states: self.states.map(&f),
            views: self.views.map(&f),
            text: self.text.map(|(ids, mask)| (f(ids), f(mask))),
        }
    }
}

impl BaselineBatch {
    /// Every tensor on `device`, copied asynchronously from pinned memory.
    pub fn to_device(self, device: Device) -> Self {
        let f = |t: Tensor| crate::qwen3_5::upload::upload(&t, device);
        Self {
            inputs: self.inputs.map(f),
            actions: f(self.actions),
            action_mask: f(self.action_mask),
        }
    }

    /// Every tensor in page-locked host memory.
    pub fn pinned(self, device: Device) -> Self {
        let f = |t: Tensor| crate::qwen3_5::upload::pinned(t, device);
        Self {
            inputs: self.inputs.map(f),
            actions: f(self.actions),
            action_mask: f(self.action_mask),
        }
    }
}

/// The chunk head: `depth` hidden Linear + ReLU layers, then a linear map to `H x A`.
#[derive(Debug)]
struct ChunkHead {
    hidden: Vec<nn::Linear>,
    out: nn::Linear,
}

impl ChunkHead {
    fn new(path: nn::Path, input: i64, config: &BaselineConfig, output: i64) -> Self {
        let mut hidden = Vec::new();
        let mut width = input;
        for i in 0..config.depth {
            hidden.push(nn::linear(
                &path / "hidden" / i,
                width,
                config.hidden,
                Default::default(),
            ));
            width = config.hidden;
        }
        Self {
            hidden,
            out: nn::linear(&path / "out", width, output, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for layer in &self.hidden {
            h = layer.forward(&h).relu();
        }
        self.out.forward(&h)
    }
}

/// A baseline policy: its encoders, the chunk head and its parameters.
#[derive(Debug)]
pub struct BaselinePolicy {
    pub kind: PolicyKind,
    pub config: BaselineConfig,
    pub horizon: i64,
    pub action_dim: i64,
    pub vs: nn::VarStore,
    /// Main-view and wrist-view encoders (`pixel_resnet`).
    encoders: Vec<KeypointEncoder>,
    instruction: Option<InstructionEmbedding>,
    head: ChunkHead,
}

impl BaselinePolicy {
    /// A freshly initialised baseline of `model.kind` (from the current libtorch seed).
    pub fn new(model: &SgWamConfig, device: Device) -> Result<Self, ModelError> {
        model.baseline.validate()?;
        let config = model.baseline.clone();
        let vs = nn::VarStore::new(device);
        let root = vs.root() / BASELINE;
        let (horizon, action_dim) = (model.action_expert.horizon, model.action_expert.action_dim);
        let (encoders, instruction, features) = match model.kind {
            PolicyKind::StateMlp => (Vec::new(), None, config.state_dim),
            PolicyKind::PixelResnet => {
                let encoders: Vec<KeypointEncoder> = ["main", "wrist"]
                    .into_iter()
                    .map(|view| {
                        KeypointEncoder::new(
                            &root / "encoders" / view,
                            &config.channels,
                            config.groups,
                            config.keypoints,
                        )
                    })
                    .collect();
                let features = encoders.iter().map(KeypointEncoder::out_dim).sum::<i64>()
                    + config.text_dim
                    + config.proprio_dim;
                let instruction = InstructionEmbedding::new(
                    &root / "instruction",
                    config.text_buckets,
                    config.text_dim,
                );
                (encoders, Some(instruction), features)
            }
            PolicyKind::Sgwam => {
                return Err(ModelError::invalid_config(
                    "model.kind",
                    "sgwam is built by SgWamPolicy, not as a baseline",
                ));
            }
        };
        let head = ChunkHead::new(&root / "head", features, &config, horizon * action_dim);
        Ok(Self {
            kind: model.kind,
            config,
            horizon,
            action_dim,
            vs,
            encoders,
            instruction,
            head,
        })
    }

    /// The normalised chunk, `[B, H, A]`. `train` applies the views' random shift.
    pub fn forward(&self, inputs: &BaselineInputs, train: bool) -> Result<Tensor, ModelError> {
        let missing = |what: &str| ModelError::Input {
            name: what.into(),
            message: format!("the {} baseline needs it", self.kind.name()),
        };
        let features = match self.kind {
            PolicyKind::StateMlp => inputs
                .states
                .as_ref()
                .ok_or_else(|| missing("states"))?
                .to_kind(Kind::Float),
            _ => {
                let views = inputs.views.as_ref().ok_or_else(|| missing("views"))?;
                let (ids, mask) = inputs.text.as_ref().ok_or_else(|| missing("instruction"))?;
                let mut parts: Vec<Tensor> = self
                    .encoders
                    .iter()
                    .enumerate()
                    .map(|(view, encoder)| {
                        let images = views.select(1, view as i64).to_kind(Kind::Float) / 255.0;
                        let images = if train {
                            random_shift(&images, self.config.random_shift)
                        } else {
                            images
                        };
                        encoder.forward(&images)
                    })
                    .collect();
                let instruction = self
                    .instruction
                    .as_ref()
                    .expect("pixel baselines embed text");
                parts.push(instruction.forward(ids, mask));
                if self.config.proprio_dim > 0 {
                    let states = inputs.states.as_ref().ok_or_else(|| missing("states"))?;
                    parts.push(states.to_kind(Kind::Float));
                }
                Tensor::cat(&parts, -1)
            }
        };
        let b = features.size()[0];
        Ok(self
            .head
            .forward(&features)
            .view([b, self.horizon, self.action_dim]))
    }

    /// The masked mean squared error of the predicted chunk (training mode).
    pub fn loss(&self, batch: &BaselineBatch) -> Result<Tensor, ModelError> {
        let predicted = self.forward(&batch.inputs, true)?;
        Ok(masked_mse(&predicted, &batch.actions, &batch.action_mask))
    }

    /// Parameters by name.
    pub fn variables(&self) -> HashMap<String, Tensor> {
        self.vs.variables()
    }
}

/// `Σ m_h ||p_h − a_h||² / (A Σ m_h)` over the batch.
pub fn masked_mse(predicted: &Tensor, actions: &Tensor, mask: &Tensor) -> Tensor {
    let dim = predicted.size()[2] as f64;
    let squared =
        (predicted - actions)
            .square()
            .sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    let mask = mask.to_kind(Kind::Float);
    (squared * &mask).sum(Kind::Float) / (mask.sum(Kind::Float).clamp_min(1.0) * dim)
}

#[cfg(test)]
mod tests;
