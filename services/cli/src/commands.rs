//! The subcommands. Each one is a call or two and a print.

use std::path::Path;
use std::time::Duration;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use sgwam_proto::v1::{
    CancelJobRequest, GetJobRequest, GetMetricsRequest, Job, JobState, ListCheckpointsRequest,
    ListJobsRequest, SubmitJobRequest, WatchJobRequest,
};

use crate::client::JobClient;
use crate::format;
use crate::job_file::read_job_file;

/// `sgwam submit FILE`.
pub async fn submit(client: &mut JobClient, path: &Path) -> anyhow::Result<()> {
    let spec = read_job_file(path)?;
    let response = client
        .submit_job(SubmitJobRequest { spec: Some(spec) })
        .await
        .map_err(status_error)?;
    let job = response
        .into_inner()
        .job
        .context("the coordinator returned no job")?;
    println!(
        "submitted job {} ({})",
        job.job_id,
        format::state_name(job.state)
    );
    Ok(())
}

/// `sgwam list`.
pub async fn list(client: &mut JobClient, states: &[String], limit: u32) -> anyhow::Result<()> {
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
    print!("{}", format::jobs_table(&response.jobs));
    if !response.next_page_token.is_empty() {
        println!("(more jobs; raise --limit)");
    }
    Ok(())
}

/// `sgwam status ID`.
pub async fn status(client: &mut JobClient, job_id: &str) -> anyhow::Result<()> {
    let job = get(client, job_id).await?;
    let spec = job.spec.clone().unwrap_or_default();
    println!("job        {} ({})", job.job_id, spec.name);
    println!("state      {}", format::state_name(job.state));
    if !job.failure_reason.is_empty() {
        println!("reason     {}", job.failure_reason);
    }
    println!("run        {}", job.run_id);
    println!("step       {}", format::progress_text(&job));
    println!(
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
            println!(
                "  {name:<24} {}",
                format::number(progress.latest_metrics[name])
            );
        }
    }
    if let Some(evaluation) = &job.evaluation {
        print!("{}", format::evaluation_text(evaluation));
    }
    Ok(())
}

/// `sgwam watch ID`: a live progress bar until the job ends; fails if the job did not succeed.
pub async fn watch(client: &mut JobClient, job_id: &str) -> anyhow::Result<()> {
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
    let state = JobState::try_from(job.state).unwrap_or(JobState::Unspecified);
    match state {
        JobState::Succeeded => {
            println!(
                "job {} succeeded at step {}",
                job.job_id,
                format::progress_text(&job)
            );
            Ok(())
        }
        _ => bail!(
            "job {} ended {}: {}",
            job.job_id,
            format::state_name(job.state),
            job.failure_reason
        ),
    }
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
        job_id: args.job_id,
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
    if args.csv {
        print!("{}", format::series_csv(&series));
    } else {
        print!("{}", format::series_table(&series));
    }
    Ok(())
}

/// `sgwam checkpoints ID`.
pub async fn checkpoints(client: &mut JobClient, job_id: &str) -> anyhow::Result<()> {
    let request = ListCheckpointsRequest {
        job_id: job_id.to_string(),
        run_id: None,
    };
    let response = client
        .list_checkpoints(request)
        .await
        .map_err(status_error)?
        .into_inner();
    print!("{}", format::checkpoints_table(&response.checkpoints));
    Ok(())
}

/// `sgwam cancel ID`.
pub async fn cancel(client: &mut JobClient, job_id: &str, reason: &str) -> anyhow::Result<()> {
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
    println!("job {} is {}", job.job_id, format::state_name(job.state));
    Ok(())
}

async fn get(client: &mut JobClient, job_id: &str) -> anyhow::Result<Job> {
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
