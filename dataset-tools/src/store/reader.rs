//! Random access to a published store.
//!
//! Opening reads the manifest and every shard's index (one ranged read per shard), so the
//! reader holds all actions and states in memory and serves action chunks without I/O; an
//! image read is one ranged read of one record, checked against its CRC-32 before decoding.

use crate::error::{DatasetError, Result};
use crate::image::RgbImage;
use crate::sample::Action;
use crate::store::location::StoreLocation;
use crate::store::manifest::{EpisodeEntry, MANIFEST_FILE, Manifest};
use crate::store::shard::{FrameLocation, ShardIndex};

/// An open store. `Send + Sync`: one reader serves all loader threads.
#[derive(Debug)]
pub struct StoreReader {
    location: StoreLocation,
    manifest: Manifest,
    episodes: Vec<EpisodeData>,
}

/// Per-episode data gathered from the shard indices.
#[derive(Debug, Default)]
struct EpisodeData {
    actions: Vec<Action>,
    states: Vec<f32>,
    /// (shard number, record location) per frame.
    frames: Vec<(u32, FrameLocation)>,
}

/// Everything stored for one frame.
#[derive(Clone, Debug)]
pub struct FrameRecord {
    pub main: RgbImage,
    pub wrist: RgbImage,
    pub action: Action,
    pub state: Vec<f32>,
}

fn read_manifest_at(location: &StoreLocation, url: &str) -> Result<Manifest> {
    let bytes = location
        .get(MANIFEST_FILE)?
        .ok_or_else(|| DatasetError::NotFound {
            url: url.to_owned(),
        })?;
    Manifest::from_json(url, &bytes)
}

impl StoreReader {
    /// Opens the store at `url`: local path, `file://` or (with features) a cloud URL.
    pub fn open(url: &str) -> Result<StoreReader> {
        let location = StoreLocation::open(url, false)?;
        let manifest = read_manifest_at(&location, url)?;
        let mut episodes: Vec<EpisodeData> = manifest
            .episodes
            .iter()
            .map(|_| EpisodeData::default())
            .collect();
        let state_dim = manifest.state_dim as usize;
        for (shard_number, shard) in manifest.shards.iter().enumerate() {
            let range = shard.index_offset..shard.index_offset + shard.index_len;
            let index_bytes = location.get_range(&shard.path, range).map_err(|error| {
                DatasetError::DamagedShard {
                    shard: shard.path.clone(),
                    episode: shard.segments.first().map(|s| s.episode),
                    frame: None,
                    reason: format!("cannot read index: {error}"),
                }
            })?;
            let index = ShardIndex::decode(&shard.path, &index_bytes, shard.index_crc32)?;
            check_index_matches(&shard.path, &index, shard, state_dim)?;
            for segment in index.segments {
                let data = &mut episodes[segment.episode as usize];
                if data.frames.len() as u64 != segment.first_frame {
                    return Err(DatasetError::DamagedShard {
                        shard: shard.path.clone(),
                        episode: Some(segment.episode),
                        frame: Some(segment.first_frame),
                        reason: "segments out of order".into(),
                    });
                }
                data.actions.extend(segment.actions);
                data.states.extend(segment.states);
                data.frames
                    .extend(segment.frames.into_iter().map(|f| (shard_number as u32, f)));
            }
        }
        Ok(StoreReader {
            location,
            manifest,
            episodes,
        })
    }

