//! One assigned run: rendezvous, training on a blocking thread, and the reports.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use sgwam_proto::v1::{
    Assignment, EvaluationResult, EvaluationSpec, EvaluationState, FailureKind,
    GetRendezvousRequest, MetricPoint, PublishRendezvousRequest, RunState,
};
use sgwam_trainer::checkpoint::{CheckpointRoot, open_checkpoint};
use sgwam_trainer::collective::{
    NcclCollective, NcclConfig, NcclUniqueId, TcpCollective, TcpCollectiveConfig,
};
use sgwam_trainer::train::trainer::default_source;
use sgwam_trainer::train::{
    GradientSync, MetricsSink, RunHooks, RunOutcome, SingleProcess, StepControl, StepMetrics,
    TrainConfig, Trainer,
};
use tch::Device;
use tokio::sync::mpsc;
use tracing::Instrument;

use crate::agent::{Client, WorkerConfig};
use crate::failure::{RunError, WatchedCollective, classify};
use crate::reporter::{Reporter, retryable};

/// How long one rank waits for the others to join the collective.
const COLLECTIVE_TIMEOUT: Duration = Duration::from_secs(300);
/// Metric points are sent at most this often (and at the end).
const REPORT_INTERVAL: Duration = Duration::from_millis(500);
/// Rank 0 publishes its rendezvous payload again this often until its peers joined.
const REPUBLISH_EVERY: Duration = Duration::from_secs(2);

/// What the agent, its heartbeat and the training thread share about the current run.
#[derive(Debug, Default)]
pub struct RunControl {
    pub stop: AtomicBool,
    pub step: AtomicU64,
    current: std::sync::Mutex<(String, u32)>,
}

impl RunControl {
    pub fn start(&self, job_id: &str, run_id: u32) {
        *self.current.lock().expect("not poisoned") = (job_id.to_string(), run_id);
        self.stop.store(false, Ordering::SeqCst);
        self.step.store(0, Ordering::SeqCst);
    }

    pub fn matches(&self, job_id: &str, run_id: u32) -> bool {
        let current = self.current.lock().expect("not poisoned");
        current.0 == job_id && current.1 == run_id
    }

    pub fn current(&self) -> (String, u32) {
        self.current.lock().expect("not poisoned").clone()
    }

    fn finish(&self) {
        *self.current.lock().expect("not poisoned") = (String::new(), 0);
    }
}

/// Events from the training thread to the reporter.
enum Report {
    Metrics(StepMetrics),
    Checkpoint {
        step: u64,
        url: String,
        metrics: StepMetrics,
        /// Steps retention deleted after this checkpoint was written.
        retired: Vec<u64>,
    },
}

/// Runs one assignment to its end and reports how it ended.
pub async fn run_assignment(
    client: Client,
    worker_id: String,
    assignment: Assignment,
    config: WorkerConfig,
    control: Arc<RunControl>,
) {
    let span = tracing::info_span!("run", job = %assignment.job_id, run = assignment.run_id, rank = assignment.rank);
    run_traced(client, worker_id, assignment, config, control)
        .instrument(span)
        .await
}

async fn run_traced(
    client: Client,
    worker_id: String,
    assignment: Assignment,
    config: WorkerConfig,
    control: Arc<RunControl>,
) {
    let reporter = Reporter::new(
        client.clone(),
        worker_id.clone(),
        assignment.clone(),
        control.clone(),
    );
    reporter
        .state(RunState::Running, "", FailureKind::Unspecified)
        .await;
    let outcome = train(
        client,
        &worker_id,
        &assignment,
        &config,
        control.clone(),
        &reporter,
    )
    .await;
    match outcome {
        Ok((RunOutcome::Completed, final_checkpoint)) => {
            tracing::info!("training completed");
            let evaluation = assignment
                .evaluation
                .as_ref()
                .filter(|_| assignment.rank == 0);
            let evaluated = match evaluation {
                // Told to stop (cancelled, or the gang failed) as training ended: no evaluation.
                Some(_) if control.stop.load(Ordering::SeqCst) => {
                    tracing::info!("run stopped before its evaluation");
                    reporter
                        .state(
                            RunState::Cancelled,
                            "stopped before its evaluation",
                            FailureKind::Unspecified,
                        )
                        .await;
                    control.finish();
                    return;
                }
                Some(spec) => {
                    let checkpoint = final_checkpoint.or_else(|| resumed_checkpoint(&assignment));
                    evaluate_final(&reporter, spec, checkpoint, config.device).await
                }
                None => Ok(()),
            };
            match evaluated {
                Ok(()) => {
                    tracing::info!("run succeeded");
                    reporter
                        .state(RunState::Succeeded, "", FailureKind::Unspecified)
                        .await;
                }
                Err(reason) => {
                    tracing::error!(error = %reason, "evaluation failed");
                    reporter
                        .state(RunState::Failed, &reason, FailureKind::Evaluation)
                        .await;
                }
            }
        }
        Ok((RunOutcome::Stopped { step }, _)) => {
            tracing::info!(step, "run stopped");
            reporter
                .state(
                    RunState::Cancelled,
                    &format!("stopped at step {step}"),
                    FailureKind::Unspecified,
                )
                .await;
        }
        Err(failure) => {
            let reason = format!("{:#}", failure.error);
            tracing::error!(error = %reason, kind = ?failure.kind, "run failed");
            reporter
                .state(RunState::Failed, &reason, failure.kind)
                .await;
        }
    }
    control.finish();
}

