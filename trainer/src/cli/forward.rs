//! `sgwam-trainer forward`: the backbone's forward pass, for parity checks against
//! transformers and as the smallest end-to-end run.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};

use super::parse_device;
use clap::{Args, ValueEnum};
use tch::{Device, Kind, Tensor, nn};

use sgwam_trainer::preprocess::{
    self, ImageProcessorConfig, PaddingSide, Pixels, PromptSample, QwenTokenizer, RgbImage,
};
use sgwam_trainer::qwen3_5::{GridThw, MultimodalBatch, Qwen3_5Config, Qwen3_5Model};

#[derive(Debug, Args)]
pub struct ForwardArgs {
    /// Hugging Face checkpoint directory (config.json, model.safetensors[.index.json],
    /// tokenizer.json). Without it, a random-weight model of `--preset` is used.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Preset of the random-weight model when no `--model` is given.
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Seed of the random weights and of the synthetic images.
    #[arg(long, default_value_t = 0)]
    seed: i64,
    /// A safetensors file with the processor's outputs: input_ids, attention_mask [B,T] int64,
    /// pixel_values [N,1536] f32, image_grid_thw [N,3] int64.
    #[arg(long, conflicts_with_all = ["images", "text"])]
    input: Option<PathBuf>,
    /// Comma-separated image files of one sample (main view first). Without `--input` and
    /// `--images`, two synthetic 224x224 views are used.
    #[arg(long, value_delimiter = ',')]
    images: Vec<PathBuf>,
    /// The instruction that follows the images.
    #[arg(
        long,
        default_value = "pick up the red block and place it on the plate"
    )]
    text: String,
    /// Where to write last_hidden_state [B,T,D] f32 (and the inputs used) as safetensors.
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    dtype: Precision,
    /// `cpu`, `cuda`, `cuda:N`, or `auto` (CUDA when available).
    #[arg(long, default_value = "auto")]
    device: String,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Precision {
    F32,
    Bf16,
}

