//! Wall time of each phase of a training step, for the benchmark.
//!
//! CUDA kernels run asynchronously, so a phase's time is only its own when the device has
//! finished the previous phase's work before the clock starts and this phase's work before it
//! stops: [`PhaseTimer::mark`] synchronises the device at every boundary. That costs a little
//! overlap, so the benchmark reports the synchronised step time beside an unsynchronised one.
//!
//! The same boundaries also count the host syncs of each phase on a CUDA device
//! ([`PhaseTimer::counting_syncs`]): the operations that made the host wait for the GPU,
//! reported by c10's sync-debug mode. A step without them lets the host queue work ahead of
//! the GPU, and it is what a CUDA graph capture requires.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use tch::Device;

/// The phases of [`super::Trainer::train_step`], in order.
pub const PHASES: [&str; 7] = [
    "data",
    "ema_forward",
    "online_forward",
    "backward",
    "all_reduce",
    "optimizer",
    "ema_update",
];

/// Where [`PhaseTimer::counting_syncs`] puts the syncs after a step's last phase (reading
/// its metrics) and before the next begins.
pub const BETWEEN_STEPS: &str = "between_steps";

/// Accumulates phase times over steps.
#[derive(Debug)]
pub struct PhaseTimer {
    device: Device,
    started: Instant,
    totals: BTreeMap<&'static str, Duration>,
    /// Host syncs per phase, when counting them instead of timing.
    syncs: Option<BTreeMap<&'static str, i64>>,
    steps: u64,
}

impl PhaseTimer {
    pub fn new(device: Device) -> Self {
        Self {
            device,
            started: Instant::now(),
            totals: BTreeMap::new(),
            syncs: None,
            steps: 0,
        }
    }

    /// A timer that counts each phase's host syncs instead of timing it: it never
    /// synchronises itself, and its times are not a phase's own. Switches c10's sync-debug
    /// mode to warn for the calling thread until [`Self::finish_counting`].
    pub fn counting_syncs(device: Device) -> Result<Self, crate::aten_ext::AtenError> {
        crate::aten_ext::cuda_sync_debug(crate::aten_ext::SyncDebug::Warn)?;
        crate::aten_ext::cuda_syncs_take();
        Ok(Self {
            syncs: Some(BTreeMap::new()),
            ..Self::new(device)
        })
    }

    /// Mean host syncs per step of every phase (and [`BETWEEN_STEPS`]), sync-debug mode off
    /// again; None for a timing timer.
    pub fn finish_counting(&mut self) -> Option<BTreeMap<&'static str, f64>> {
        self.count(BETWEEN_STEPS);
        let syncs = self.syncs.as_ref()?;
        let _ = crate::aten_ext::cuda_sync_debug(crate::aten_ext::SyncDebug::Off);
        let steps = self.steps.max(1) as f64;
        Some(
            PHASES
                .iter()
                .chain(&[BETWEEN_STEPS])
                .map(|name| (*name, syncs.get(name).copied().unwrap_or(0) as f64 / steps))
                .collect(),
        )
    }

    fn synchronize(&self) {
        if self.syncs.is_none() {
            synchronize(self.device);
        }
    }

    /// Adds the syncs since the last boundary to `name`'s count, when counting.
    fn count(&mut self, name: &'static str) {
        if let Some(syncs) = &mut self.syncs {
            *syncs.entry(name).or_default() += crate::aten_ext::cuda_syncs_take();
        }
    }

    /// Starts a step's clock.
    pub fn begin_step(&mut self) {
        self.count(BETWEEN_STEPS);
        self.synchronize();
        self.started = Instant::now();
        self.steps += 1;
    }

    /// Ends phase `name` (one of [`PHASES`]) and starts the next.
    pub fn mark(&mut self, name: &'static str) {
        self.count(name);
        self.synchronize();
        let now = Instant::now();
        *self.totals.entry(name).or_default() += now - self.started;
        self.started = now;
    }

    /// Mean seconds per step of every phase.
    pub fn means(&self) -> BTreeMap<&'static str, f64> {
        let steps = self.steps.max(1) as f64;
        PHASES
            .iter()
            .map(|name| {
                let total = self.totals.get(name).copied().unwrap_or_default();
                (*name, total.as_secs_f64() / steps)
            })
            .collect()
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }
}

/// Waits until `device` finished its queued work (nothing to wait for on the CPU).
pub fn synchronize(device: Device) {
    if let Device::Cuda(index) = device {
        tch::Cuda::synchronize(index as i64);
    }
}
