//! The job subcommands. Each one is a call or two and a print: a table for people, or with
//! `--json` one document of [`crate::json`].

use std::fmt::Write as _;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use sgwam_proto::v1::{
    CancelJobRequest, GetJobRequest, GetMetricsRequest, Job, JobState, ListCheckpointsRequest,
    ListJobsRequest, SubmitJobRequest, WatchJobRequest,
};

use crate::client::JobClient;
use crate::format;
use crate::job_file::read_job_file;
use crate::outcome::Outcome;
use crate::output;

/// `sgwam submit FILE`.
pub async fn submit(client: &mut JobClient, path: &Path, json: bool) -> anyhow::Result<()> {
    let spec = read_job_file(path)?;
    let response = client
        .submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .map_err(status_error)?;
    let job = response
        .into_inner()
        .job
        .context("the coordinator returned no job")?;
    if json {
        return output::json(&crate::json::job(&job));
    }
    output::text(&format!(
        "submitted job {} ({})\n",
        job.job_id,
        format::state_name(job.state)
    ))
}

/// `sgwam list`.
pub async fn list(
    client: &mut JobClient,
    states: &[String],
    limit: u32,
    json: bool,
) -> anyhow::Result<()> {
    let mut wire_states = Vec::new();
    for state in states {
        let name = format!("JOB_STATE_{}", state.to_ascii_uppercase());
        let Some(parsed) = JobState::from_str_name(&name) else {
            bail!(
                "unknown state `{state}`, expected queued, scheduled, running, succeeded, failed or cancelled"
            );
        };
        wire_states.push(parsed as i32);
    }
    let request = ListJobsRequest {
        states: wire_states,
        page_size: limit,
        page_token: String::new(),
    };
    let response = client
        .list_jobs(request)
        .await
        .map_err(status_error)?
        .into_inner();
    if json {
        return output::json(&crate::json::job_list(
            &response.jobs,
            &response.next_page_token,
        ));
    }
    let mut text = format::jobs_table(&response.jobs);
    if !response.next_page_token.is_empty() {
        text.push_str("(more jobs; raise --limit)\n");
    }
    output::text(&text)
}

/// `sgwam get ID` (also `sgwam status ID`).
pub async fn get(client: &mut JobClient, job_id: &str, json: bool) -> anyhow::Result<()> {
    let job = fetch(client, job_id).await?;
    if json {
        return output::json(&crate::json::job(&job));
    }
    output::text(&job_text(&job))
}

/// What `sgwam get` prints for people.
pub fn job_text(job: &Job) -> String {
    let spec = job.spec.clone().unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "job        {} ({})", job.job_id, spec.name);
    let _ = writeln!(out, "state      {}", format::state_name(job.state));
    if !job.failure_reason.is_empty() {
        let _ = writeln!(out, "reason     {}", job.failure_reason);
    }
    let _ = writeln!(out, "run        {}", job.run_id);
    let _ = writeln!(out, "step       {}", format::progress_text(job));
    let _ = writeln!(
        out,
        "workers    {}",
        if job.worker_ids.is_empty() {
            "-".into()
        } else {
            job.worker_ids.join(", ")
        }
    );
    if let Some(progress) = &job.progress {
        let mut names: Vec<&String> = progress.latest_metrics.keys().collect();
        names.sort();
        for name in names {
            let _ = writeln!(
                out,
                "  {name:<24} {}",
                format::number(progress.latest_metrics[name])
            );
        }
    }
    if let Some(evaluation) = &job.evaluation {
        out.push_str(&format::evaluation_text(evaluation));
    }
    out
}

