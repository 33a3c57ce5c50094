//! The conformance suite every [`JobStore`] backend must pass.
//!
//! It lives in the library (not under `#[cfg(test)]`) so the integration tests can run it
//! against SQLite always and against Postgres when `SGWAM_TEST_POSTGRES_URL` is set. Each
//! check creates its own jobs and only asserts about them, so the suite also passes on a
//! database that already holds jobs.

use std::collections::{BTreeMap, HashMap};

use sgwam_proto::v1::{DeviceKind, EvaluationSpec, JobSpec, TrainingConfig};

use super::{
    CheckpointRow, EvaluationRow, JobFilter, JobStore, JobUpdate, MetricSample, NewJob, PointQuery,
    RunRecord,
};
use crate::evaluation::{EvaluationState, Rate, SuiteRates};
use crate::ids::{JobId, WorkerId};
use crate::job_state::JobState;

/// Runs every check; panics with a message naming the failed property.
pub async fn run_all(store: &dyn JobStore) {
    jobs_round_trip(store).await;
    compare_and_set_updates(store).await;
    listing_filters_and_pages(store).await;
    queue_order_is_priority_then_fifo(store).await;
    runs_are_idempotent(store).await;
    metrics_append_replace_and_query(store).await;
    series_summary_follows_the_latest_run(store).await;
    late_and_out_of_order_points_merge(store).await;
    checkpoints_round_trip(store).await;
    evaluation_spec_and_result_round_trip(store).await;
    counts_by_state(store).await;
    if let Some(sweeps) = store.sweep_store() {
        crate::sweep::store_conformance::run_all(store, sweeps.as_ref()).await;
    }
    run_failures_and_rejections_are_idempotent(store).await;
}

fn spec(name: &str, priority: i32) -> JobSpec {
    JobSpec {
        name: name.to_string(),
        priority,
        world_size: Some(2),
        device: DeviceKind::Cuda as i32,
        training: Some(TrainingConfig {
            n_dynamics_tokens: Some(16),
            lambda_geo: Some(0.1),
            ..Default::default()
        }),
        overrides: HashMap::from([("optim.beta2".to_string(), "0.95".to_string())]),
        ..Default::default()
    }
}

async fn insert(store: &dyn JobStore, name: &str, priority: i32) -> JobId {
    let job = NewJob {
        spec: spec(name, priority),
        submitted_ms: 1_000,
        sweep_id: None,
    };
    store.insert_job(job).await.expect("insert_job").id
}

async fn jobs_round_trip(store: &dyn JobStore) {
    let job = NewJob {
        spec: spec("round-trip", 3),
        submitted_ms: 42,
        sweep_id: Some("s-1".into()),
    };
    let inserted = store.insert_job(job.clone()).await.expect("insert_job");
    assert_eq!(inserted.spec, job.spec, "spec round-trips through insert");
    assert_eq!(inserted.state, JobState::Queued);
    assert_eq!(inserted.run_id, 0);
    assert!(inserted.worker_ids.is_empty());
    assert_eq!(inserted.sweep_id.as_deref(), Some("s-1"));
    let fetched = store
        .get_job(inserted.id)
        .await
        .expect("get_job")
        .expect("job exists");
    assert_eq!(
        fetched, inserted,
        "get_job returns what insert_job returned"
    );
    let second = insert(store, "round-trip-2", 0).await;
    assert!(second > inserted.id, "ids grow in submit order");
    assert_eq!(store.get_job(JobId(i64::MAX)).await.expect("get_job"), None);
}

async fn compare_and_set_updates(store: &dyn JobStore) {
    let job_id = insert(store, "cas", 0).await;
    let scheduled = JobUpdate {
        state: Some(JobState::Scheduled),
        worker_ids: Some(vec![WorkerId("w-a".into()), WorkerId("w-b".into())]),
        scheduled_ms: Some(5),
        ..Default::default()
    };
    let stale = store
        .update_job(job_id, JobState::Running, &scheduled)
        .await
        .expect("update");
    assert_eq!(stale, None, "a wrong expected state changes nothing");
    assert_eq!(
        store.get_job(job_id).await.unwrap().unwrap().state,
        JobState::Queued
    );

    let updated = store
        .update_job(job_id, JobState::Queued, &scheduled)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(updated.state, JobState::Scheduled);
    assert_eq!(
        updated.worker_ids,
        [WorkerId("w-a".into()), WorkerId("w-b".into())]
    );
    assert_eq!(updated.scheduled_ms, 5);

    let failed = JobUpdate {
        state: Some(JobState::Failed),
        failure_reason: Some("rank 1 failed: oom".into()),
        finished_ms: Some(9),
        ..Default::default()
    };
    let done = store
        .update_job(job_id, JobState::Scheduled, &failed)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(done.failure_reason, "rank 1 failed: oom");
    assert_eq!(
        done.worker_ids.len(),
        2,
        "fields not in the update keep their value"
    );
    assert_eq!(done.finished_ms, 9);
    let requeue = JobUpdate {
        state: Some(JobState::Queued),
        run_id: Some(3),
        ..Default::default()
    };
    assert_eq!(
        store
            .update_job(job_id, JobState::Scheduled, &requeue)
            .await
            .unwrap(),
        None
    );
}

