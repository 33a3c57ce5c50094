//! Sweeps end to end in one process: a coordinator on loopback, the SweepService over real
//! gRPC, and in-process workers that take the trial jobs' assignments through the control
//! plane and report the metrics a test chooses, so concurrency limits, ASHA decisions and
//! cancellation are checked exactly.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use sgwam_coordinator::CoordinatorConfig;
use sgwam_coordinator::control::{AssignmentData, Coordinator, RankState, RunReport, WorkerEvent};
use sgwam_coordinator::ids::{JobId, WorkerId};
use sgwam_coordinator::membership::Capabilities;
use sgwam_coordinator::scheduler::Device;
use sgwam_coordinator::server::{RunningCoordinator, start};
use sgwam_coordinator::store::MetricSample;
use sgwam_coordinator::sweep::SweepController;
use sgwam_proto::v1::sweep_service_client::SweepServiceClient;
use sgwam_proto::v1::*;
use tokio::sync::mpsc;
use tonic::Code;
use tonic::transport::Channel;

const WAIT: Duration = Duration::from_secs(20);

async fn start_coordinator() -> RunningCoordinator {
    let output_root = std::env::temp_dir().join(format!("sgwam-sweeps-{}", std::process::id()));
    let config = CoordinatorConfig {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: None,
        database_url: "sqlite::memory:".into(),
        heartbeat_interval_ms: 1_000,
        heartbeat_timeout_ms: 60_000,
        schedule_interval_ms: 50,
        output_root: output_root.display().to_string(),
        ..CoordinatorConfig::default()
    };
    start(&config).await.unwrap()
}

async fn sweep_client(running: &RunningCoordinator) -> SweepServiceClient<Channel> {
    SweepServiceClient::connect(format!("http://{}", running.grpc_addr))
        .await
        .unwrap()
}

fn controller(running: &RunningCoordinator) -> Arc<SweepController> {
    running
        .sweeps
        .clone()
        .expect("the SQL store has sweep tables")
}

/// A worker inside the test: registered with the control plane, its assignment stream open.
struct Worker {
    coordinator: Arc<Coordinator>,
    worker_id: WorkerId,
    events: mpsc::Receiver<WorkerEvent>,
}

impl Worker {
    async fn join(coordinator: &Arc<Coordinator>) -> Worker {
        let capabilities = Capabilities {
            device: Device::Cpu,
            device_count: 1,
            memory_bytes: 0,
            hostname: "test".into(),
        };
        let registration = coordinator.register_worker(None, capabilities).await;
        let events = coordinator
            .open_assignments(&registration.worker_id)
            .await
            .unwrap();
        Worker {
            coordinator: Arc::clone(coordinator),
            worker_id: registration.worker_id,
            events,
        }
    }

    async fn next_event(&mut self) -> WorkerEvent {
        tokio::time::timeout(WAIT, self.events.recv())
            .await
            .expect("an event in time")
            .expect("the stream is open")
    }

    async fn assignment(&mut self) -> AssignmentData {
        loop {
            match self.next_event().await {
                WorkerEvent::Assign(assignment) => return assignment,
                WorkerEvent::Stop(_) => continue, // a stop of an earlier run
            }
        }
    }

    fn report(&self, assignment: &AssignmentData) -> RunReport {
        RunReport {
            worker_id: self.worker_id.clone(),
            job_id: assignment.job_id,
            run_id: assignment.run_id,
        }
    }

    async fn state(&self, assignment: &AssignmentData, state: RankState) {
        self.coordinator
            .report_run_state(self.report(assignment), assignment.rank, state)
            .await
            .unwrap();
    }