/// The checkpoint a run ends on: its step and URL.
type FinalCheckpoint = (u64, String);

/// The checkpoint the run resumed from, when it wrote none (it resumed at its last step).
fn resumed_checkpoint(assignment: &Assignment) -> Option<FinalCheckpoint> {
    if assignment.resume_checkpoint_uri.is_empty() {
        return None;
    }
    Some((
        assignment.resume_step,
        assignment.resume_checkpoint_uri.clone(),
    ))
}

/// Rank 0 after the last step: evaluates the final checkpoint as the job's spec asks and
/// reports RUNNING, then DONE with the rates (or FAILED with the reason, which is also
/// returned, so the run fails as an evaluation failure and is not restarted). Once started it
/// runs to its end even if a stop order arrives: it is bounded by its episodes.
async fn evaluate_final(
    reporter: &Reporter,
    spec: &EvaluationSpec,
    checkpoint: Option<FinalCheckpoint>,
    device: Device,
) -> Result<(), String> {
    let Some((step, uri)) = checkpoint else {
        let reason = "the run wrote no checkpoint to evaluate".to_string();
        reporter.evaluation(failed_result(0, "", &reason)).await?;
        return Err(reason);
    };
    let running = EvaluationResult {
        state: EvaluationState::Running as i32,
        checkpoint_step: step,
        checkpoint_uri: uri.clone(),
        ..Default::default()
    };
    reporter.evaluation(running).await?;
    tracing::info!(step, %uri, "evaluating the final checkpoint");
    let started = Instant::now();
    let spec_for_thread = spec.clone();
    let location = uri.clone();
    let evaluated = tokio::task::spawn_blocking(move || {
        crate::evaluation::run(&location, device, &spec_for_thread)
    })
    .await
    .map_err(|error| anyhow::anyhow!("the evaluation thread panicked: {error}"))
    .and_then(|report| report)
    .and_then(|report| crate::evaluation::done_result(&report, step, &uri));
    match evaluated {
        Ok(result) => {
            tracing::info!(
                step,
                seconds = started.elapsed().as_secs_f64(),
                "evaluation done"
            );
            reporter.evaluation(result).await
        }
        Err(error) => {
            let reason = format!("evaluation of step {step}: {error:#}");
            reporter
                .evaluation(failed_result(step, &uri, &reason))
                .await?;
            Err(reason)
        }
    }
}

fn failed_result(step: u64, uri: &str, reason: &str) -> EvaluationResult {
    EvaluationResult {
        state: EvaluationState::Failed as i32,
        message: reason.chars().take(4000).collect(),
        checkpoint_step: step,
        checkpoint_uri: uri.into(),
        ..Default::default()
    }
}