async fn listing_filters_and_pages(store: &dyn JobStore) {
    let mut ids = Vec::new();
    for index in 0..5 {
        ids.push(insert(store, &format!("list-{index}"), 0).await);
    }
    let cancel = JobUpdate {
        state: Some(JobState::Cancelled),
        ..Default::default()
    };
    for job_id in &ids[1..3] {
        store
            .update_job(*job_id, JobState::Queued, &cancel)
            .await
            .unwrap()
            .unwrap();
    }
    // Page through everything older than the newest of ours + 1, two at a time.
    let mut seen = Vec::new();
    let mut before = Some(JobId(ids[4].0 + 1));
    loop {
        let page = store
            .list_jobs(&JobFilter {
                states: vec![],
                before,
                limit: 2,
            })
            .await
            .unwrap();
        assert!(page.len() <= 2);
        for pair in page.windows(2) {
            assert!(pair[0].id > pair[1].id, "newest first");
        }
        let Some(last) = page.last() else { break };
        before = Some(last.id);
        seen.extend(page.iter().map(|job| job.id).filter(|id| ids.contains(id)));
        if seen.len() == ids.len() {
            break;
        }
    }
    let mut expected = ids.clone();
    expected.reverse();
    assert_eq!(seen, expected, "paging visits every job once, newest first");

    let filter = JobFilter {
        states: vec![JobState::Cancelled],
        before: Some(JobId(ids[4].0 + 1)),
        limit: 100,
    };
    let cancelled: Vec<JobId> = store
        .list_jobs(&filter)
        .await
        .unwrap()
        .into_iter()
        .map(|job| job.id)
        .filter(|id| ids.contains(id))
        .collect();
    assert_eq!(cancelled, [ids[2], ids[1]], "state filter");
    let both = JobFilter {
        states: vec![JobState::Cancelled, JobState::Queued],
        before: Some(JobId(ids[4].0 + 1)),
        limit: 100,
    };
    let count = store
        .list_jobs(&both)
        .await
        .unwrap()
        .iter()
        .filter(|job| ids.contains(&job.id))
        .count();
    assert_eq!(count, 5, "several states");
}

async fn queue_order_is_priority_then_fifo(store: &dyn JobStore) {
    let low = insert(store, "queue-low", -50).await;
    let high_first = insert(store, "queue-high-1", 50).await;
    let high_second = insert(store, "queue-high-2", 50).await;
    let ours = [low, high_first, high_second];
    let order: Vec<JobId> = store
        .queued_jobs()
        .await
        .unwrap()
        .into_iter()
        .map(|job| job.id)
        .filter(|id| ours.contains(id))
        .collect();
    assert_eq!(order, [high_first, high_second, low]);
    for job_id in ours {
        let cancel = JobUpdate {
            state: Some(JobState::Cancelled),
            ..Default::default()
        };
        store
            .update_job(job_id, JobState::Queued, &cancel)
            .await
            .unwrap();
    }
}

async fn runs_are_idempotent(store: &dyn JobStore) {
    let job_id = insert(store, "runs", 0).await;
    let first = RunRecord {
        job_id,
        run_id: 0,
        resume_step: 0,
        resume_checkpoint_uri: String::new(),
        scheduled_ms: 1,
    };
    let second = RunRecord {
        run_id: 1,
        resume_step: 400,
        resume_checkpoint_uri: "file:///c/400".into(),
        ..first.clone()
    };
    store.insert_run(&first).await.unwrap();
    store.insert_run(&second).await.unwrap();
    store.insert_run(&first).await.unwrap();
    assert_eq!(store.list_runs(job_id).await.unwrap(), [first, second]);
}

