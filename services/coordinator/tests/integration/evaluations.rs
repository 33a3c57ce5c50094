//! A job's evaluation over loopback, with fake workers: a bad evaluation spec is refused at
//! SubmitJob and at SubmitSweep by its field; rank 0 gets the spec in its assignment, reports
//! RUNNING then DONE and the job succeeds with the rates (and their metrics); a failed
//! evaluation fails the job with its message and is not restarted; rank 0 cannot succeed
//! without reporting the evaluation; a report that does not answer the spec is refused.

use crate::support::*;
use sgwam_coordinator::server::start;
use sgwam_proto::v1::sweep_service_client::SweepServiceClient;
use sgwam_proto::v1::*;
use tonic::Code;

fn evaluation() -> EvaluationSpec {
    EvaluationSpec {
        suites: vec!["spatial".into(), "goal".into()],
        episodes_per_task: 2,
        tasks_per_suite: Some(1),
        max_steps: Some(20),
        ..Default::default()
    }
}

fn evaluated_job(name: &str) -> JobSpec {
    JobSpec {
        evaluation: Some(evaluation()),
        ..job_spec(name, 1, Some(5))
    }
}

fn rate(successes: u32, episodes: u32) -> EvaluationRate {
    EvaluationRate {
        successes,
        episodes,
        rate: f64::from(successes) / f64::from(episodes),
        low: 0.0,
        high: 1.0,
    }
}

/// A DONE result answering [`evaluation`]: 2 episodes per suite, 4 over all.
fn done_result(step: u64, uri: &str) -> EvaluationResult {
    let suite = |name: &str, successes, episodes| SuiteEvaluation {
        suite: name.into(),
        success: Some(rate(successes, episodes)),
        grasp: Some(rate(episodes, episodes)),
    };
    EvaluationResult {
        state: EvaluationState::Done as i32,
        checkpoint_step: step,
        checkpoint_uri: uri.into(),
        suites: vec![
            suite("spatial", 1, 2),
            suite("goal", 0, 2),
            suite("all", 1, 4),
        ],
        ..Default::default()
    }
}

async fn report(
    worker: &mut FakeWorker,
    assignment: &Assignment,
    result: EvaluationResult,
) -> Result<ReportEvaluationResponse, tonic::Status> {
    let request = ReportEvaluationRequest {
        worker_id: worker.worker_id.clone(),
        job_id: assignment.job_id.clone(),
        run_id: assignment.run_id,
        result: Some(result),
    };
    worker
        .client
        .report_evaluation(request)
        .await
        .map(|response| response.into_inner())
}

fn evaluation_state(job: &Job) -> Option<EvaluationState> {
    job.evaluation
        .as_ref()
        .and_then(|e| EvaluationState::try_from(e.state).ok())
}