    /// Reports `loss/total` (and `loss/act`) at one step; `true` if the run must stop.
    async fn step(&self, assignment: &AssignmentData, step: u64, loss: f64) -> bool {
        let samples = ["loss/total", "loss/act"]
            .iter()
            .map(|name| MetricSample {
                name: name.to_string(),
                step,
                value: loss,
                wall_time_ms: 0,
            })
            .collect();
        let (_, stop) = self
            .coordinator
            .report_metrics(self.report(assignment), samples)
            .await
            .unwrap();
        stop.is_some()
    }
}

fn sweep_spec(name: &str, parameters: Vec<SearchParameter>, total_steps: u64) -> SweepSpec {
    SweepSpec {
        name: name.into(),
        base: Some(JobSpec {
            name: "ignored".into(),
            world_size: Some(1),
            training: Some(TrainingConfig {
                backbone_preset: Some("tiny".into()),
                total_steps: Some(total_steps),
                warmup_steps: Some(1),
                ..Default::default()
            }),
            ..Default::default()
        }),
        method: SearchMethod::Grid as i32,
        parameters,
        ..Default::default()
    }
}

fn grid(path: &str, values: &[&str]) -> SearchParameter {
    SearchParameter {
        path: path.into(),
        values: values.iter().map(|v| v.to_string()).collect(),
        ..Default::default()
    }
}