    /// The manifest of the store at `url` alone, without its shards: what serving a policy
    /// needs of its training store (the action and state statistics).
    pub fn read_manifest(url: &str) -> Result<Manifest> {
        read_manifest_at(&StoreLocation::open(url, false)?, url)
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The URL the store was opened from.
    pub fn url(&self) -> &str {
        self.location.url()
    }

    /// Number of episodes.
    pub fn n_episodes(&self) -> u64 {
        self.manifest.episodes.len() as u64
    }

    /// Manifest entry of an episode.
    pub fn episode(&self, episode: u64) -> Result<&EpisodeEntry> {
        self.manifest
            .episodes
            .get(episode as usize)
            .ok_or_else(|| DatasetError::OutOfRange {
                episode,
                frame: 0,
                reason: format!("the store has {} episodes", self.manifest.episodes.len()),
            })
    }

    /// The instruction of an episode.
    pub fn instruction(&self, episode: u64) -> Result<&str> {
        let task = self.episode(episode)?.task_index;
        Ok(self
            .manifest
            .instruction(task)
            .expect("manifest checked task indices"))
    }

    /// All raw (unnormalized) actions of an episode.
    pub fn actions(&self, episode: u64) -> Result<&[Action]> {
        self.episode(episode)?;
        Ok(&self.episodes[episode as usize].actions)
    }

    /// The raw proprio state at a frame.
    pub fn state(&self, episode: u64, frame: u64) -> Result<&[f32]> {
        self.check_frame(episode, frame)?;
        let dim = self.manifest.state_dim as usize;
        let start = frame as usize * dim;
        Ok(&self.episodes[episode as usize].states[start..start + dim])
    }

    /// Reads and checks a frame's record but decodes only the main camera (the teacher
    /// cache needs nothing else).
    pub fn read_main_image(&self, episode: u64, frame: u64) -> Result<RgbImage> {
        self.decode_record(episode, frame, false)
            .map(|(main, _)| main)
    }

    /// Reads, checks and decodes both camera images of a frame.
    pub fn read_images(&self, episode: u64, frame: u64) -> Result<(RgbImage, RgbImage)> {
        self.decode_record(episode, frame, true)
            .map(|(main, wrist)| (main, wrist.expect("the wrist view was decoded")))
    }

    /// One ranged read of a frame's record, its CRC checked, the main image (and, with
    /// `wrist`, the wrist image) decoded.
    fn decode_record(
        &self,
        episode: u64,
        frame: u64,
        wrist: bool,
    ) -> Result<(RgbImage, Option<RgbImage>)> {
        self.check_frame(episode, frame)?;
        let (shard_number, location) = self.episodes[episode as usize].frames[frame as usize];
        let shard = &self.manifest.shards[shard_number as usize];
        let damaged = |reason: String| DatasetError::DamagedShard {
            shard: shard.path.clone(),
            episode: Some(episode),
            frame: Some(frame),
            reason,
        };
        let bytes = self
            .location
            .get_range(&shard.path, location.range())
            .map_err(|e| damaged(format!("cannot read record: {e}")))?;
        let crc = crc32fast::hash(&bytes);
        if crc != location.crc32 || bytes.len() as u64 != location.range().end - location.offset {
            return Err(damaged(format!(
                "record crc32 {crc:08x}, expected {:08x}",
                location.crc32
            )));
        }
        let (main_bytes, wrist_bytes) = bytes.split_at(location.main_len as usize);
        let codec = self.manifest.image_codec;
        let main = codec
            .decode(main_bytes, self.manifest.main_camera)
            .map_err(|e| damaged(e.to_string()))?;
        let wrist = wrist
            .then(|| codec.decode(wrist_bytes, self.manifest.wrist_camera))
            .transpose()
            .map_err(|e| damaged(e.to_string()))?;
        Ok((main, wrist))
    }

    /// Everything stored for a frame.
    pub fn read_frame(&self, episode: u64, frame: u64) -> Result<FrameRecord> {
        let (main, wrist) = self.read_images(episode, frame)?;
        Ok(FrameRecord {
            main,
            wrist,
            action: self.actions(episode)?[frame as usize],
            state: self.state(episode, frame)?.to_vec(),
        })
    }

    fn check_frame(&self, episode: u64, frame: u64) -> Result<()> {
        let n_frames = self.episode(episode)?.n_frames;
        if frame >= n_frames {
            return Err(DatasetError::OutOfRange {
                episode,
                frame,
                reason: format!("episode has {n_frames} frames"),
            });
        }
        Ok(())
    }
}

fn check_index_matches(
    path: &str,
    index: &ShardIndex,
    shard: &crate::store::manifest::ShardEntry,
    state_dim: usize,
) -> Result<()> {
    let damaged = |reason: String| DatasetError::DamagedShard {
        shard: path.to_owned(),
        episode: None,
        frame: None,
        reason,
    };
    if index.state_dim != state_dim {
        return Err(damaged(format!(
            "index state_dim {}, manifest {state_dim}",
            index.state_dim
        )));
    }
    let from_index: Vec<(u64, u64, u64)> = index
        .segments
        .iter()
        .map(|s| (s.episode, s.first_frame, s.frames.len() as u64))
        .collect();
    let from_manifest: Vec<(u64, u64, u64)> = shard
        .segments
        .iter()
        .map(|s| (s.episode, s.first_frame, s.n_frames))
        .collect();
    if from_index != from_manifest {
        return Err(damaged("index segments differ from the manifest".into()));
    }
    let data_end = shard.index_offset;
    for segment in &index.segments {
        for (i, frame) in segment.frames.iter().enumerate() {
            if frame.range().end > data_end || frame.offset < crate::store::shard::HEADER_LEN {
                return Err(DatasetError::DamagedShard {
                    shard: path.to_owned(),
                    episode: Some(segment.episode),
                    frame: Some(segment.first_frame + i as u64),
                    reason: "record outside the shard's data".into(),
                });
            }
        }
    }
    Ok(())
}
