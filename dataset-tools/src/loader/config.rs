//! The loader's configuration: a typed serde struct whose defaults are SG-WAM's.

use serde::{Deserialize, Serialize};

use crate::error::{DatasetError, Result};
use crate::image::ImageSize;
use crate::normalize::Normalization;
use crate::store::ImageOrientation;

/// How the loader samples, shards, decodes and transforms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoaderConfig {
    /// Action chunk length H.
    pub horizon: usize,
    /// Frames between `V_t` and `V_{t+Delta}`; also the number of intervening actions.
    pub delta: usize,
    /// Resize both views to this size; `None` keeps the store's size.
    pub image_size: Option<ImageSize>,
    /// Seed of the epoch orders and augmentations.
    pub seed: u64,
    /// This process's rank and the number of ranks; each rank sees a disjoint part of every
    /// epoch.
    pub rank: usize,
    pub world_size: usize,
    /// Samples per batch on this rank.
    pub batch_size: usize,
    /// Which camera frames each sample decodes.
    pub views: LoaderViews,
    /// Decode threads.
    pub num_threads: usize,
    /// Batches decoded ahead of the consumer; with `batch_size` it bounds memory.
    pub prefetch_batches: usize,
    /// Action normalization; the gripper stays raw.
    pub normalization: Normalization,
    /// Also normalize the proprio state (same mode, every dimension).
    pub normalize_state: bool,
    /// The orientation the loader presents; frames stored otherwise are rotated.
    pub orientation: ImageOrientation,
    pub augmentation: AugmentationConfig,
    /// URL of a teacher-feature cache of this store (`sgwam-dataset teacher-cache` prints
    /// it); samples then carry `teacher_features`. A missing, unfinished or stale cache is an
    /// error when the loader opens.
    pub teacher_cache: Option<String>,
    /// When set, the cache must have been built by this teacher (its
    /// `teacher_weights_sha256`, which `teacher-cache` prints).
    pub teacher_sha256: Option<String>,
}

/// Which camera frames a sample carries; the ones left out are empty (0 x 0) images, and
/// are neither read nor decoded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoaderViews {
    /// Both views at `t` and at `t + Delta` (SG-WAM: the EMA target reads the future ones).
    #[default]
    CurrentAndFuture,
    /// Both views at `t` only (a policy without a world model).
    Current,
    /// No images (a policy of the state alone).
    None,
}

/// Training-time image augmentation; a training config's `data.augmentation`.
pub use sgwam_config::data::AugmentationConfig;

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            horizon: 8,
            delta: 8,
            image_size: Some(ImageSize::square(224)),
            seed: 0,
            rank: 0,
            world_size: 1,
            batch_size: 32,
            views: LoaderViews::CurrentAndFuture,
            num_threads: 4,
            prefetch_batches: 2,
            normalization: Normalization::MinMax,
            normalize_state: false,
            orientation: ImageOrientation::Rotated180,
            augmentation: AugmentationConfig::default(),
            teacher_cache: None,
            teacher_sha256: None,
        }
    }
}

impl LoaderConfig {
    /// Checks the values; each error names its field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("horizon", self.horizon),
            ("delta", self.delta),
            ("world_size", self.world_size),
            ("batch_size", self.batch_size),
            ("num_threads", self.num_threads),
            ("prefetch_batches", self.prefetch_batches),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(DatasetError::config(field, "must be at least 1"));
            }
        }
        if self.rank >= self.world_size {
            return Err(DatasetError::config(
                "rank",
                format!("{} >= world_size {}", self.rank, self.world_size),
            ));
        }
        if let Some(size) = self.image_size
            && (size.height == 0 || size.width == 0)
        {
            return Err(DatasetError::config("image_size", "must be non-zero"));
        }
        self.augmentation.validate().map_err(|(field, message)| {
            DatasetError::config(format!("augmentation.{field}"), message)
        })?;
        if self.teacher_cache.is_some()
            && self.augmentation.spatial
            && self.augmentation.main_view_spatial_allowed
        {
            return Err(DatasetError::config(
                "augmentation.main_view_spatial_allowed",
                "cached teacher features describe the uncropped main view",
            ));
        }
        if self.teacher_sha256.is_some() && self.teacher_cache.is_none() {
            return Err(DatasetError::config(
                "teacher_sha256",
                "names a teacher but no teacher_cache is configured",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_sgwam_and_validate() {
        let config = LoaderConfig::default();
        assert_eq!((config.horizon, config.delta), (8, 8));
        config.validate().unwrap();
    }

    #[test]
    fn partial_json_fills_defaults_and_unknown_fields_fail() {
        let config: LoaderConfig =
            serde_json::from_str(r#"{"batch_size": 4, "normalization": "q01q99"}"#).unwrap();
        assert_eq!(config.batch_size, 4);
        assert_eq!(config.normalization, Normalization::Q01Q99);
        assert_eq!(config.horizon, 8);
        assert!(serde_json::from_str::<LoaderConfig>(r#"{"horizn": 4}"#).is_err());
    }

    #[test]
    fn invalid_values_name_the_field() {
        let config = LoaderConfig {
            rank: 2,
            world_size: 2,
            ..LoaderConfig::default()
        };
        assert!(config.validate().unwrap_err().to_string().contains("rank"));
        let config = LoaderConfig {
            batch_size: 0,
            ..LoaderConfig::default()
        };
        assert!(
            config
                .validate()
                .unwrap_err()
                .to_string()
                .contains("batch_size")
        );
    }
}