async fn get_sweep(client: &mut SweepServiceClient<Channel>, sweep_id: &str) -> Sweep {
    client
        .get_sweep(GetSweepRequest {
            sweep_id: sweep_id.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap()
}

fn unfinished(sweep: &Sweep) -> usize {
    sweep
        .trials
        .iter()
        .filter(|t| !t.job_id.is_empty())
        .filter(|t| {
            !matches!(
                JobState::try_from(t.state),
                Ok(JobState::Succeeded | JobState::Failed | JobState::Cancelled)
            )
        })
        .count()
}

/// The trial values of the job an assignment runs, read back through the job's spec.
async fn training_of(coordinator: &Coordinator, job_id: JobId) -> TrainingConfig {
    let job = coordinator.get_job(job_id).await.unwrap();
    job.record.spec.training.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grid_sweep_runs_within_its_limit_and_completes_with_its_table() {
    let running = start_coordinator().await;
    let mut client = sweep_client(&running).await;
    let mut spec = sweep_spec(
        "grid",
        vec![
            grid("n_dynamics_tokens", &["1", "4", "8"]),
            grid("lambda_pred", &["0", "0.1"]),
        ],
        6,
    );
    spec.max_concurrent_trials = 2;
    let submitted = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap();
    assert_eq!(submitted.trials.len(), 6);
    let launched: Vec<u32> = submitted
        .trials
        .iter()
        .filter(|t| !t.job_id.is_empty())
        .map(|t| t.trial_index)
        .collect();
    assert_eq!(launched, [0, 1], "the first two trials launch at submit");
    assert!(
        submitted.trials[2..]
            .iter()
            .all(|t| t.state == JobState::Queued as i32)
    );
    assert_eq!(submitted.trials[3].values["n_dynamics_tokens"], "4");
    assert_eq!(submitted.trials[3].values["lambda_pred"], "0.1");

    let mut workers = vec![
        Worker::join(&running.coordinator).await,
        Worker::join(&running.coordinator).await,
    ];
    let mut finished: BTreeMap<JobId, Vec<f64>> = BTreeMap::new();
    let mut max_unfinished = 0;
    while finished.len() < 6 {
        for worker in &mut workers {
            let assignment = worker.assignment().await;
            let training = training_of(&running.coordinator, assignment.job_id).await;
            let tokens = f64::from(training.n_dynamics_tokens.unwrap());
            let lambda = training.lambda_pred.unwrap();
            worker.state(&assignment, RankState::Running).await;
            let mut losses = Vec::new();
            for step in 1..=6 {
                // Distinct curves per trial: more tokens and no world-model loss are worse.
                let loss = tokens / 10.0 + (0.1 - lambda) + 1.0 / step as f64;
                assert!(!worker.step(&assignment, step, loss).await);
                losses.push(loss);
            }
            let sweep = get_sweep(&mut client, &submitted.sweep_id).await;
            max_unfinished = max_unfinished.max(unfinished(&sweep));
            worker.state(&assignment, RankState::Succeeded).await;
            finished.insert(assignment.job_id, losses);
            if finished.len() == 6 {
                break;
            }
        }
    }
    assert_eq!(
        max_unfinished, 2,
        "never more than max_concurrent_trials at once"
    );
    let deadline = tokio::time::Instant::now() + WAIT;
    let sweep = loop {
        let sweep = get_sweep(&mut client, &submitted.sweep_id).await;
        if sweep.state == SweepState::Completed as i32 {
            break sweep;
        }
        assert!(tokio::time::Instant::now() < deadline, "{sweep:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(sweep.finished_unix_ms > 0);
    for trial in &sweep.trials {
        assert_eq!(trial.state, JobState::Succeeded as i32, "{trial:?}");
        let job_id = JobId::parse(&trial.job_id).unwrap();
        let losses = &finished[&job_id];
        // The table's metrics are the trial job's: best (min) and final loss.
        assert_eq!(trial.best_objective, Some(losses[5]), "{trial:?}");
        assert_eq!(trial.final_metrics["loss/total"], losses[5]);
        assert_eq!((trial.step, trial.total_steps), (6, 6));
        let training = training_of(&running.coordinator, job_id).await;
        assert_eq!(
            training.n_dynamics_tokens.unwrap().to_string(),
            trial.values["n_dynamics_tokens"]
        );
        let job = running.coordinator.get_job(job_id).await.unwrap();
        assert_eq!(job.record.spec.name, format!("grid #{}", trial.trial_index));
        assert_eq!(
            job.record.sweep_id.as_deref(),
            Some(sweep.sweep_id.as_str())
        );
    }
    let listed = client
        .list_sweeps(ListSweepsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.sweeps[0].sweep_id, sweep.sweep_id);
    assert_eq!(listed.sweeps[0].trials.len(), 6);
    assert_eq!(
        listed.sweeps[0].trials[0].best_objective, None,
        "lists skip the curves"
    );
    running.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn asha_stops_the_trials_that_fall_behind_at_a_rung() {
    let running = start_coordinator().await;
    let mut client = sweep_client(&running).await;
    let sweeps = controller(&running);
    // Trial quality is the swept value: the loss is lambda_geo + 1/step, lower is better.
    let mut spec = sweep_spec(
        "asha",
        vec![grid("lambda_geo", &["0.1", "0.4", "0.2", "0.3"])],
        40,
    );
    spec.max_concurrent_trials = 1;
    spec.early_stopping = Some(EarlyStopping {
        metric: String::new(), // the objective, loss/total, minimized
        goal: 0,
        grace_steps: 5,
        reduction_factor: 2,
    });
    let sweep_id = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap()
        .sweep_id;
    let mut worker = Worker::join(&running.coordinator).await;
    let mut stopped_at = Vec::new();
    for _ in 0..4 {
        let assignment = worker.assignment().await;
        let lambda = training_of(&running.coordinator, assignment.job_id)
            .await
            .lambda_geo
            .unwrap();
        worker.state(&assignment, RankState::Running).await;
        let mut stop = None;
        for step in 1..=40 {
            worker
                .step(&assignment, step, lambda + 1.0 / step as f64)
                .await;
            // Let the sweep judge now (its loop would within a fraction of a second).
            sweeps.run_once().await.unwrap();
            let job = running
                .coordinator
                .get_job(assignment.job_id)
                .await
                .unwrap();
            if job.record.state == sgwam_coordinator::job_state::JobState::Cancelled {
                stop = Some(step);
                break;
            }
        }
        match stop {
            Some(step) => {
                worker.state(&assignment, RankState::Cancelled).await;
                stopped_at.push((lambda, Some(step)));
            }
            None => {
                worker.state(&assignment, RankState::Succeeded).await;
                stopped_at.push((lambda, None));
            }
        }
    }
    // Rungs at 5, 10, 20, 40 and keep ceil(n/2): 0.1 runs to the end; 0.4 is second of two
    // at rung 5; 0.2 passes rung 5 (second of three) but is second of two at rung 10; 0.3 is
    // third of four at rung 5.
    assert_eq!(
        stopped_at,
        [(0.1, None), (0.4, Some(5)), (0.2, Some(10)), (0.3, Some(5))]
    );
    sweeps.run_once().await.unwrap();
    let sweep = get_sweep(&mut client, &sweep_id).await;
    assert_eq!(sweep.state, SweepState::Completed as i32);
    let flags: Vec<(bool, i32)> = sweep
        .trials
        .iter()
        .map(|t| (t.early_stopped, t.state))
        .collect();
    assert_eq!(
        flags,
        [
            (false, JobState::Succeeded as i32),
            (true, JobState::Cancelled as i32),
            (true, JobState::Cancelled as i32),
            (true, JobState::Cancelled as i32),
        ]
    );
    assert_eq!(
        sweep.trials[0].rung_values,
        [0.1 + 0.2, 0.1 + 0.1, 0.1 + 0.05, 0.1 + 0.025]
    );
    assert_eq!(sweep.trials[2].rung_values, [0.2 + 0.2, 0.2 + 0.1]);
    let reason = &sweep.trials[1].stop_reason;
    assert!(
        reason.contains("at rung 0 (step 5)") && reason.contains("ranks 2 of 2"),
        "{reason}"
    );
    let job = running
        .coordinator
        .get_job(JobId::parse(&sweep.trials[1].job_id).unwrap())
        .await
        .unwrap();
    assert_eq!(
        &job.record.failure_reason, reason,
        "the job says why it stopped"
    );
    running.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_sweep_stops_its_running_trial_and_starts_no_other() {
    let running = start_coordinator().await;
    let mut client = sweep_client(&running).await;
    let mut spec = sweep_spec(
        "cancel",
        vec![grid("n_dynamics_tokens", &["1", "2", "3"])],
        100,
    );
    spec.max_concurrent_trials = 1;
    let sweep_id = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap()
        .sweep_id;
    let mut worker = Worker::join(&running.coordinator).await;
    let assignment = worker.assignment().await;
    worker.state(&assignment, RankState::Running).await;
    worker.step(&assignment, 1, 1.0).await;
    let cancelled = client
        .cancel_sweep(CancelSweepRequest {
            sweep_id: sweep_id.clone(),
            reason: "wrong grid".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap();
    assert_eq!(cancelled.state, SweepState::Cancelled as i32);
    assert_eq!(cancelled.cancel_reason, "wrong grid");
    let states: Vec<i32> = cancelled.trials.iter().map(|t| t.state).collect();
    assert_eq!(states, [JobState::Cancelled as i32; 3]);
    assert!(cancelled.trials[1..].iter().all(|t| t.job_id.is_empty()));
    // The running trial's worker is told to stop.
    match worker.next_event().await {
        WorkerEvent::Stop(stop) => assert_eq!(stop.job_id, assignment.job_id),
        other => panic!("expected a stop, got {other:?}"),
    }
    let job = running
        .coordinator
        .get_job(assignment.job_id)
        .await
        .unwrap();
    assert_eq!(
        job.record.failure_reason,
        format!("sweep {sweep_id} cancelled: wrong grid")
    );
    // No later pass launches anything; a second cancel is a no-op.
    controller(&running).run_once().await.unwrap();
    let again = client
        .cancel_sweep(CancelSweepRequest {
            sweep_id: sweep_id.clone(),
            reason: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .sweep
        .unwrap();
    assert_eq!(again.cancel_reason, "wrong grid");
    assert!(again.trials[1..].iter().all(|t| t.job_id.is_empty()));
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_bad_sweep_is_refused_naming_every_field() {
    let running = start_coordinator().await;
    let mut client = sweep_client(&running).await;
    let mut spec = sweep_spec("bad", vec![grid("n_dynamics_tokens", &["8", "0"])], 10);
    spec.base.as_mut().unwrap().world_size = Some(0);
    let status = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status
            .message()
            .contains("spec.base.world_size: must be >= 1"),
        "{}",
        status.message()
    );
    let spec = sweep_spec(
        "bad",
        vec![grid("n_dynamics_tokens", &["8", "0", "many"])],
        10,
    );
    let status = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap_err();
    let message = status.message();
    assert!(
        message.contains(
            "trial 1 (n_dynamics_tokens=0): spec.training.n_dynamics_tokens: invalid config \
             key `model.n_dynamics_tokens`: must be in [1, 256], got 0"
        ),
        "{message}"
    );
    assert!(
        message.contains("trial 2 (n_dynamics_tokens=\"many\")"),
        "{message}"
    );
    // A trial whose resolved trainer config is invalid (a warm-up longer than the 10-step
    // run, set through an override path) refuses the sweep before any trial is submitted.
    let spec = sweep_spec(
        "long warm-up",
        vec![grid("optim.warmup_steps", &["2", "50"])],
        10,
    );
    let status = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains(
            "trial 1 (optim.warmup_steps=50): spec.overrides[\"optim.warmup_steps\"]: invalid \
             config key `optim.warmup_steps`: 50 warm-up steps must be fewer than \
             train.total_steps (10)"
        ),
        "{}",
        status.message()
    );
    assert!(
        !status.message().contains("trial 0"),
        "{}",
        status.message()
    );
    let listed = client
        .list_sweeps(ListSweepsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.sweeps.is_empty(), "{:?}", listed.sweeps);
    let empty = client
        .submit_sweep(SubmitSweepRequest { spec: None })
        .await
        .unwrap_err();
    assert_eq!(empty.message(), "spec: is required");
    let unknown = client
        .get_sweep(GetSweepRequest {
            sweep_id: "42".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);
    let malformed = client
        .get_sweep(GetSweepRequest {
            sweep_id: "x".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(malformed.message(), "sweep_id: `x` is not a sweep id");
    running.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_trial_job_submitted_before_a_restart_is_linked_not_submitted_again() {
    let running = start_coordinator().await;
    let store = running.coordinator.sweep_store().unwrap();
    let spec = sweep_spec("restart", vec![grid("n_dynamics_tokens", &["2"])], 10);
    let trials = sgwam_coordinator::sweep::validate_sweep_spec(&spec).unwrap();
    // A coordinator that stored the sweep and submitted trial 0's job, then died before it
    // linked them.
    let record = store
        .insert_sweep(sgwam_coordinator::sweep::store::NewSweep {
            spec: spec.clone(),
            submitted_ms: 1,
            trials: trials.clone(),
        })
        .await
        .unwrap();
    let orphan = sgwam_coordinator::sweep::trial_spec::trial_job_spec(
        spec.base.as_ref().unwrap(),
        "restart",
        0,
        &trials[0],
    )
    .unwrap();
    let orphan = running
        .coordinator
        .submit_sweep_trial(orphan, record.id.to_string())
        .await
        .unwrap();
    controller(&running).run_once().await.unwrap();
    let trial = &store.list_trials(record.id).await.unwrap()[0];
    assert_eq!(trial.job_id, Some(orphan.record.id));
    let (jobs, _) = running
        .coordinator
        .list_jobs(sgwam_coordinator::store::JobFilter {
            states: vec![],
            before: None,
            limit: 10,
        })
        .await
        .unwrap();
    assert_eq!(jobs.len(), 1, "no second job for the trial");
    running.shutdown().await.unwrap();
}