fn sample(name: &str, step: u64, value: f64) -> MetricSample {
    MetricSample {
        name: name.to_string(),
        step,
        value,
        wall_time_ms: step as i64,
    }
}

async fn metrics_append_replace_and_query(store: &dyn JobStore) {
    let job_id = insert(store, "metrics", 0).await;
    let mut batch: Vec<MetricSample> = (1..=2500)
        .map(|step| sample("loss/act", step, step as f64))
        .collect();
    batch.push(sample("loss/act", 10, -1.0)); // resent within the batch: the last one wins
    batch.push(sample("loss/geo", 7, f64::NAN));
    let written = store.append_metrics(job_id, 0, &batch, 77).await.unwrap();
    assert_eq!(written, 2501, "distinct (name, step) points");
    store
        .append_metrics(job_id, 0, &[sample("loss/act", 11, -2.0)], 78)
        .await
        .unwrap();

    let query = |after_step, until_step, run_id| PointQuery {
        job_id,
        name: "loss/act".into(),
        run_id,
        after_step,
        until_step,
    };
    let all = store.metric_points(&query(None, None, None)).await.unwrap();
    assert_eq!(all.len(), 2500);
    assert!(
        all.windows(2).all(|pair| pair[0].step < pair[1].step),
        "step order"
    );
    assert_eq!(all[9].value, -1.0, "resend within a batch");
    assert_eq!(all[10].value, -2.0, "resend in a later batch");
    assert_eq!(all[0].wall_time_ms, 1);

    let window = store
        .metric_points(&query(Some(100), Some(200), None))
        .await
        .unwrap();
    assert_eq!(
        window.first().map(|p| p.step),
        Some(101),
        "since_step is exclusive"
    );
    assert_eq!(
        window.last().map(|p| p.step),
        Some(200),
        "until_step is inclusive"
    );
    assert!(
        store
            .metric_points(&query(None, None, Some(1)))
            .await
            .unwrap()
            .is_empty()
    );

    let geo = PointQuery {
        name: "loss/geo".into(),
        ..query(None, None, None)
    };
    let geo_points = store.metric_points(&geo).await.unwrap();
    assert!(
        geo_points.len() == 1 && geo_points[0].value.is_nan(),
        "NaN round-trips"
    );
    let unknown = PointQuery {
        name: "nope".into(),
        ..query(None, None, None)
    };
    assert!(store.metric_points(&unknown).await.unwrap().is_empty());

    let series = store.metric_series(job_id).await.unwrap();
    let names: Vec<&str> = series.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["loss/act", "loss/geo"]);
    assert_eq!((series[0].last_step, series[0].last_value), (2500, 2500.0));
    assert_eq!(series[0].updated_ms, 78);
}

async fn series_summary_follows_the_latest_run(store: &dyn JobStore) {
    let job_id = insert(store, "series-runs", 0).await;
    store
        .append_metrics(job_id, 0, &[sample("loss", 90, 9.0)], 1)
        .await
        .unwrap();
    // Run 1 resumed from step 50: its step 51 is newer than run 0's step 90.
    store
        .append_metrics(job_id, 1, &[sample("loss", 51, 5.1)], 2)
        .await
        .unwrap();
    // A late batch of run 0 must not win back.
    store
        .append_metrics(job_id, 0, &[sample("loss", 91, 9.1)], 3)
        .await
        .unwrap();
    let series = store.metric_series(job_id).await.unwrap();
    assert_eq!(
        (
            series[0].last_run_id,
            series[0].last_step,
            series[0].last_value
        ),
        (1, 51, 5.1)
    );
    let both_runs = PointQuery {
        job_id,
        name: "loss".into(),
        run_id: None,
        after_step: None,
        until_step: None,
    };
    let steps: Vec<(u64, u32)> = store
        .metric_points(&both_runs)
        .await
        .unwrap()
        .iter()
        .map(|p| (p.step, p.run_id))
        .collect();
    assert_eq!(
        steps,
        [(51, 1), (90, 0), (91, 0)],
        "every run's points stay stored"
    );
}

