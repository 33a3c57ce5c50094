//! Evaluation as part of a job, on a real cluster on loopback (the coordinator and worker
//! binaries): a tiny job trains two steps, its rank 0 loads the final checkpoint and runs
//! one task of every suite on the simulator, and the job succeeds with the stored result
//! holding the episodes its spec asked for, per suite and over all.

use std::time::Duration;

use sgwam_proto::v1::{
    DeviceKind, EvaluationSpec, EvaluationState, JobSpec, JobState, ListCheckpointsRequest,
    TrainingConfig,
};
use sgwam_tests::cluster::{Cluster, submit, terminal, wait_for};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_with_an_evaluation_succeeds_with_its_rates_per_suite() {
    let mut cluster = Cluster::start("evaluation", 10_000, "");
    cluster.start_worker("w-eval");
    let mut client = cluster.jobs().await;
    let spec = JobSpec {
        name: "evaluated".into(),
        device: DeviceKind::Cpu as i32,
        checkpoint_every: Some(0),
        training: Some(TrainingConfig {
            total_steps: Some(2),
            warmup_steps: Some(1),
            batch_size: Some(2),
            ..Default::default()
        }),
        // Every suite, one task each, two short episodes per task.
        evaluation: Some(EvaluationSpec {
            episodes_per_task: 2,
            tasks_per_suite: Some(1),
            max_steps: Some(10),
            noise_scale: Some(0.0),
            ..Default::default()
        }),
        ..Default::default()
    };
    let job_id = submit(&mut client, spec).await;
    let finished = wait_for(
        &mut client,
        &job_id,
        Duration::from_secs(600),
        &cluster.dir,
        terminal,
    )
    .await;
    assert_eq!(
        JobState::try_from(finished.state),
        Ok(JobState::Succeeded),
        "reason: {} (logs in {})",
        finished.failure_reason,
        cluster.dir.display()
    );

    let result = finished.evaluation.expect("an evaluation result");
    assert_eq!(result.state, EvaluationState::Done as i32, "{result:?}");
    assert_eq!(result.checkpoint_step, 2);
    let checkpoints = client
        .list_checkpoints(ListCheckpointsRequest {
            job_id: job_id.clone(),
            run_id: None,
        })
        .await
        .expect("ListCheckpoints")
        .into_inner()
        .checkpoints;
    assert_eq!(
        checkpoints.last().map(|c| c.uri.as_str()),
        Some(result.checkpoint_uri.as_str()),
        "it measured the final checkpoint"
    );
    let episodes: Vec<(&str, u32, u32)> = result
        .suites
        .iter()
        .map(|suite| {
            let success = suite.success.as_ref().expect("a success rate");
            let grasp = suite.grasp.as_ref().expect("a grasp rate");
            assert!(success.low <= success.rate && success.rate <= success.high);
            assert!(success.successes <= success.episodes);
            (suite.suite.as_str(), success.episodes, grasp.episodes)
        })
        .collect();
    assert_eq!(
        episodes,
        [
            ("spatial", 2, 2),
            ("object", 2, 2),
            ("goal", 2, 2),
            ("long", 2, 2),
            ("all", 8, 8)
        ]
    );
    let metrics = &finished.progress.expect("progress").latest_metrics;
    let all = result
        .suites
        .last()
        .and_then(|s| s.success.as_ref())
        .unwrap();
    assert_eq!(metrics.get("eval/success"), Some(&all.rate));
    let log = std::fs::read_to_string(cluster.dir.join("w-eval.err")).unwrap_or_default();
    assert!(log.contains("evaluation done"), "worker log:\n{log}");
}