#[tokio::test]
async fn a_bad_evaluation_is_refused_by_its_field_at_submit_and_at_sweep_submit() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, _) = clients(&running);
    for (bad, field) in [
        (
            EvaluationSpec {
                suites: vec!["kitchen".into()],
                ..evaluation()
            },
            "spec.evaluation.suites[0]: unknown suite `kitchen`",
        ),
        (
            EvaluationSpec {
                episodes_per_task: 0,
                ..evaluation()
            },
            "spec.evaluation.episodes_per_task: must be >= 1",
        ),
        (
            EvaluationSpec {
                episodes_per_task: 1001,
                ..evaluation()
            },
            "spec.evaluation.episodes_per_task: must be <= 1000",
        ),
    ] {
        let spec = JobSpec {
            evaluation: Some(bad.clone()),
            ..job_spec("bad", 1, None)
        };
        let status = jobs
            .submit_job(SubmitJobRequest { spec: Some(spec) })
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(status.message().contains(field), "{}", status.message());

        let mut sweeps = SweepServiceClient::with_interceptor(
            channel(running.grpc_addr),
            Auth(Some(TOKEN.into())),
        );
        let sweep = SweepSpec {
            name: "bad-evaluation".into(),
            base: Some(JobSpec {
                evaluation: Some(bad),
                ..job_spec("base", 1, None)
            }),
            method: SearchMethod::Grid as i32,
            parameters: vec![SearchParameter {
                path: "n_dynamics_tokens".into(),
                values: vec!["1".into(), "4".into()],
                ..Default::default()
            }],
            ..Default::default()
        };
        let status = sweeps
            .submit_sweep(SubmitSweepRequest { spec: Some(sweep) })
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        let in_base = field.replacen("spec.", "spec.base.", 1);
        assert!(
            status.message().contains(&in_base),
            "{in_base:?} not in {}",
            status.message()
        );
    }
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn rank_0_evaluates_the_final_checkpoint_and_then_the_job_succeeds() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, Some("w-eval")).await;
    let job = submit(&mut jobs, evaluated_job("evaluated")).await;
    assert_eq!(evaluation_state(&job), Some(EvaluationState::Pending));
    let assignment = worker.start().await;
    assert_eq!(assignment.evaluation, Some(evaluation()));
    worker.report_metrics(&assignment, 1..=10).await.unwrap();
    worker.report_checkpoint(&assignment, 10).await;
    let uri = checkpoint_uri(&job.job_id, 10);

    let started = EvaluationResult {
        state: EvaluationState::Running as i32,
        checkpoint_step: 10,
        checkpoint_uri: uri.clone(),
        ..Default::default()
    };
    report(&mut worker, &assignment, started).await.unwrap();
    let evaluating = get_job(&mut jobs, &job.job_id).await;
    assert_eq!(evaluating.state, JobState::Running as i32);
    assert_eq!(
        evaluation_state(&evaluating),
        Some(EvaluationState::Running)
    );

    // A result that does not answer the spec is refused by its field.
    let mut short = done_result(10, &uri);
    short.suites[1].success = Some(rate(0, 1));
    let status = report(&mut worker, &assignment, short).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status
            .message()
            .starts_with("result.suites[1].success: has 1 episodes"),
        "{}",
        status.message()
    );

    report(&mut worker, &assignment, done_result(10, &uri))
        .await
        .unwrap();
    worker
        .report_state(
            &assignment,
            RunState::Succeeded,
            FailureKind::Unspecified,
            "",
        )
        .await
        .unwrap();
    let done = wait_for_state(&mut jobs, &job.job_id, JobState::Succeeded).await;
    let result = done.evaluation.clone().unwrap();
    assert_eq!(result.state, EvaluationState::Done as i32);
    assert_eq!((result.checkpoint_step, result.run_id), (10, 0));
    assert_eq!(result.checkpoint_uri, uri);
    assert!(result.started_unix_ms > 0 && result.finished_unix_ms >= result.started_unix_ms);
    let episodes: Vec<(String, u32, u32)> = result
        .suites
        .iter()
        .map(|s| {
            let success = s.success.as_ref().unwrap();
            (s.suite.clone(), success.successes, success.episodes)
        })
        .collect();
    assert_eq!(
        episodes,
        [
            ("spatial".into(), 1, 2),
            ("goal".into(), 0, 2),
            ("all".into(), 1, 4)
        ]
    );
    // The rates are metrics too, at the checkpoint's step.
    let metrics = &done.progress.as_ref().unwrap().latest_metrics;
    assert_eq!(metrics.get("eval/success"), Some(&0.25));
    assert_eq!(metrics.get("eval/success/spatial"), Some(&0.5));
    assert_eq!(metrics.get("eval/grasp/goal"), Some(&1.0));
    assert_eq!(
        curve(&mut jobs, &job.job_id, "eval/success", None).await,
        [(10, 0)]
    );
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_failed_evaluation_fails_the_job_with_its_message_and_is_not_restarted() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, Some("w-fail")).await;
    let job = submit(&mut jobs, evaluated_job("evaluation-fails")).await;
    let assignment = worker.start().await;
    worker.report_checkpoint(&assignment, 10).await;
    let failed = EvaluationResult {
        state: EvaluationState::Failed as i32,
        message: "loading the checkpoint: online.safetensors is truncated".into(),
        checkpoint_step: 10,
        checkpoint_uri: checkpoint_uri(&job.job_id, 10),
        ..Default::default()
    };
    report(&mut worker, &assignment, failed).await.unwrap();
    worker
        .report_state(
            &assignment,
            RunState::Failed,
            FailureKind::Evaluation,
            "evaluation of step 10: loading the checkpoint: online.safetensors is truncated",
        )
        .await
        .unwrap();
    let ended = wait_for_state(&mut jobs, &job.job_id, JobState::Failed).await;
    assert_eq!(ended.run_id, 0, "not restarted although max_restarts is 5");
    assert!(
        ended
            .failure_reason
            .contains("online.safetensors is truncated")
            && ended.failure_reason.contains("not restarted"),
        "{}",
        ended.failure_reason
    );
    let result = ended.evaluation.unwrap();
    assert_eq!(result.state, EvaluationState::Failed as i32);
    assert!(result.message.contains("truncated"), "{}", result.message);
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn rank_0_cannot_succeed_without_reporting_the_evaluation() {
    let running = start(&test_config("sqlite::memory:")).await.unwrap();
    let (mut jobs, workers) = clients(&running);
    let mut worker = FakeWorker::join(&workers, Some("w-old")).await;
    let job = submit(&mut jobs, evaluated_job("no-report")).await;
    let assignment = worker.start().await;
    worker.report_checkpoint(&assignment, 10).await;
    worker
        .report_state(
            &assignment,
            RunState::Succeeded,
            FailureKind::Unspecified,
            "",
        )
        .await
        .unwrap();
    let ended = wait_for_state(&mut jobs, &job.job_id, JobState::Failed).await;
    assert_eq!(ended.run_id, 0);
    assert!(
        ended
            .failure_reason
            .contains("finished without reporting the evaluation"),
        "{}",
        ended.failure_reason
    );
    assert_eq!(evaluation_state(&ended), Some(EvaluationState::Pending));

    // A job without an evaluation takes no evaluation report (the freed worker runs it).
    let other = submit(&mut jobs, job_spec("plain", 1, None)).await;
    let assignment = worker.start().await;
    assert_eq!(assignment.job_id, other.job_id);
    assert_eq!(assignment.evaluation, None);
    let status = report(
        &mut worker,
        &assignment,
        done_result(10, &checkpoint_uri(&other.job_id, 10)),
    )
    .await
    .unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    assert!(get_job(&mut jobs, &other.job_id).await.evaluation.is_none());
    running.shutdown().await.unwrap();
}