async fn late_and_out_of_order_points_merge(store: &dyn JobStore) {
    let job_id = insert(store, "late-points", 0).await;
    let steps = |from: u64, to: u64| {
        (from..=to)
            .map(|step| sample("loss", step, step as f64))
            .collect::<Vec<_>>()
    };
    // Many small batches (the usual worker pattern), then a late batch from the start, then a
    // batch that straddles existing points and new ones.
    for start in (3001..=6000).step_by(100) {
        store
            .append_metrics(job_id, 0, &steps(start, start + 99), 1)
            .await
            .unwrap();
    }
    store
        .append_metrics(job_id, 0, &steps(1, 3000), 1)
        .await
        .unwrap();
    let mut straddle = steps(5990, 6010);
    straddle.iter_mut().for_each(|s| s.value = -s.value);
    store.append_metrics(job_id, 0, &straddle, 1).await.unwrap();
    let query = PointQuery {
        job_id,
        name: "loss".into(),
        run_id: None,
        after_step: None,
        until_step: None,
    };
    let points = store.metric_points(&query).await.unwrap();
    assert_eq!(points.len(), 6010, "no point lost or duplicated");
    assert!(
        points
            .iter()
            .enumerate()
            .all(|(index, p)| p.step == index as u64 + 1),
        "every step once, in order"
    );
    assert_eq!(
        (points[5988].value, points[5989].value, points[6009].value),
        (5989.0, -5990.0, -6010.0)
    );
    let window = PointQuery {
        after_step: Some(2999),
        until_step: Some(3001),
        ..query
    };
    let steps: Vec<u64> = store
        .metric_points(&window)
        .await
        .unwrap()
        .iter()
        .map(|p| p.step)
        .collect();
    assert_eq!(steps, [3000, 3001], "a window across a chunk boundary");
}

async fn checkpoints_round_trip(store: &dyn JobStore) {
    let job_id = insert(store, "checkpoints", 0).await;
    let checkpoint = |run_id, step| CheckpointRow {
        job_id,
        run_id,
        step,
        uri: format!("file:///out/job/{run_id}/{step:010}"),
        metrics: BTreeMap::from([("loss/total".to_string(), 0.5)]),
        created_ms: 10,
    };
    store.upsert_checkpoint(&checkpoint(0, 200)).await.unwrap();
    store.upsert_checkpoint(&checkpoint(0, 100)).await.unwrap();
    store.upsert_checkpoint(&checkpoint(1, 150)).await.unwrap();
    let replaced = CheckpointRow {
        uri: "s3://b/again".into(),
        ..checkpoint(0, 100)
    };
    store.upsert_checkpoint(&replaced).await.unwrap();
    let all = store.list_checkpoints(job_id, None).await.unwrap();
    let keys: Vec<(u64, u32)> = all.iter().map(|c| (c.step, c.run_id)).collect();
    assert_eq!(keys, [(100, 0), (150, 1), (200, 0)]);
    assert_eq!(all[0], replaced, "re-reporting a step replaces the record");
    assert_eq!(
        store.list_checkpoints(job_id, Some(1)).await.unwrap(),
        [checkpoint(1, 150)]
    );
    // Retired steps are forgotten for every run of this job only; unknown steps are no error.
    let other = insert(store, "checkpoints-other", 0).await;
    store
        .upsert_checkpoint(&CheckpointRow {
            job_id: other,
            ..checkpoint(0, 100)
        })
        .await
        .unwrap();
    store
        .delete_checkpoints(job_id, &[100, 150, 999])
        .await
        .unwrap();
    let left: Vec<u64> = store
        .list_checkpoints(job_id, None)
        .await
        .unwrap()
        .iter()
        .map(|c| c.step)
        .collect();
    assert_eq!(left, [200]);
    assert_eq!(store.list_checkpoints(other, None).await.unwrap().len(), 1);
}