/// `sgwam watch ID`: a live progress bar until the job ends, then its last line; returns the
/// job as it ended (its [`Outcome`] is the exit status).
pub async fn watch(client: &mut JobClient, job_id: &str) -> anyhow::Result<Job> {
    let request = WatchJobRequest {
        job_id: job_id.to_string(),
    };
    let mut stream = client
        .watch_job(request)
        .await
        .map_err(status_error)?
        .into_inner();
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} steps {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(250));
    let mut last: Option<Job> = None;
    while let Some(message) = stream.message().await.map_err(status_error)? {
        let Some(job) = message.job else { continue };
        let progress = job.progress.clone().unwrap_or_default();
        if progress.total_steps > 0 {
            bar.set_length(progress.total_steps);
        } else {
            bar.set_length(progress.step.max(1));
        }
        bar.set_position(progress.step);
        bar.set_prefix(format!(
            "job {} {}",
            job.job_id,
            format::state_name(job.state)
        ));
        bar.set_message(format::losses_text(&job));
        last = Some(job);
    }
    bar.finish();
    let Some(job) = last else {
        bail!("the watch ended without a job snapshot")
    };
    let outcome = Outcome::of_job(job.state).unwrap_or(Outcome::Failed);
    output::text(&ended_text(&job, outcome))?;
    Ok(job)
}

/// The line `watch` and `wait` end with: `job 7 succeeded at step 8/8`, `job 7 failed at
/// step 3/8: <reason>`.
pub fn ended_text(job: &Job, outcome: Outcome) -> String {
    let state = match outcome {
        Outcome::TimedOut => format!("is still {}", format::state_name(job.state)),
        ended => ended.name().to_string(),
    };
    let mut line = format!(
        "job {} {state} at step {}",
        job.job_id,
        format::progress_text(job)
    );
    if !job.failure_reason.is_empty() {
        line.push_str(": ");
        line.push_str(&job.failure_reason);
    }
    line.push('\n');
    line
}

/// How `sgwam wait` and `sgwam sweep wait` poll.
#[derive(Debug, Clone)]
pub struct WaitArgs {
    /// Give up (status 5) after this long; `None` waits for as long as it takes.
    pub timeout: Option<Duration>,
    /// Time between two polls.
    pub interval: Duration,
    /// Print the final state as JSON.
    pub json: bool,
}

/// How long polling rides out a coordinator that cannot be reached (a restart, a rolling
/// update) before it gives up.
const OUTAGE_LIMIT: Duration = Duration::from_secs(60);

/// Calls `fetch` every `args.interval` until `ended` gives the outcome, or `args.timeout`
/// passes (then the last answer with [`Outcome::TimedOut`]). An `Unavailable` answer is
/// retried for up to [`OUTAGE_LIMIT`]; any other error ends the wait.
pub async fn poll<T, F, Fut>(
    mut fetch: F,
    ended: impl Fn(&T) -> Option<Outcome>,
    args: &WaitArgs,
) -> anyhow::Result<(T, Outcome)>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, tonic::Status>>,
{
    let started = Instant::now();
    let mut last: Option<T> = None;
    let mut unavailable_since: Option<Instant> = None;
    loop {
        match fetch().await {
            Ok(current) => {
                unavailable_since = None;
                if let Some(outcome) = ended(&current) {
                    return Ok((current, outcome));
                }
                last = Some(current);
            }
            Err(status) if status.code() == tonic::Code::Unavailable => {
                let since = *unavailable_since.get_or_insert_with(Instant::now);
                if since.elapsed() > OUTAGE_LIMIT {
                    return Err(status_error(status).context(format!(
                        "the coordinator was unreachable for {} s",
                        OUTAGE_LIMIT.as_secs()
                    )));
                }
            }
            Err(status) => return Err(status_error(status)),
        }
        if let Some(timeout) = args.timeout
            && started.elapsed() >= timeout
        {
            let Some(last) = last else {
                bail!(
                    "the coordinator could not be reached within the timeout of {} s",
                    timeout.as_secs_f64()
                );
            };
            return Ok((last, Outcome::TimedOut));
        }
        let mut pause = args.interval;
        if let Some(timeout) = args.timeout {
            pause = pause.min(timeout.saturating_sub(started.elapsed()));
        }
        tokio::time::sleep(pause).await;
    }
}