async fn train(
    mut client: Client,
    worker_id: &str,
    assignment: &Assignment,
    config: &WorkerConfig,
    control: Arc<RunControl>,
    reporter: &Reporter,
) -> Result<(RunOutcome, Option<FinalCheckpoint>), RunError> {
    // The coordinator resolved and checked the job's whole config when it was submitted.
    let train_config = TrainConfig::from_json_str(&assignment.config_json)
        .context("the assignment's trainer config")
        .map_err(RunError::training)?;
    let collective = join_collective(&mut client, worker_id, assignment, config)
        .await
        .map_err(RunError::peer_lost)?;
    let output = CheckpointRoot::open(&assignment.output_url)
        .map_err(|error| RunError::storage(error.into()))?;
    let resume = (!assignment.resume_checkpoint_uri.is_empty())
        .then(|| assignment.resume_checkpoint_uri.clone());
    let (sender, mut receiver) = mpsc::unbounded_channel();
    let rank = assignment.rank as u64;
    let world_size = assignment.world_size as u64;
    let device = config.device;
    let thread_control = control.clone();
    let (collective, collective_broken) = WatchedCollective::new(collective);
    let training = tokio::task::spawn_blocking(move || -> Result<RunOutcome, RunError> {
        let max_nonfinite = train_config.train.max_nonfinite_steps;
        let source = default_source(&train_config, rank, world_size)
            .map_err(RunError::storage_or_training)?;
        let mut trainer = Trainer::with_parts(train_config, device, source, Box::new(collective))
            .map_err(RunError::training)?;
        if rank == 0 {
            // The previous run's writer is gone: what its interrupted writes left is litter.
            match output.remove_stale() {
                Ok(removed) if !removed.is_empty() => {
                    tracing::info!(?removed, "removed interrupted checkpoint writes")
                }
                Ok(_) => {}
                Err(error) => tracing::warn!(%error, "cannot remove interrupted checkpoint writes"),
            }
        }
        if let Some(uri) = resume {
            let checkpoint = open_checkpoint(&uri)
                .map_err(|error| RunError::unreadable_checkpoint(error.into()))?;
            trainer
                .resume(&checkpoint)
                .map_err(RunError::unreadable_checkpoint)?;
            tracing::info!(step = checkpoint.step, %uri, "resumed");
        }
        let mut hooks = ChannelHooks {
            sender: sender.clone(),
            control: thread_control,
        };
        let mut sink = ChannelSink {
            sender,
            report: rank == 0,
        };
        trainer
            .run(&mut sink, Some(&output), &mut hooks)
            .map_err(|error| {
                let non_finite = trainer.state().skipped_steps > max_nonfinite;
                classify(error, non_finite, &collective_broken)
            })
    });
    // Forward reports while the thread trains; batch metric points. A report the coordinator
    // cannot take now (it restarts) stays queued and goes with the next batch.
    let mut last_sent = Instant::now();
    let mut final_checkpoint = None;
    while let Some(report) = receiver.recv().await {
        match report {
            Report::Metrics(metrics) => {
                reporter.queue_metrics(points(&metrics));
                if last_sent.elapsed() >= REPORT_INTERVAL {
                    reporter.flush_once().await;
                    last_sent = Instant::now();
                }
            }
            Report::Checkpoint {
                step,
                url,
                metrics,
                retired,
            } => {
                reporter.queue_checkpoint(step, &url, &metrics, retired);
                final_checkpoint = Some((step, url));
                reporter.flush_once().await;
                last_sent = Instant::now();
            }
        }
    }
    reporter.flush_all().await;
    let outcome = training.await.map_err(|error| {
        RunError::training(anyhow::anyhow!("the training thread panicked: {error}"))
    })??;
    Ok((outcome, final_checkpoint))
}

/// Joins the run's gradient collective: NCCL among CUDA workers, TCP among CPU workers.
/// Rank 0 publishes what the others need through the coordinator's rendezvous (the NCCL
/// unique id, or the address it listens on); every run rendezvous anew. Calls the
/// coordinator cannot answer now are retried, and rank 0 publishes again every few seconds
/// until its peers joined, so a coordinator that restarts (and forgot the payload) in the
/// middle of a rendezvous does not strand the gang.
async fn join_collective(
    client: &mut Client,
    worker_id: &str,
    assignment: &Assignment,
    config: &WorkerConfig,
) -> anyhow::Result<Box<dyn GradientSync + Send>> {
    let rank = assignment.rank as usize;
    let world_size = assignment.world_size as usize;
    if world_size <= 1 {
        return Ok(Box::new(SingleProcess));
    }
    let rendezvous = Rendezvous {
        worker_id: worker_id.into(),
        job_id: assignment.job_id.clone(),
        run_id: assignment.run_id,
    };
    if let Device::Cuda(_) = config.device {
        let nccl = NcclConfig::new(rank, world_size);
        let device = config.device;
        let (id, republish) = if rank == 0 {
            let id = NcclUniqueId::new()?;
            let republish = rendezvous.publish_until_joined(client, id.0.to_vec());
            (id, Some(republish))
        } else {
            let payload = rendezvous.wait(client).await?;
            let bytes: [u8; 128] = payload.try_into().map_err(|payload: Vec<u8>| {
                anyhow::anyhow!("rank 0's NCCL id has {} bytes, not 128", payload.len())
            })?;
            (NcclUniqueId(bytes), None)
        };
        let joined =
            tokio::task::spawn_blocking(move || NcclCollective::init(&id, &nccl, device)).await;
        if let Some(republish) = republish {
            republish.abort();
        }
        return Ok(Box::new(joined??));
    }
    let settings = TcpCollectiveConfig {
        rank,
        world_size,
        timeout: COLLECTIVE_TIMEOUT,
    };
    if rank == 0 {
        let bind: SocketAddr = format!("{}:0", config.advertise_host)
            .parse()
            .context("advertise host")?;
        let (listener, address) = TcpCollective::bind(bind)?;
        tracing::info!(%address, "rank 0 listens for its peers");
        let republish = rendezvous.publish_until_joined(client, address.to_string().into_bytes());
        let joined =
            tokio::task::spawn_blocking(move || TcpCollective::accept(listener, &settings)).await;
        republish.abort();
        return Ok(Box::new(joined??));
    }
    let payload = rendezvous.wait(client).await?;
    let address = String::from_utf8(payload).context("rank 0's address is not UTF-8")?;
    let root: SocketAddr = address
        .parse()
        .with_context(|| format!("rank 0's address `{address}`"))?;
    let collective =
        tokio::task::spawn_blocking(move || TcpCollective::connect(root, &settings)).await??;
    Ok(Box::new(collective))
}