async fn evaluation_spec_and_result_round_trip(store: &dyn JobStore) {
    // The spec travels inside the job's spec; every optional field keeps set-versus-unset.
    let evaluation = EvaluationSpec {
        suites: vec!["spatial".into(), "long".into()],
        episodes_per_task: 2,
        tasks_per_suite: Some(2),
        seed: Some(7),
        noise_scale: Some(0.0),
        max_steps: None,
    };
    let job = NewJob {
        spec: JobSpec {
            evaluation: Some(evaluation.clone()),
            ..spec("evaluated", 0)
        },
        submitted_ms: 5,
        sweep_id: None,
    };
    let inserted = store.insert_job(job).await.expect("insert_job");
    let fetched = store
        .get_job(inserted.id)
        .await
        .unwrap()
        .expect("job exists");
    assert_eq!(
        fetched.spec.evaluation,
        Some(evaluation),
        "the evaluation spec round-trips with its job"
    );
    assert_eq!(
        store.get_evaluation(inserted.id).await.unwrap(),
        None,
        "no result before rank 0 reports"
    );

    let running = EvaluationRow {
        job_id: inserted.id,
        run_id: 1,
        state: EvaluationState::Running,
        message: String::new(),
        checkpoint_step: 1_000,
        checkpoint_uri: "file:///out/job/step-00001000".into(),
        suites: Vec::new(),
        started_ms: 100,
        finished_ms: 0,
    };
    store.upsert_evaluation(&running).await.unwrap();
    assert_eq!(
        store.get_evaluation(inserted.id).await.unwrap().as_ref(),
        Some(&running)
    );
    // Values exact in binary, so the comparison after a JSON round trip is exact too.
    let rate = |successes, episodes| Rate {
        successes,
        episodes,
        rate: f64::from(successes) / f64::from(episodes),
        low: 0.0,
        high: 0.75,
    };
    let rates = |suite: &str, successes, episodes| SuiteRates {
        suite: suite.into(),
        success: rate(successes, episodes),
        grasp: rate(episodes, episodes),
    };
    let done = EvaluationRow {
        state: EvaluationState::Done,
        suites: vec![
            rates("spatial", 1, 4),
            rates("long", 0, 4),
            rates("all", 1, 8),
        ],
        finished_ms: 200,
        ..running.clone()
    };
    store.upsert_evaluation(&done).await.unwrap();
    store.upsert_evaluation(&done).await.unwrap();
    assert_eq!(
        store.get_evaluation(inserted.id).await.unwrap().as_ref(),
        Some(&done),
        "a report replaces the stored one, per-suite rates intact and in order"
    );
    let failed = EvaluationRow {
        run_id: 2,
        state: EvaluationState::Failed,
        message: "checkpoint did not load: 'online.safetensors' is truncated".into(),
        suites: Vec::new(),
        ..done.clone()
    };
    store.upsert_evaluation(&failed).await.unwrap();
    assert_eq!(
        store.get_evaluation(inserted.id).await.unwrap().as_ref(),
        Some(&failed),
        "a later run's report wins, with its message"
    );
    let other = insert(store, "evaluated-other", 0).await;
    assert_eq!(
        store.get_evaluation(other).await.unwrap(),
        None,
        "results belong to their job only"
    );
}

async fn counts_by_state(store: &dyn JobStore) {
    let before = store.count_jobs_by_state().await.unwrap();
    insert(store, "count", 0).await;
    let after = store.count_jobs_by_state().await.unwrap();
    let queued = |counts: &[(JobState, u64)]| {
        counts
            .iter()
            .find(|(state, _)| *state == JobState::Queued)
            .map(|(_, n)| *n)
            .unwrap_or(0)
    };
    assert_eq!(queued(&after), queued(&before) + 1);
}

async fn run_failures_and_rejections_are_idempotent(store: &dyn JobStore) {
    use crate::restart::FailureKind;
    use crate::store::RunFailureRow;
    let job_id = insert(store, "faults", 0).await;
    let lost = RunFailureRow {
        job_id,
        run_id: 0,
        kind: FailureKind::WorkerLost,
        reason: "worker w-1 (rank 1) lost".into(),
        counted: false,
        ended_ms: 5,
    };
    store.record_run_failure(&lost).await.expect("record");
    let again = RunFailureRow {
        kind: FailureKind::Training,
        counted: true,
        ..lost.clone()
    };
    store
        .record_run_failure(&again)
        .await
        .expect("record again");
    let failed = RunFailureRow {
        run_id: 1,
        kind: FailureKind::CheckpointUnreadable,
        counted: true,
        ..lost.clone()
    };
    store
        .record_run_failure(&failed)
        .await
        .expect("record run 1");
    let failures = store.list_run_failures(job_id).await.expect("list");
    assert_eq!(failures, [lost, failed], "the first record of a run wins");
    store
        .reject_checkpoint(job_id, 0, 8, "sha256 mismatch")
        .await
        .expect("reject");
    store
        .reject_checkpoint(job_id, 0, 8, "again")
        .await
        .expect("reject again");
    store
        .reject_checkpoint(job_id, 1, 4, "truncated")
        .await
        .expect("reject run 1");
    assert_eq!(
        store.rejected_checkpoints(job_id).await.expect("rejected"),
        [(1, 4), (0, 8)]
    );
    let other = insert(store, "no-faults", 0).await;
    assert!(store.list_run_failures(other).await.unwrap().is_empty());
    assert!(store.rejected_checkpoints(other).await.unwrap().is_empty());
}
