//! The data-side settings a training config shares with the `sgwam-dataset` loader, which
//! re-exports them: how actions are normalised and how frames are augmented.

use serde::{Deserialize, Serialize};

/// How actions (and, if enabled, states) are mapped to the model's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Normalization {
    /// `2 (x - min) / (max - min) - 1`.
    #[default]
    #[serde(rename = "minmax", alias = "min_max")]
    MinMax,
    /// `clip(2 (x - q01) / (q99 - q01) - 1, -1, 1)`.
    #[serde(rename = "q01q99", alias = "q01_q99", alias = "quantiles")]
    Q01Q99,
}

/// Training-time image augmentation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentationConfig {
    /// Colour jitter (brightness, contrast, saturation), the same for `V_t` and `V_{t+Delta}`.
    pub photometric: bool,
    /// Maximum relative brightness change, e.g. 0.2 = x[0.8, 1.2].
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    /// Random crops (then resized back): always for the wrist view when on.
    pub spatial: bool,
    /// Side of the crop relative to the image (openvla's 0.9 area is ~0.95 side).
    pub crop_scale: f32,
    /// Whether the main view may be cropped too. Must stay `false` while the geometry loss
    /// uses cached teacher features: they describe the uncropped frame.
    pub main_view_spatial_allowed: bool,
}

impl Default for AugmentationConfig {
    fn default() -> Self {
        AugmentationConfig {
            photometric: false,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            spatial: false,
            crop_scale: 0.95,
            main_view_spatial_allowed: false,
        }
    }
}

impl AugmentationConfig {
    /// Checks the values; the error is (field, what is wrong), the field relative to the
    /// augmentation table.
    pub fn validate(&self) -> Result<(), (&'static str, &'static str)> {
        if !(0.5..=1.0).contains(&self.crop_scale) {
            return Err(("crop_scale", "must be in [0.5, 1]"));
        }
        for (field, value) in [
            ("brightness", self.brightness),
            ("contrast", self.contrast),
            ("saturation", self.saturation),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err((field, "must be in [0, 1]"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_ranges_are_named() {
        AugmentationConfig::default().validate().unwrap();
        let crop = AugmentationConfig {
            crop_scale: 0.2,
            ..Default::default()
        };
        assert_eq!(crop.validate().unwrap_err().0, "crop_scale");
        let jitter = AugmentationConfig {
            contrast: 1.5,
            ..Default::default()
        };
        assert_eq!(jitter.validate().unwrap_err().0, "contrast");
        let mode: Normalization = serde_json::from_str("\"quantiles\"").unwrap();
        assert_eq!(mode, Normalization::Q01Q99);
    }
}
