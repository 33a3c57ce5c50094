//! Domain -> proto conversions (the other direction happens in the handlers, field by field,
//! so each bad field gets its own message).

use sgwam_proto::v1 as pb;

use crate::control::{AssignmentData, JobView, SeriesView, StopData};
use crate::downsample::Point;
use crate::evaluation::{EvaluationState, Rate};
use crate::job_state::JobState;
use crate::membership::StopKind;
use crate::scheduler::Device;
use crate::store::{CheckpointRow, EvaluationRow};

pub(super) fn job(view: JobView) -> pb::Job {
    let record = view.record;
    let progress = view.progress;
    pb::Job {
        job_id: record.id.to_string(),
        state: job_state(record.state) as i32,
        failure_reason: record.failure_reason,
        run_id: record.run_id,
        submitted_unix_ms: record.submitted_ms,
        scheduled_unix_ms: record.scheduled_ms,
        finished_unix_ms: record.finished_ms,
        worker_ids: record.worker_ids.into_iter().map(|id| id.0).collect(),
        progress: Some(pb::JobProgress {
            step: progress.step,
            total_steps: progress.total_steps,
            latest_metrics: progress.latest_metrics.into_iter().collect(),
            updated_unix_ms: progress.updated_ms,
        }),
        sweep_id: record.sweep_id.unwrap_or_default(),
        spec: Some(record.spec),
        evaluation: view.evaluation.map(evaluation),
    }
}

pub(super) fn evaluation(row: EvaluationRow) -> pb::EvaluationResult {
    let state = match row.state {
        EvaluationState::Pending => pb::EvaluationState::Pending,
        EvaluationState::Running => pb::EvaluationState::Running,
        EvaluationState::Done => pb::EvaluationState::Done,
        EvaluationState::Failed => pb::EvaluationState::Failed,
    };
    let rate = |rate: Rate| pb::EvaluationRate {
        successes: rate.successes,
        episodes: rate.episodes,
        rate: rate.rate,
        low: rate.low,
        high: rate.high,
    };
    pb::EvaluationResult {
        state: state as i32,
        message: row.message,
        checkpoint_step: row.checkpoint_step,
        checkpoint_uri: row.checkpoint_uri,
        run_id: row.run_id,
        suites: row
            .suites
            .into_iter()
            .map(|suite| pb::SuiteEvaluation {
                suite: suite.suite,
                success: Some(rate(suite.success)),
                grasp: Some(rate(suite.grasp)),
            })
            .collect(),
        started_unix_ms: row.started_ms,
        finished_unix_ms: row.finished_ms,
    }
}

pub(super) fn job_state(state: JobState) -> pb::JobState {
    match state {
        JobState::Queued => pb::JobState::Queued,
        JobState::Scheduled => pb::JobState::Scheduled,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

/// `None` for UNSPECIFIED and unknown numbers.
pub(super) fn job_state_from_wire(value: i32) -> Option<JobState> {
    match pb::JobState::try_from(value).ok()? {
        pb::JobState::Unspecified => None,
        pb::JobState::Queued => Some(JobState::Queued),
        pb::JobState::Scheduled => Some(JobState::Scheduled),
        pb::JobState::Running => Some(JobState::Running),
        pb::JobState::Succeeded => Some(JobState::Succeeded),
        pb::JobState::Failed => Some(JobState::Failed),
        pb::JobState::Cancelled => Some(JobState::Cancelled),
    }
}

pub(super) fn series(view: SeriesView) -> pb::MetricSeries {
    pb::MetricSeries {
        name: view.name,
        points: view.points.into_iter().map(series_point).collect(),
        points_in_range: view.points_in_range,
        downsampled: view.downsampled,
        last_step: view.last_step,
    }
}

fn series_point(point: Point) -> pb::SeriesPoint {
    pb::SeriesPoint {
        step: point.step,
        value: point.value,
        run_id: point.run_id,
        wall_time_unix_ms: point.wall_time_ms,
    }
}

pub(super) fn checkpoint(row: CheckpointRow) -> pb::CheckpointRecord {
    pb::CheckpointRecord {
        job_id: row.job_id.to_string(),
        run_id: row.run_id,
        step: row.step,
        uri: row.uri,
        metrics: row.metrics.into_iter().collect(),
        created_unix_ms: row.created_ms,
    }
}

pub(super) fn device(device: Device) -> pb::DeviceKind {
    match device {
        Device::Cpu => pb::DeviceKind::Cpu,
        Device::Cuda => pb::DeviceKind::Cuda,
    }
}

pub(super) fn assignment(data: AssignmentData) -> pb::Assignment {
    pb::Assignment {
        job_id: data.job_id.to_string(),
        run_id: data.run_id,
        rank: data.rank,
        world_size: data.world_size,
        device: device(data.device) as i32,
        config_json: data.config_json,
        dataset_url: data.dataset_url,
        teacher_cache_url: data.teacher_cache_url,
        output_url: data.output_url,
        checkpoint_every: data.checkpoint_every,
        resume_checkpoint_uri: data.resume_checkpoint_uri,
        resume_step: data.resume_step,
        job_name: data.job_name,
        evaluation: data.evaluation.map(|spec| *spec),
    }
}

pub(super) fn stop(data: StopData) -> pb::StopRun {
    let reason = match data.order.kind {
        StopKind::Cancelled => pb::StopReason::Cancelled,
        StopKind::GangFailed => pb::StopReason::GangFailed,
    };
    pb::StopRun {
        job_id: data.job_id.to_string(),
        run_id: data.run_id,
        reason: reason as i32,
        message: data.order.message,
    }
}