/// One run's rendezvous through the coordinator.
struct Rendezvous {
    worker_id: String,
    job_id: String,
    run_id: u32,
}

impl Rendezvous {
    /// Rank 0: publishes its payload now and again every [`REPUBLISH_EVERY`] until the
    /// returned task is aborted (when the peers joined).
    fn publish_until_joined(
        &self,
        client: &Client,
        payload: Vec<u8>,
    ) -> tokio::task::JoinHandle<()> {
        let publish = PublishRendezvousRequest {
            worker_id: self.worker_id.clone(),
            job_id: self.job_id.clone(),
            run_id: self.run_id,
            rank: 0,
            payload,
        };
        let mut publisher = client.clone();
        tokio::spawn(async move {
            loop {
                match publisher.publish_rendezvous(publish.clone()).await {
                    Ok(_) => tracing::debug!("rank 0 published its rendezvous"),
                    Err(status) if retryable(&status) => {
                        tracing::warn!(%status, "publishing the rendezvous failed; retrying");
                    }
                    Err(status) => {
                        tracing::warn!(%status, "the coordinator refused the rendezvous");
                        return;
                    }
                }
                tokio::time::sleep(REPUBLISH_EVERY).await;
            }
        })
    }

    /// The other ranks: waits for rank 0's payload, retrying calls the coordinator cannot
    /// answer now.
    async fn wait(&self, client: &mut Client) -> anyhow::Result<Vec<u8>> {
        let deadline = Instant::now() + COLLECTIVE_TIMEOUT;
        loop {
            let request = GetRendezvousRequest {
                worker_id: self.worker_id.clone(),
                job_id: self.job_id.clone(),
                run_id: self.run_id,
                rank: 0,
                wait_ms: 5_000,
            };
            match client.get_rendezvous(request).await {
                Ok(response) => {
                    let response = response.into_inner();
                    if response.ready {
                        return Ok(response.payload);
                    }
                }
                Err(status) if retryable(&status) => {
                    tracing::warn!(%status, "waiting for rank 0's rendezvous failed; retrying");
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
                Err(status) => bail!("waiting for rank 0's rendezvous: {status}"),
            }
            if Instant::now() > deadline {
                bail!("rank 0 did not publish its rendezvous within {COLLECTIVE_TIMEOUT:?}");
            }
        }
    }
}

fn points(metrics: &StepMetrics) -> Vec<MetricPoint> {
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64);
    metrics
        .scalars()
        .into_iter()
        .map(|(name, value)| MetricPoint {
            name,
            step: metrics.step,
            value,
            wall_time_unix_ms: now,
        })
        .collect()
}

struct ChannelSink {
    sender: mpsc::UnboundedSender<Report>,
    /// Only rank 0 reports losses; the others would send the same curves again.
    report: bool,
}

impl MetricsSink for ChannelSink {
    fn record(&mut self, metrics: &StepMetrics) -> anyhow::Result<()> {
        if self.report {
            let _ = self.sender.send(Report::Metrics(metrics.clone()));
        }
        Ok(())
    }
}

struct ChannelHooks {
    sender: mpsc::UnboundedSender<Report>,
    control: Arc<RunControl>,
}

impl RunHooks for ChannelHooks {
    fn on_step(&mut self, metrics: &StepMetrics) -> StepControl {
        self.control.step.store(metrics.step, Ordering::Relaxed);
        if self.control.stop.load(Ordering::SeqCst) {
            StepControl::Stop
        } else {
            StepControl::Continue
        }
    }

    fn on_checkpoint(
        &mut self,
        step: u64,
        url: &str,
        metrics: &StepMetrics,
        retired: &[u64],
    ) -> anyhow::Result<()> {
        let _ = self.sender.send(Report::Checkpoint {
            step,
            url: url.to_string(),
            metrics: metrics.clone(),
            retired: retired.to_vec(),
        });
        Ok(())
    }
}