/// `sgwam wait ID`: polls the job until it ends (or `--timeout`), prints it as it ended and
/// returns how, which is the exit status.
pub async fn wait(
    client: &mut JobClient,
    job_id: &str,
    args: &WaitArgs,
) -> anyhow::Result<Outcome> {
    let client = client.clone();
    let fetch = || {
        let mut client = client.clone();
        let request = GetJobRequest {
            job_id: job_id.to_string(),
        };
        async move {
            let job = client.get_job(request).await?.into_inner().job;
            job.ok_or_else(|| tonic::Status::internal("the coordinator returned no job"))
        }
    };
    let (job, outcome) = poll(fetch, |job: &Job| Outcome::of_job(job.state), args).await?;
    if args.json {
        output::json(&crate::json::job(&job))?;
    } else {
        output::text(&ended_text(&job, outcome))?;
    }
    Ok(outcome)
}

/// What `sgwam metrics` asks for.
#[derive(Debug, Clone)]
pub struct MetricsArgs {
    /// Job id.
    pub job_id: String,
    /// Metric names (empty: all).
    pub names: Vec<String>,
    /// Print every point as CSV instead of a summary table.
    pub csv: bool,
    /// Print the series as JSON.
    pub json: bool,
    /// Point budget per series.
    pub max_points: u32,
    /// One run only.
    pub run_id: Option<u32>,
    /// Only steps after this.
    pub since_step: Option<u64>,
}

/// `sgwam metrics ID`.
pub async fn metrics(client: &mut JobClient, args: MetricsArgs) -> anyhow::Result<()> {
    let request = GetMetricsRequest {
        job_id: args.job_id.clone(),
        names: args.names,
        run_id: args.run_id,
        since_step: args.since_step,
        until_step: None,
        max_points: args.max_points,
    };
    let series = client
        .get_metrics(request)
        .await
        .map_err(status_error)?
        .into_inner()
        .series;
    if args.json {
        output::json(&crate::json::metrics(&args.job_id, &series))
    } else if args.csv {
        output::text(&format::series_csv(&series))
    } else {
        output::text(&format::series_table(&series))
    }
}

/// `sgwam checkpoints ID`.
pub async fn checkpoints(client: &mut JobClient, job_id: &str, json: bool) -> anyhow::Result<()> {
    let request = ListCheckpointsRequest {
        job_id: job_id.to_string(),
        run_id: None,
    };
    let response = client
        .list_checkpoints(request)
        .await
        .map_err(status_error)?
        .into_inner();
    if json {
        return output::json(&crate::json::checkpoints(job_id, &response.checkpoints));
    }
    output::text(&format::checkpoints_table(&response.checkpoints))
}

/// `sgwam cancel ID`.
pub async fn cancel(
    client: &mut JobClient,
    job_id: &str,
    reason: &str,
    json: bool,
) -> anyhow::Result<()> {
    let request = CancelJobRequest {
        job_id: job_id.to_string(),
        reason: reason.to_string(),
    };
    let job = client
        .cancel_job(request)
        .await
        .map_err(status_error)?
        .into_inner()
        .job
        .context("no job returned")?;
    if json {
        return output::json(&crate::json::job(&job));
    }
    output::text(&format!(
        "job {} is {}\n",
        job.job_id,
        format::state_name(job.state)
    ))
}

/// The job `job_id` now.
pub async fn fetch(client: &mut JobClient, job_id: &str) -> anyhow::Result<Job> {
    let response = client
        .get_job(GetJobRequest {
            job_id: job_id.to_string(),
        })
        .await
        .map_err(status_error)?;
    response
        .into_inner()
        .job
        .context("the coordinator returned no job")
}

/// A status as a one-line error: the coordinator's message already names the field.
pub fn status_error(status: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{:?}: {}", status.code(), status.message())
}
