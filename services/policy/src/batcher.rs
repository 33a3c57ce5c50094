//! Dynamic batching of concurrent requests: one thread owns the policy (libtorch runs one
//! forward at a time best) and answers whatever arrived together in one forward pass.
//!
//! The thread waits for a first request, then gathers more for at most `window` or until
//! `max_batch` are waiting, so a lone request pays at most `window` extra latency while a
//! burst of clients shares one pass.

use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use sgwam_trainer::serving::{PolicyInput, ServedPolicy};
use tokio::sync::oneshot;

/// How requests are grouped.
#[derive(Debug, Clone, Copy)]
pub struct BatchingConfig {
    /// Most requests in one forward pass.
    pub max_batch: usize,
    /// How long the first request of a batch waits for company.
    pub window: Duration,
}

impl Default for BatchingConfig {
    fn default() -> Self {
        Self {
            max_batch: 16,
            window: Duration::from_millis(5),
        }
    }
}

/// A request's answer: its chunk and how it was served.
#[derive(Debug, Clone)]
pub struct Answer {
    pub actions: Vec<Vec<f32>>,
    pub batch_size: usize,
    pub queue: Duration,
    pub compute: Duration,
}

struct Job {
    input: PolicyInput,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Answer, String>>,
}

/// Latency of answered requests (queue + compute), for GetPolicyInfo.
#[derive(Debug, Default, Clone)]
pub struct LatencyStats {
    pub requests: u64,
    pub batches: u64,
    /// Every request's latency in milliseconds (bounded: the oldest are dropped).
    samples_ms: Vec<f64>,
}

const KEPT_SAMPLES: usize = 100_000;

impl LatencyStats {
    fn record(&mut self, latencies_ms: impl Iterator<Item = f64>) {
        self.batches += 1;
        for ms in latencies_ms {
            self.requests += 1;
            if self.samples_ms.len() == KEPT_SAMPLES {
                self.samples_ms.remove(0);
            }
            self.samples_ms.push(ms);
        }
    }

    /// The `q`-quantile (0..=1) of the kept latencies in milliseconds, 0 before any request.
    pub fn quantile_ms(&self, q: f64) -> f64 {
        if self.samples_ms.is_empty() {
            return 0.0;
        }
        let mut sorted = self.samples_ms.clone();
        sorted.sort_by(f64::total_cmp);
        let index = ((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        sorted[index]
    }
}

/// The handle the gRPC service holds: submit a request, await its answer.
#[derive(Clone)]
pub struct BatcherHandle {
    jobs: Sender<Job>,
    pub stats: Arc<Mutex<LatencyStats>>,
}

impl BatcherHandle {
    /// Queues `input` and waits for its answer (an error message on a failed pass).
    pub async fn infer(&self, input: PolicyInput) -> Result<Answer, String> {
        let (reply, answer) = oneshot::channel();
        let job = Job {
            input,
            enqueued: Instant::now(),
            reply,
        };
        self.jobs
            .send(job)
            .map_err(|_| "the policy thread has stopped".to_string())?;
        answer
            .await
            .map_err(|_| "the policy thread dropped the request".to_string())?
    }
}

/// Starts the policy thread. It runs until every handle is dropped.
pub fn spawn(policy: ServedPolicy, config: BatchingConfig) -> (BatcherHandle, JoinHandle<()>) {
    let (jobs, queue) = channel();
    let stats = Arc::new(Mutex::new(LatencyStats::default()));
    let thread_stats = Arc::clone(&stats);
    let thread = std::thread::Builder::new()
        .name("sgwam-policy".into())
        .spawn(move || serve_batches(&policy, &queue, config, &thread_stats))
        .expect("spawning the policy thread");
    (BatcherHandle { jobs, stats }, thread)
}

fn serve_batches(
    policy: &ServedPolicy,
    queue: &Receiver<Job>,
    config: BatchingConfig,
    stats: &Mutex<LatencyStats>,
) {
    while let Ok(first) = queue.recv() {
        let jobs = gather(first, queue, config);
        let started = Instant::now();
        let inputs: Vec<PolicyInput> = jobs.iter().map(|j| j.input.clone()).collect();
        let span = tracing::info_span!("policy_batch", size = jobs.len());
        let result = span.in_scope(|| policy.predict(&inputs));
        let compute = started.elapsed();
        let batch_size = jobs.len();
        let latencies: Vec<f64> = jobs
            .iter()
            .map(|j| (j.enqueued.elapsed()).as_secs_f64() * 1e3)
            .collect();
        // Recorded before any reply: a caller that got its answer sees it counted.
        stats
            .lock()
            .expect("the stats lock is never poisoned")
            .record(latencies.into_iter());
        match result {
            Ok(chunks) => {
                for (job, actions) in jobs.into_iter().zip(chunks) {
                    let queue = started.duration_since(job.enqueued);
                    let _ = job.reply.send(Ok(Answer {
                        actions,
                        batch_size,
                        queue,
                        compute,
                    }));
                }
            }
            Err(err) => {
                tracing::warn!(error = %format!("{err:#}"), "a policy batch failed");
                for job in jobs {
                    let _ = job.reply.send(Err(format!("{err:#}")));
                }
            }
        }
    }
}

/// The first job and whatever joins it within the window, up to `max_batch`.
fn gather(first: Job, queue: &Receiver<Job>, config: BatchingConfig) -> Vec<Job> {
    let deadline = first.enqueued + config.window;
    let mut jobs = vec![first];
    while jobs.len() < config.max_batch {
        let left = deadline.saturating_duration_since(Instant::now());
        match queue.recv_timeout(left) {
            Ok(job) => jobs.push(job),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    jobs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_recorded_latencies() {
        let mut stats = LatencyStats::default();
        assert_eq!(stats.quantile_ms(0.5), 0.0);
        stats.record([4.0, 1.0, 3.0].into_iter());
        stats.record([2.0, 5.0].into_iter());
        assert_eq!((stats.requests, stats.batches), (5, 2));
        assert_eq!(stats.quantile_ms(0.5), 3.0);
        assert_eq!(stats.quantile_ms(1.0), 5.0);
        assert_eq!(stats.quantile_ms(0.0), 1.0);
    }
}
