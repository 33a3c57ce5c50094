//! Builds one [`Sample`] from the store: chunks with padding masks, the future frame, and the
//! image transforms (orientation, crop, resize, jitter).

use std::sync::Arc;

use crate::error::Result;
use crate::image::ImageSize;
use crate::image::RgbImage;
use crate::loader::augment::{ColorJitter, CropWindow};
use crate::loader::config::{LoaderConfig, LoaderViews};
use crate::loader::schedule::SampleKey;
use crate::normalize::Normalizer;
use crate::rng::{Rng, derive_seed};
use crate::sample::{Action, Sample};
use crate::store::StoreReader;
use crate::teacher_cache::TeacherCache;

/// Everything a decode thread needs; shared by all of them.
#[derive(Debug)]
pub struct SampleAssembler {
    pub reader: Arc<StoreReader>,
    pub normalizer: Normalizer,
    pub config: LoaderConfig,
    /// The main view's cached teacher features, when the loader is configured with a cache.
    pub teacher_cache: Option<TeacherCache>,
}

/// Actions `a_start .. a_{start+len-1}`, the last action repeated past the end, and the mask.
pub fn padded_chunk(actions: &[Action], start: usize, len: usize) -> (Vec<Action>, Vec<bool>) {
    debug_assert!(!actions.is_empty());
    let last = actions.len() - 1;
    (0..len)
        .map(|k| {
            let index = start + k;
            (actions[index.min(last)], index <= last)
        })
        .unzip()
}

impl SampleAssembler {
    /// The sample for `key`, at stream `position` of `epoch` (which seeds its augmentation).
    pub fn build(&self, key: SampleKey, epoch: u64, position: u64) -> Result<Sample> {
        let reader = &self.reader;
        let episode = reader.episode(key.episode)?;
        let raw_actions = reader.actions(key.episode)?;
        let actions: Vec<Action> = raw_actions
            .iter()
            .map(|a| self.normalizer.normalize_action(a))
            .collect();
        let t = key.frame as usize;
        let (action_chunk, action_mask) = padded_chunk(&actions, t, self.config.horizon);
        let (intervening_actions, intervening_mask) = padded_chunk(&actions, t, self.config.delta);
        let last = episode.n_frames - 1;
        let future_frame = (key.frame + self.config.delta as u64).min(last);
        let future_clamped = key.frame + self.config.delta as u64 > last;

        let empty = || RgbImage::new(ImageSize::square(0));
        let (current, future) = match self.config.views {
            LoaderViews::CurrentAndFuture => (
                Some(reader.read_images(key.episode, key.frame)?),
                Some(reader.read_images(key.episode, future_frame)?),
            ),
            LoaderViews::Current => (Some(reader.read_images(key.episode, key.frame)?), None),
            LoaderViews::None => (None, None),
        };
        let mut rng = Rng::new(derive_seed(&[self.config.seed, epoch, position, 0xA116]));
        let (main, wrist) = current.unwrap_or_else(|| (empty(), empty()));
        let (future_main, future_wrist) = future.unwrap_or_else(|| (empty(), empty()));
        let [main_image, future_main_image] =
            self.transform_view([main, future_main], true, &mut rng);
        let [wrist_image, future_wrist_image] =
            self.transform_view([wrist, future_wrist], false, &mut rng);

        Ok(Sample {
            episode: key.episode,
            frame: key.frame,
            task_index: episode.task_index,
            instruction: reader.instruction(key.episode)?.to_owned(),
            main_image,
            wrist_image,
            state: self
                .normalizer
                .normalize_state(reader.state(key.episode, key.frame)?),
            action_chunk,
            action_mask,
            intervening_actions,
            intervening_mask,
            future_main_image,
            future_wrist_image,
            future_frame,
            future_clamped,
            teacher_features: self
                .teacher_cache
                .as_ref()
                .map(|cache| cache.features(key.episode, key.frame))
                .transpose()?,
        })
    }

    /// Orientation, then crop, resize and jitter with one draw for both frames of a view.
    fn transform_view(
        &self,
        mut frames: [RgbImage; 2],
        is_main: bool,
        rng: &mut Rng,
    ) -> [RgbImage; 2] {
        let augmentation = &self.config.augmentation;
        if self.reader.manifest().orientation != self.config.orientation {
            frames.iter_mut().for_each(RgbImage::rotate_180);
        }
        // Frames the configured views leave out are empty: nothing to crop.
        let crop_allowed = augmentation.spatial
            && (!is_main || augmentation.main_view_spatial_allowed)
            && !frames[0].data.is_empty();
        let crop = crop_allowed
            .then(|| CropWindow::sample(frames[0].size(), augmentation.crop_scale, rng));
        let jitter = augmentation
            .photometric
            .then(|| ColorJitter::sample(augmentation, rng));
        frames.map(|frame| {
            // A frame the configured views leave out stays empty.
            if frame.data.is_empty() {
                return frame;
            }
            let native_size = frame.size();
            let frame = match crop {
                Some(window) => window.apply(&frame),
                None => frame,
            };
            let target = self.config.image_size.unwrap_or(native_size);
            let mut frame = if frame.size() == target {
                frame
            } else {
                frame.resize(target)
            };
            if let Some(jitter) = jitter {
                jitter.apply(&mut frame);
            }
            frame
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_pad_with_the_last_action_and_mask_it() {
        let actions: Vec<Action> = (0..5).map(|i| [i as f32; 7]).collect();
        let (chunk, mask) = padded_chunk(&actions, 3, 4);
        assert_eq!(
            chunk.iter().map(|a| a[0]).collect::<Vec<_>>(),
            vec![3.0, 4.0, 4.0, 4.0]
        );
        assert_eq!(mask, vec![true, true, false, false]);
        let (chunk, mask) = padded_chunk(&actions, 0, 3);
        assert_eq!(
            chunk.iter().map(|a| a[0]).collect::<Vec<_>>(),
            vec![0.0, 1.0, 2.0]
        );
        assert!(mask.iter().all(|&m| m));
    }
}
