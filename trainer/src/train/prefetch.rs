//! The data pipeline in front of the training step: samples from the source, preprocessed
//! into a batch (resize, patches, tokens), pinned, then copied to the device.
//!
//! With `train.prefetch_batches > 0` a thread of its own reads samples and that many batches
//! are preprocessed at once, each on a thread of its own, so the training thread only waits
//! for the host-to-device copy. Reading is sequential and building is not because building is
//! the expensive part: the small SG-WAM's model step takes 77 ms at batch 64 on an H200 and
//! building its batch (four images a sample resized, normalised, patchified and pinned) 320
//! ms, so one builder would leave the device idle four fifths of the time. The batches and
//! their order are the same as without it: the thread owns the source, walks it in order,
//! and hands the built batches out in the order they were read. The resume cursor is the one after the last batch *handed out*, not
//! after the last one read ahead, so a checkpoint never skips the prefetched batches.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use anyhow::Context;
use tch::Device;

use super::model::{ModelBatch, ModelBatchBuilder};
use super::trainer::SampleSource;
use crate::sgwam::batch::TrainingSample;

/// A source that can move to the prefetch thread.
pub type SendSource = Box<dyn SampleSource + Send>;

/// A batch on its way to the device.
pub struct PreparedBatch {
    /// On the CPU, pinned when the training device is a GPU.
    pub batch: ModelBatch,
    pub samples: usize,
    /// The source's cursor after this batch.
    pub cursor: serde_json::Value,
}

enum Worker {
    /// Not reading ahead: the source is here (depth 0, or the thread is not started yet).
    Idle(SendSource),
    Running {
        batches: Receiver<anyhow::Result<PreparedBatch>>,
        thread: JoinHandle<SendSource>,
    },
    /// Only while switching between the other two.
    Switching,
}

pub struct DataPipeline {
    worker: Worker,
    builder: Arc<ModelBatchBuilder>,
    batch_size: usize,
    depth: usize,
    device: Device,
    /// The cursor after the last batch handed out.
    cursor: serde_json::Value,
}

impl DataPipeline {
    pub fn new(
        source: SendSource,
        builder: ModelBatchBuilder,
        batch_size: usize,
        depth: usize,
        device: Device,
    ) -> Self {
        Self {
            cursor: source.cursor(),
            worker: Worker::Idle(source),
            builder: Arc::new(builder),
            batch_size,
            depth,
            device,
        }
    }

    /// The next batch, on the training device, and how many samples it holds.
    pub fn next_batch(&mut self) -> anyhow::Result<(ModelBatch, usize)> {
        let prepared = match &mut self.worker {
            Worker::Idle(source) if self.depth == 0 => {
                prepare(source.as_mut(), &self.builder, self.batch_size, self.device)?
            }
            Worker::Idle(_) => {
                self.start();
                return self.next_batch();
            }
            Worker::Running { batches, .. } => match batches.recv() {
                Ok(prepared) => prepared?,
                // The thread ended without sending its error: it panicked.
                Err(_) => return Err(self.stop().unwrap_err()),
            },
            Worker::Switching => unreachable!("the pipeline is never left switching"),
        };
        self.cursor = prepared.cursor;
        let batch = prepared.batch.to_device(self.device);
        Ok((batch, prepared.samples))
    }

    /// The cursor after the last batch handed out (what a checkpoint records).
    pub fn cursor(&self) -> serde_json::Value {
        self.cursor.clone()
    }

    /// Moves the source to `cursor`, discarding what was read ahead.
    pub fn restore(&mut self, cursor: &serde_json::Value) -> anyhow::Result<()> {
        self.stop()?;
        let Worker::Idle(source) = &mut self.worker else {
            unreachable!("stop leaves the source here")
        };
        source.restore(cursor)?;
        self.cursor = source.cursor();
        Ok(())
    }

    fn start(&mut self) {
        let Worker::Idle(source) = std::mem::replace(&mut self.worker, Worker::Switching) else {
            unreachable!("start runs only when idle")
        };
        // `depth` batches building and one waiting: as many ahead as one builder and a
        // channel of `depth` kept.
        let (sender, batches) = sync_channel(1);
        let builder = Arc::clone(&self.builder);
        let (batch_size, depth, device) = (self.batch_size, self.depth, self.device);
        let thread = std::thread::Builder::new()
            .name("sgwam-prefetch".into())
            .spawn(move || read_ahead(source, builder, batch_size, depth, device, &sender))
            .expect("spawning the prefetch thread");
        self.worker = Worker::Running { batches, thread };
    }

    /// Stops reading ahead and takes the source back.
    fn stop(&mut self) -> anyhow::Result<()> {
        match std::mem::replace(&mut self.worker, Worker::Switching) {
            Worker::Running { batches, thread } => {
                // Closing the channel ends the thread at its next send.
                drop(batches);
                match thread.join() {
                    Ok(source) => self.worker = Worker::Idle(source),
                    Err(panic) => {
                        anyhow::bail!(
                            "the data prefetch thread panicked: {}",
                            panic_message(&*panic)
                        );
                    }
                }
            }
            other => self.worker = other,
        }
        Ok(())
    }
}

