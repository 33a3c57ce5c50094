//! Samples from a `sgwam-dataset` store through its loader (sharded per rank, resumable).

use sgwam_dataset::{Cursor, Loader, LoaderConfig};

use super::trainer::SampleSource;
use crate::preprocess::RgbImage;
use crate::sgwam::batch::TrainingSample;

/// A rank's stream of samples from a store.
pub struct StoreSource {
    loader: Loader,
    seed: u64,
    rank: u64,
    world_size: u64,
}

impl StoreSource {
    pub fn new(url: &str, config: LoaderConfig) -> anyhow::Result<Self> {
        let (seed, rank, world_size) = (config.seed, config.rank as u64, config.world_size as u64);
        // The store's error stays in the chain: the worker classes a missing or unreadable
        // store as a storage fault.
        let loader = Loader::new(url, config)
            .map_err(|err| anyhow::Error::new(err).context(format!("opening the store {url}")))?;
        Ok(Self {
            loader,
            seed,
            rank,
            world_size,
        })
    }

    /// Fails unless the loader's teacher cache holds `[tokens, dim]` features per frame: the
    /// geometry loss needs one target per VLM main-view token, of the projector's width.
    pub fn check_teacher_layout(&self, tokens: usize, dim: usize) -> anyhow::Result<()> {
        let Some(cache) = self.loader.teacher_cache() else {
            anyhow::bail!("the geometry loss needs data.teacher_cache");
        };
        let layout = cache.manifest().layout;
        if (layout.tokens as usize, layout.dim as usize) != (tokens, dim) {
            anyhow::bail!(
                "the teacher cache holds [{}, {}] features per frame (teacher: {}), but the \
                 model needs [{tokens}, {dim}] ({tokens} main-view tokens, \
                 model.geometry.teacher_dim {dim})",
                layout.tokens,
                layout.dim,
                cache.manifest().teacher
            );
        }
        Ok(())
    }

    /// The flow-noise seed of the sample at `index` of this rank's part of `epoch`: a function
    /// of its global position in the epoch (the loader deals positions round-robin), so the
    /// noise does not depend on the world size.
    fn noise_seed(&self, cursor: Cursor, offset: u64) -> u64 {
        let global = (cursor.index + offset) * self.world_size + self.rank;
        let mut z = self.seed
            ^ cursor.epoch.wrapping_mul(0xA076_1D64_78BD_642F)
            ^ global.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z ^ (z >> 31)
    }
}

impl SampleSource for StoreSource {
    fn next_batch(&mut self, _batch_size: usize) -> anyhow::Result<Vec<TrainingSample>> {
        let batch = self
            .loader
            .next_batch()
            .map_err(|err| anyhow::Error::new(err).context("reading the store"))?;
        let cursor = batch.cursor;
        Ok(batch
            .samples
            .into_iter()
            .enumerate()
            .map(|(offset, sample)| {
                let masked = |actions: Vec<[f32; 7]>, mask: &[bool]| -> Vec<Vec<f32>> {
                    actions
                        .into_iter()
                        .zip(mask)
                        .map(|(a, &valid)| {
                            if valid {
                                a.to_vec()
                            } else {
                                vec![0.0; a.len()]
                            }
                        })
                        .collect()
                };
                TrainingSample {
                    main_image: convert(sample.main_image),
                    wrist_image: convert(sample.wrist_image),
                    future_main_image: convert(sample.future_main_image),
                    future_wrist_image: convert(sample.future_wrist_image),
                    instruction: sample.instruction,
                    actions: masked(sample.action_chunk, &sample.action_mask),
                    action_mask: sample.action_mask,
                    intervening_actions: masked(
                        sample.intervening_actions,
                        &sample.intervening_mask,
                    ),
                    teacher_features: sample.teacher_features.map(|t| t.data),
                    state: sample.state,
                    noise_seed: self.noise_seed(cursor, offset as u64),
                }
            })
            .collect())
    }

    fn cursor(&self) -> serde_json::Value {
        serde_json::to_value(self.loader.cursor()).expect("a cursor serializes")
    }

    fn normalizer(&self) -> Option<sgwam_dataset::Normalizer> {
        Some(self.loader.normalizer().clone())
    }

    fn instructions(&self) -> anyhow::Result<Vec<String>> {
        Ok(self
            .loader
            .manifest()
            .tasks
            .iter()
            .map(|task| task.instruction.clone())
            .collect())
    }

    fn restore(&mut self, cursor: &serde_json::Value) -> anyhow::Result<()> {
        let cursor: Cursor = serde_json::from_value(cursor.clone())?;
        self.loader
            .seek(cursor)
            .map_err(|err| anyhow::anyhow!("seeking the store: {err}"))
    }
}

fn convert(image: sgwam_dataset::RgbImage) -> RgbImage {
    RgbImage {
        height: image.height as i64,
        width: image.width as i64,
        pixels: image.data,
    }
}