pub fn run(args: ForwardArgs) -> anyhow::Result<()> {
    let device = parse_device(&args.device)?;
    let (vs, model, tokenizer) = build_model(&args, device)?;
    if matches!(args.dtype, Precision::Bf16) {
        let mut vs = vs;
        vs.bfloat16();
    }
    let batch = match &args.input {
        Some(path) => read_batch(path)?,
        None => {
            let images = load_or_synthesize_images(&args)?;
            let samples = [PromptSample {
                images: &images,
                instruction: &args.text,
            }];
            preprocess::build_batch(
                &samples,
                &tokenizer,
                &ImageProcessorConfig::default(),
                PaddingSide::Right,
            )?
        }
    };
    let started = Instant::now();
    let hidden = tch::no_grad(|| model.forward(&batch))?;
    let hidden = hidden.to_kind(Kind::Float).to_device(Device::Cpu);
    let elapsed = started.elapsed();
    let size = hidden.size();
    println!(
        "forward: {} sequence(s) x {} tokens -> last_hidden_state {:?} on {:?} in {:.1} ms",
        size[0],
        size[1],
        size,
        device,
        elapsed.as_secs_f64() * 1e3
    );
    println!(
        "last_hidden_state: mean {:.6}, std {:.6}, first values {:?}",
        hidden.mean(Kind::Float).double_value(&[]),
        hidden.std(true).double_value(&[]),
        Vec::<f32>::try_from(hidden.flatten(0, -1).narrow(0, 0, 4))?
    );
    if let Some(out) = &args.out {
        let patches = batch
            .pixel_values
            .patches(Device::Cpu)
            .map_err(anyhow::Error::msg)?;
        let grid = Tensor::from_slice(&batch.image_grid_thw.concat()).view([-1, 3]);
        Tensor::write_safetensors(
            &[
                ("last_hidden_state", &hidden),
                ("input_ids", &batch.input_ids),
                ("attention_mask", &batch.attention_mask),
                ("pixel_values", &patches),
                ("image_grid_thw", &grid),
            ],
            out,
        )
        .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn build_model(
    args: &ForwardArgs,
    device: Device,
) -> anyhow::Result<(nn::VarStore, Qwen3_5Model, QwenTokenizer)> {
    match &args.model {
        Some(dir) => {
            let (vs, model, report) = Qwen3_5Model::from_pretrained(dir, device)?;
            tracing::info!(loaded = report.loaded, ignored = report.ignored.len(), dir = %dir.display(), "loaded checkpoint");
            let tokenizer_path = dir.join("tokenizer.json");
            let tokenizer = if tokenizer_path.exists() {
                QwenTokenizer::from_file(&tokenizer_path)?
            } else if args.input.is_some() {
                QwenTokenizer::byte_level()
            } else {
                bail!(
                    "{} has no tokenizer.json; pass --input with pre-tokenized inputs",
                    dir.display()
                );
            };
            Ok((vs, model, tokenizer))
        }
        None => {
            let config = Qwen3_5Config::preset(&args.preset)?.with_byte_tokenizer_ids();
            tch::manual_seed(args.seed);
            let vs = nn::VarStore::new(device);
            let model = Qwen3_5Model::new(&vs.root(), &config);
            println!(
                "model: preset `{}` with RANDOM weights (seed {}), {} parameters",
                args.preset,
                args.seed,
                count_parameters(&vs)
            );
            Ok((vs, model, QwenTokenizer::byte_level()))
        }
    }
}

/// The number of scalar parameters in a VarStore.
pub fn count_parameters(vs: &nn::VarStore) -> i64 {
    vs.variables().values().map(|t| t.numel() as i64).sum()
}

fn load_or_synthesize_images(args: &ForwardArgs) -> anyhow::Result<Vec<RgbImage>> {
    if !args.images.is_empty() {
        return Ok(args
            .images
            .iter()
            .map(|path| RgbImage::open(path))
            .collect::<Result<_, _>>()?);
    }
    Ok((0..2)
        .map(|view| synthetic_view(224, 224, args.seed as u64 * 2 + view))
        .collect())
}

/// A deterministic stand-in camera view: a gradient background with a coloured square.
fn synthetic_view(height: i64, width: i64, seed: u64) -> RgbImage {
    let mut pixels = Vec::with_capacity((height * width * 3) as usize);
    let offset = (seed * 37 % 97) as i64;
    for y in 0..height {
        for x in 0..width {
            let inside = (y - offset - 60).abs() < 30 && (x - offset - 80).abs() < 30;
            let rgb = if inside {
                [200, 40, 40]
            } else {
                [
                    (x * 255 / width) as u8,
                    (y * 255 / height) as u8,
                    (seed * 50 % 255) as u8,
                ]
            };
            pixels.extend_from_slice(&rgb);
        }
    }
    RgbImage {
        height,
        width,
        pixels,
    }
}

fn read_batch(path: &PathBuf) -> anyhow::Result<MultimodalBatch> {
    let tensors =
        Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
    let take = |name: &str| -> anyhow::Result<Tensor> {
        tensors
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t.shallow_clone())
            .with_context(|| format!("{} has no tensor `{name}`", path.display()))
    };
    let grid = take("image_grid_thw")?.to_kind(Kind::Int64);
    let rows = Vec::<i64>::try_from(grid.flatten(0, -1))?;
    let image_grid_thw: Vec<GridThw> = rows.chunks(3).map(|r| [r[0], r[1], r[2]]).collect();
    Ok(MultimodalBatch {
        input_ids: take("input_ids")?.to_kind(Kind::Int64),
        attention_mask: take("attention_mask")?.to_kind(Kind::Int64),
        pixel_values: Pixels::Patches(take("pixel_values")?),
        image_grid_thw,
        layout: None,
    })
}