impl Drop for DataPipeline {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

/// The prefetch thread: reads batches in order and builds up to `depth` of them at once,
/// handing them out in the order they were read, until the channel closes or a batch fails
/// (the error goes to the training thread, which ends the run with it).
fn read_ahead(
    mut source: SendSource,
    builder: Arc<ModelBatchBuilder>,
    batch_size: usize,
    depth: usize,
    device: Device,
    sender: &SyncSender<anyhow::Result<PreparedBatch>>,
) -> SendSource {
    let mut building: VecDeque<JoinHandle<anyhow::Result<PreparedBatch>>> = VecDeque::new();
    loop {
        let samples = match source.next_batch(batch_size) {
            Ok(samples) => samples,
            Err(err) => {
                // The batches read before the failure go out first, in order.
                while let Some(handle) = building.pop_front() {
                    if sender.send(joined(handle)).is_err() {
                        break;
                    }
                }
                let _ = sender.send(Err(err));
                return settled(source, building);
            }
        };
        let cursor = source.cursor();
        let builder = Arc::clone(&builder);
        let handle = std::thread::Builder::new()
            .name("sgwam-batch".into())
            .spawn(move || {
                // Builders run `depth` at once: one libtorch thread each shares the cores
                // instead of starting a team of one a core each (25 % slower alone on two
                // cores, docs/measurements.md).
                crate::aten_ext::intra_op_threads_here(1);
                build(&builder, samples, cursor, device)
            })
            .expect("spawning a batch-building thread");
        building.push_back(handle);
        if building.len() >= depth.max(1) {
            let prepared = joined(building.pop_front().expect("a batch is building"));
            let failed = prepared.is_err();
            if sender.send(prepared).is_err() || failed {
                return settled(source, building);
            }
        }
    }
}

/// `source`, once every batch still building has finished: a builder left running could
/// outlive the pipeline and, at exit, call into libtorch while it is torn down.
fn settled(
    source: SendSource,
    building: VecDeque<JoinHandle<anyhow::Result<PreparedBatch>>>,
) -> SendSource {
    for handle in building {
        let _ = handle.join();
    }
    source
}

/// A building thread's batch, or its panic as an error.
fn joined(handle: JoinHandle<anyhow::Result<PreparedBatch>>) -> anyhow::Result<PreparedBatch> {
    handle.join().unwrap_or_else(|panic| {
        Err(anyhow::anyhow!(
            "a batch-building thread panicked: {}",
            panic_message(&*panic)
        ))
    })
}

/// A panic's message, when it has one.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> &str {
    panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("no message")
}

fn prepare(
    source: &mut dyn SampleSource,
    builder: &ModelBatchBuilder,
    batch_size: usize,
    device: Device,
) -> anyhow::Result<PreparedBatch> {
    let samples = source.next_batch(batch_size)?;
    build(builder, samples, source.cursor(), device)
}

/// Preprocesses `samples` into a batch on the host, pinned when `device` is a GPU.
fn build(
    builder: &ModelBatchBuilder,
    samples: Vec<TrainingSample>,
    cursor: serde_json::Value,
    device: Device,
) -> anyhow::Result<PreparedBatch> {
    let mut batch = builder
        .build(&samples, Device::Cpu)
        .context("preparing a training batch")?;
    if device.is_cuda() {
        batch = batch.pinned(device);
    }
    Ok(PreparedBatch {
        batch,
        samples: samples.len(),
        cursor,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::{ImageProcessorConfig, QwenTokenizer};
    use crate::sgwam::TrainingBatch;
    use crate::sgwam::batch::{BatchBuilder, TrainingSample};
    use crate::train::generated::{GeneratedSource, GeneratedSourceConfig};

    fn source() -> GeneratedSource {
        GeneratedSource::new(GeneratedSourceConfig {
            episodes: 4,
            image_size: 32,
            seed: 9,
            horizon: 8,
            delta: 8,
            teacher_tokens: 64,
            teacher_dim: 16,
            rank: 0,
            world_size: 1,
        })
    }

    fn pipeline(source: SendSource, depth: usize) -> DataPipeline {
        let builder = BatchBuilder {
            tokenizer: QwenTokenizer::byte_level(),
            image_config: ImageProcessorConfig::default(),
            image_token_id: crate::preprocess::byte_tokenizer::IMAGE_PAD_ID,
            layout: crate::qwen3_5::layout::LayoutSpec {
                image_token_id: crate::preprocess::byte_tokenizer::IMAGE_PAD_ID,
                ..crate::qwen3_5::layout::LayoutSpec::of(&crate::qwen3_5::Qwen3_5Config::tiny())
            },
            teacher_dim: 16,
            pixel_stage: crate::preprocess::PixelStage::Host,
            pad_tokens_to_multiple: 1,
        };
        DataPipeline::new(
            source,
            ModelBatchBuilder::SgWam(builder),
            3,
            depth,
            Device::Cpu,
        )
    }

    /// What identifies a batch: its actions and its token ids.
    fn fingerprint(batch: &ModelBatch) -> (Vec<f32>, Vec<i64>) {
        let ModelBatch::SgWam(batch) = batch else {
            panic!("an SG-WAM pipeline hands out SG-WAM batches")
        };
        sgwam_fingerprint(batch)
    }

    fn sgwam_fingerprint(batch: &TrainingBatch) -> (Vec<f32>, Vec<i64>) {
        let actions = Vec::<f32>::try_from(batch.actions.flatten(0, -1)).unwrap();
        let ids = Vec::<i64>::try_from(batch.current.input_ids.flatten(0, -1)).unwrap();
        (actions, ids)
    }

    #[test]
    fn reading_ahead_hands_out_the_batches_in_order_and_resumes_after_the_last_one() {
        let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
        let mut plain = pipeline(Box::new(source()), 0);
        let mut ahead = pipeline(Box::new(source()), 2);
        let mut cursors = Vec::new();
        for _ in 0..4 {
            let (a, n) = plain.next_batch().unwrap();
            let (b, m) = ahead.next_batch().unwrap();
            assert_eq!((n, m), (3, 3));
            assert_eq!(fingerprint(&a), fingerprint(&b));
            // The cursor counts what was handed out, not what the thread read ahead.
            assert_eq!(plain.cursor(), ahead.cursor());
            cursors.push(ahead.cursor());
        }
        // Back to the cursor after batch 2: batches 3 and 4 come again, in order.
        let (third, _) = plain.next_batch().unwrap();
        ahead.restore(&cursors[1]).unwrap();
        let (again, _) = ahead.next_batch().unwrap();
        let mut reference = pipeline(Box::new(source()), 0);
        reference.restore(&cursors[1]).unwrap();
        let (expected, _) = reference.next_batch().unwrap();
        assert_eq!(fingerprint(&again), fingerprint(&expected));
        assert_ne!(fingerprint(&again), fingerprint(&third));
    }

    /// A source that fails on its second batch.
    struct FailsSecond(u32);

    impl SampleSource for FailsSecond {
        fn next_batch(&mut self, batch_size: usize) -> anyhow::Result<Vec<TrainingSample>> {
            self.0 += 1;
            anyhow::ensure!(self.0 < 2, "shard 7 is corrupt");
            Ok((0..batch_size as u64).map(|i| source().sample(i)).collect())
        }
        fn cursor(&self) -> serde_json::Value {
            serde_json::json!(self.0)
        }
        fn restore(&mut self, _: &serde_json::Value) -> anyhow::Result<()> {
            Ok(())
        }
    }

    /// Tests that start building threads, one at a time: one of them counts those threads.
    static BUILDING: std::sync::Mutex<()> = std::sync::Mutex::new(());

    /// Threads of this process named `name`.
    fn threads_named(name: &str) -> usize {
        std::fs::read_dir("/proc/self/task")
            .unwrap()
            .filter(|task| {
                let comm = task.as_ref().unwrap().path().join("comm");
                std::fs::read_to_string(comm).is_ok_and(|comm| comm.trim() == name)
            })
            .count()
    }

    /// A pipeline dropped while batches are building waits for them: none outlives it.
    #[cfg(target_os = "linux")]
    #[test]
    fn no_building_thread_outlives_the_pipeline() {
        let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
        let mut wide = pipeline(Box::new(source()), 4);
        wide.next_batch().unwrap();
        drop(wide);
        assert_eq!(threads_named("sgwam-batch"), 0);
    }

    /// Batches built side by side still come out in the order they were read.
    #[test]
    fn batches_built_at_once_come_out_in_order() {
        let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
        let mut plain = pipeline(Box::new(source()), 0);
        let mut wide = pipeline(Box::new(source()), 4);
        for _ in 0..7 {
            let (a, _) = plain.next_batch().unwrap();
            let (b, _) = wide.next_batch().unwrap();
            assert_eq!(fingerprint(&a), fingerprint(&b));
            assert_eq!(plain.cursor(), wide.cursor());
        }
    }

    #[test]
    fn a_source_error_reaches_the_training_thread_with_its_message() {
        let _one = BUILDING.lock().unwrap_or_else(|e| e.into_inner());
        let mut ahead = pipeline(Box::new(FailsSecond(0)), 2);
        assert!(ahead.next_batch().is_ok());
        let err = ahead.next_batch().unwrap_err();
        assert!(format!("{err:#}").contains("shard 7 is corrupt"), "{err:#}");
    }
}
