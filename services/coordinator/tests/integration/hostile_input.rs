//! Hostile input, fuzzed with proptest against an in-process coordinator on loopback:
//!
//! - every field of a JobSpec (validation alone, and through SubmitJob): never a panic; a bad
//!   spec is InvalidArgument naming its field (`spec.training.lambda_geo: ...`);
//! - every RPC of JobService and WorkerService with arbitrary messages: answered (never a
//!   panic, the server keeps serving), and InvalidArgument names a field of the request;
//! - arbitrary bytes as the body of every RPC: refused cleanly;
//! - oversized messages are refused before any handler runs; calls without the right token
//!   are Unauthenticated.
//!
//! The number of inputs is printed (`cargo nextest run --no-capture` shows it); PROPTEST_CASES
//! scales every test.

use std::collections::HashMap;
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::support::*;
use bytes::{Buf, BufMut};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config, TestRunner};
use sgwam_coordinator::server::{RunningCoordinator, start};
use sgwam_coordinator::validate::validate_job_spec;
use sgwam_proto::v1::*;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::{Code, Status};

/// JobSpec fields, as violations name them after `spec.`.
const SPEC_FIELDS: &[&str] = &[
    "name",
    "priority",
    "world_size",
    "device",
    "max_restarts",
    "checkpoint_every",
    "dataset_url",
    "teacher_cache_url",
    "output_url",
    "training.",
    "overrides",
];

/// EvaluationSpec fields, as violations name them after `spec.evaluation.`.
const EVALUATION_FIELDS: &[&str] = &[
    "suites[",
    "episodes_per_task",
    "tasks_per_suite",
    "noise_scale",
    "max_steps",
];

/// TrainingConfig fields, as violations name them after `spec.training.`.
const TRAINING_FIELDS: &[&str] = &[
    "backbone_preset",
    "backbone_path",
    "n_dynamics_tokens",
    "geometry_enabled",
    "world_model_enabled",
    "null_actions",
    "lambda_geo",
    "lambda_pred",
    "ema_momentum",
    "delta",
    "horizon",
    "latent_dim",
    "predictor_depth",
    "expert_width",
    "expert_depth",
    "lr_vlm",
    "lr_modules",
    "lr_action_expert",
    "weight_decay",
    "grad_clip_norm",
    "warmup_steps",
    "total_steps",
    "batch_size",
    "seed",
];

// ---- strategies -------------------------------------------------------------------------

/// Text as users and attackers write it: empty, ids and paths, URLs, any Unicode (control
/// characters included), and now and then something long.
fn text() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => "[a-z0-9._/:-]{0,24}",
        2 => any::<String>(),
        1 => Just(String::new()),
        1 => "(file|s3|gs|ftp|memory|http)://[a-z/]{0,12}",
        1 => "[0-9]{1,20}",
        1 => "-?[0-9]{1,3}",
        1 => prop::collection::vec(any::<char>(), 200..3000).prop_map(String::from_iter),
    ]
}

fn number() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => any::<f64>(),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(-0.0),
        2 => 0.0..2.0f64,
    ]
}

fn small_u32() -> impl Strategy<Value = u32> {
    prop_oneof![3 => 0..20u32, 1 => any::<u32>()]
}

fn small_u64() -> impl Strategy<Value = u64> {
    prop_oneof![3 => 0..100u64, 1 => any::<u64>(), 1 => Just(u64::MAX)]
}

fn training() -> impl Strategy<Value = TrainingConfig> {
    let switches = (
        prop::option::of(prop_oneof![Just("tiny".to_string()), text()]),
        prop::option::of(text()),
        prop::option::of(small_u32()),
        prop::option::of(any::<bool>()),
        prop::option::of(any::<bool>()),
        prop::option::of(any::<bool>()),
    );
    let weights = (
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(small_u32()),
        prop::option::of(small_u32()),
        prop::option::of(small_u32()),
        prop::option::of(small_u32()),
        prop::option::of(small_u32()),
        prop::option::of(small_u32()),
    );
    let optimizer = (
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(number()),
        prop::option::of(small_u64()),
        prop::option::of(small_u64()),
        prop::option::of(small_u32()),
        prop::option::of(small_u64()),
    );
    (switches, weights, optimizer).prop_map(|(s, w, o)| TrainingConfig {
        backbone_preset: s.0,
        backbone_path: s.1,
        n_dynamics_tokens: s.2,
        geometry_enabled: s.3,
        world_model_enabled: s.4,
        null_actions: s.5,
        lambda_geo: w.0,
        lambda_pred: w.1,
        ema_momentum: w.2,
        delta: w.3,
        horizon: w.4,
        latent_dim: w.5,
        predictor_depth: w.6,
        expert_width: w.7,
        expert_depth: w.8,
        lr_vlm: o.0,
        lr_modules: o.1,
        lr_action_expert: o.2,
        weight_decay: o.3,
        grad_clip_norm: o.4,
        warmup_steps: o.5,
        total_steps: o.6,
        batch_size: o.7,
        seed: o.8,
    })
}

fn override_key() -> impl Strategy<Value = String> {
    prop_oneof![
        2 => "(optim|train|model|data)\\.[a-z_]{1,12}(\\.[0-9])?",
        1 => "[a-z_.]{0,20}",
        1 => text(),
    ]
}

fn spec() -> impl Strategy<Value = JobSpec> {
    let head = (
        text(),
        any::<i32>(),
        prop::option::of(small_u32()),
        prop_oneof![0..4i32, any::<i32>()],
        prop::option::of(small_u32()),
        prop::option::of(small_u64()),
    );
    let places = (text(), text(), text());
    let rest = (
        prop::option::of(training()),
        prop::collection::hash_map(override_key(), text(), 0..6),
        prop::option::of(evaluation()),
    );
    (head, places, rest).prop_map(|(h, p, r)| JobSpec {
        name: h.0,
        priority: h.1,
        world_size: h.2,
        device: h.3,
        max_restarts: h.4,
        checkpoint_every: h.5,
        dataset_url: p.0,
        teacher_cache_url: p.1,
        output_url: p.2,
        training: r.0,
        overrides: r.1,
        evaluation: r.2,
    })
}

fn evaluation() -> impl Strategy<Value = EvaluationSpec> {
    let suite = prop_oneof![3 => "spatial|object|goal|long", 1 => text()];
    (
        prop::collection::vec(suite, 0..6),
        any::<u32>(),
        prop::option::of(any::<u32>()),
        prop::option::of(any::<u64>()),
        prop::option::of(number()),
        prop::option::of(any::<u32>()),
    )
        .prop_map(
            |(suites, episodes_per_task, tasks_per_suite, seed, noise_scale, max_steps)| {
                EvaluationSpec {
                    suites,
                    episodes_per_task,
                    tasks_per_suite,
                    seed,
                    noise_scale,
                    max_steps,
                }
            },
        )
}

fn job_id() -> impl Strategy<Value = String> {
    prop_oneof![3 => text(), 1 => "[1-3]"]
}

fn points() -> impl Strategy<Value = Vec<MetricPoint>> {
    prop::collection::vec(
        (text(), small_u64(), number(), any::<i64>()).prop_map(|(name, step, value, wall)| {
            MetricPoint {
                name,
                step,
                value,
                wall_time_unix_ms: wall,
            }
        }),
        0..20,
    )
}

/// One arbitrary request of any RPC.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // test inputs, built one at a time
enum Call {
    Submit(Option<JobSpec>),
    Get(String),
    List(Vec<i32>, u32, String),
    Cancel(String, String),
    Watch(String),
    Metrics(GetMetricsRequest),
    Checkpoints(String, Option<u32>),
    Register(String, Option<WorkerCapabilities>),
    Heartbeat(HeartbeatRequest),
    Assignments(String),
    ReportMetrics(ReportMetricsRequest),
    ReportCheckpoint(ReportCheckpointRequest),
    ReportState(ReportRunStateRequest),
    Publish(PublishRendezvousRequest),
    Rendezvous(GetRendezvousRequest),
}

fn call() -> impl Strategy<Value = Call> {
    let run = || (text(), job_id(), small_u32());
    prop_oneof![
        prop::option::of(spec()).prop_map(Call::Submit),
        job_id().prop_map(Call::Get),
        (
            prop::collection::vec(any::<i32>(), 0..4),
            any::<u32>(),
            text()
        )
            .prop_map(|(states, size, token)| Call::List(states, size, token)),
        (job_id(), text()).prop_map(|(id, reason)| Call::Cancel(id, reason)),
        job_id().prop_map(Call::Watch),
        (
            job_id(),
            prop::collection::vec(text(), 0..70),
            prop::option::of(small_u32()),
            prop::option::of(small_u64()),
            prop::option::of(small_u64()),
            any::<u32>()
        )
            .prop_map(|(job_id, names, run_id, since, until, max_points)| {
                Call::Metrics(GetMetricsRequest {
                    job_id,
                    names,
                    run_id,
                    since_step: since,
                    until_step: until,
                    max_points,
                })
            }),
        (job_id(), prop::option::of(small_u32())).prop_map(|(id, run)| Call::Checkpoints(id, run)),
        (
            text(),
            prop::option::of((any::<i32>(), any::<u32>(), any::<u64>(), text()).prop_map(
                |(kind, count, memory, hostname)| WorkerCapabilities {
                    device_kind: kind % 4,
                    device_count: count,
                    memory_bytes: memory,
                    hostname,
                }
            ))
        )
            .prop_map(|(id, capabilities)| Call::Register(id, capabilities)),
        (run(), small_u64()).prop_map(|((worker_id, job_id, run_id), step)| {
            Call::Heartbeat(HeartbeatRequest {
                worker_id,
                job_id,
                run_id,
                step,
            })
        }),
        text().prop_map(Call::Assignments),
        (run(), points()).prop_map(|((worker_id, job_id, run_id), points)| {
            Call::ReportMetrics(ReportMetricsRequest {
                worker_id,
                job_id,
                run_id,
                points,
            })
        }),
        (
            run(),
            small_u64(),
            text(),
            prop::collection::hash_map(text(), number(), 0..4),
            prop::collection::vec(small_u64(), 0..4)
        )
            .prop_map(
                |((worker_id, job_id, run_id), step, uri, metrics, retired_steps)| {
                    Call::ReportCheckpoint(ReportCheckpointRequest {
                        worker_id,
                        job_id,
                        run_id,
                        step,
                        uri,
                        metrics,
                        retired_steps,
                    })
                }
            ),
        (run(), small_u32(), any::<i32>(), text(), any::<i32>()).prop_map(
            |((worker_id, job_id, run_id), rank, state, reason, kind)| {
                Call::ReportState(ReportRunStateRequest {
                    worker_id,
                    job_id,
                    run_id,
                    rank,
                    state: state % 6,
                    reason,
                    failure_kind: kind % 7,
                })
            }
        ),
        (
            run(),
            small_u32(),
            prop::collection::vec(any::<u8>(), 0..5000)
        )
            .prop_map(|((worker_id, job_id, run_id), rank, payload)| {
                Call::Publish(PublishRendezvousRequest {
                    worker_id,
                    job_id,
                    run_id,
                    rank,
                    payload,
                })
            }),
        (run(), small_u32(), 0..50u32).prop_map(|((worker_id, job_id, run_id), rank, wait_ms)| {
            Call::Rendezvous(GetRendezvousRequest {
                worker_id,
                job_id,
                run_id,
                rank,
                wait_ms,
            })
        }),
    ]
}

// ---- checks -----------------------------------------------------------------------------

/// Whether a violation's field is a JobSpec field.
fn names_a_spec_field(field: &str) -> bool {
    let Some(rest) = field.strip_prefix("spec.") else {
        return field == "spec";
    };
    if let Some(training) = rest.strip_prefix("training.") {
        return TRAINING_FIELDS
            .iter()
            .any(|name| training.starts_with(name));
    }
    if let Some(evaluation) = rest.strip_prefix("evaluation.") {
        return EVALUATION_FIELDS
            .iter()
            .any(|name| evaluation.starts_with(name));
    }
    SPEC_FIELDS.iter().any(|name| rest.starts_with(name))
}

/// The request fields an InvalidArgument of `call` may name.
fn fields_of(call: &Call) -> &'static [&'static str] {
    match call {
        Call::Submit(_) => &["spec"],
        Call::Get(_) | Call::Watch(_) | Call::Checkpoints(..) => &["job_id"],
        Call::List(..) => &["states[", "page_token"],
        Call::Cancel(..) => &["job_id", "reason"],
        Call::Metrics(_) => &["job_id", "names", "until_step"],
        Call::Register(..) => &["worker_id", "capabilities"],
        Call::Heartbeat(_) | Call::Assignments(_) => &["worker_id", "job_id"],
        Call::ReportMetrics(_) => &["worker_id", "job_id", "points"],
        Call::ReportCheckpoint(_) => &["worker_id", "job_id", "step", "uri", "retired_steps"],
        Call::ReportState(_) => &["worker_id", "job_id", "state", "reason", "failure_kind"],
        Call::Publish(_) => &["worker_id", "job_id", "payload"],
        Call::Rendezvous(_) => &["worker_id", "job_id", "rank"],
    }
}

/// What a well-behaved server may answer to garbage.
fn acceptable(status: &Status, fields: &[&str]) -> Result<(), String> {
    match status.code() {
        Code::InvalidArgument => {
            let message = status.message();
            if fields.iter().any(|field| message.starts_with(field)) {
                Ok(())
            } else {
                Err(format!(
                    "InvalidArgument names no field of {fields:?}: {message}"
                ))
            }
        }
        Code::NotFound | Code::FailedPrecondition => Ok(()),
        code => Err(format!("unexpected {code:?}: {}", status.message())),
    }
}

struct Harness {
    runtime: tokio::runtime::Runtime,
    running: RunningCoordinator,
    jobs: Jobs,
    workers: Workers,
}

fn harness() -> Harness {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let running = runtime
        .block_on(start(&test_config("sqlite::memory:")))
        .unwrap();
    let (jobs, workers) = runtime.block_on(async { clients(&running) });
    Harness {
        runtime,
        running,
        jobs,
        workers,
    }
}

impl Harness {
    /// Sends one call; `Err` is a status the server should not have answered.
    fn send(&mut self, call: Call) -> Result<(), String> {
        let fields = fields_of(&call);
        let (jobs, workers) = (&mut self.jobs, &mut self.workers);
        let answer: Result<(), Status> = self.runtime.block_on(async {
            match call {
                Call::Submit(spec) => {
                    let answer = jobs.submit_job(SubmitJobRequest { spec }).await;
                    if let Err(status) = &answer
                        && status.code() == Code::InvalidArgument
                        && !names_a_spec_field(status.message().split(": ").next().unwrap_or(""))
                    {
                        return Err(Status::internal(format!(
                            "bad field in {}",
                            status.message()
                        )));
                    }
                    answer.map(drop)
                }
                Call::Get(job_id) => jobs.get_job(GetJobRequest { job_id }).await.map(drop),
                Call::List(states, page_size, page_token) => jobs
                    .list_jobs(ListJobsRequest {
                        states,
                        page_size,
                        page_token,
                    })
                    .await
                    .map(drop),
                Call::Cancel(job_id, reason) => jobs
                    .cancel_job(CancelJobRequest { job_id, reason })
                    .await
                    .map(drop),
                Call::Watch(job_id) => jobs.watch_job(WatchJobRequest { job_id }).await.map(drop),
                Call::Metrics(request) => jobs.get_metrics(request).await.map(drop),
                Call::Checkpoints(job_id, run_id) => jobs
                    .list_checkpoints(ListCheckpointsRequest { job_id, run_id })
                    .await
                    .map(drop),
                Call::Register(worker_id, capabilities) => workers
                    .register(RegisterRequest {
                        worker_id,
                        capabilities,
                        version: "fuzz".into(),
                    })
                    .await
                    .map(drop),
                Call::Heartbeat(request) => workers.heartbeat(request).await.map(drop),
                Call::Assignments(worker_id) => workers
                    .watch_assignments(WatchAssignmentsRequest { worker_id })
                    .await
                    .map(drop),
                Call::ReportMetrics(request) => workers.report_metrics(request).await.map(drop),
                Call::ReportCheckpoint(request) => {
                    workers.report_checkpoint(request).await.map(drop)
                }
                Call::ReportState(request) => workers.report_run_state(request).await.map(drop),
                Call::Publish(request) => workers.publish_rendezvous(request).await.map(drop),
                Call::Rendezvous(request) => workers.get_rendezvous(request).await.map(drop),
            }
        });
        match answer {
            Ok(()) => Ok(()),
            Err(status) => acceptable(&status, fields),
        }
    }

    /// The server still answers (it did not die on an input).
    fn assert_alive(&mut self) {
        let listed = self
            .runtime
            .block_on(self.jobs.list_jobs(ListJobsRequest::default()));
        assert!(
            listed.is_ok(),
            "the coordinator stopped answering: {listed:?}"
        );
    }
}

fn runner(cases: u32) -> TestRunner {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|text| text.parse().ok())
        .unwrap_or(cases);
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    })
}

// ---- tests ------------------------------------------------------------------------------

#[test]
fn every_job_spec_field_fuzzed_is_valid_or_names_its_field() {
    let inputs = AtomicU64::new(0);
    let rejected = AtomicU64::new(0);
    runner(5_000)
        .run(&prop::option::of(spec()), |spec| {
            inputs.fetch_add(1, Ordering::Relaxed);
            if let Err(violations) = validate_job_spec(spec.as_ref()) {
                rejected.fetch_add(1, Ordering::Relaxed);
                prop_assert!(!violations.is_empty());
                for violation in violations {
                    prop_assert!(
                        names_a_spec_field(&violation.field),
                        "violation names no JobSpec field: {violation}"
                    );
                    prop_assert!(!violation.message.is_empty());
                }
            }
            Ok(())
        })
        .unwrap();
    println!(
        "JobSpec validation: {} fuzzed specs, {} rejected with named fields, no panic",
        inputs.into_inner(),
        rejected.into_inner()
    );
}

#[test]
fn every_rpc_fuzzed_is_answered_without_a_panic() {
    let mut harness = harness();
    let mut counts: HashMap<&'static str, u64> = HashMap::new();
    let mut runner = runner(3_000);
    let strategy = call();
    for _ in 0..runner.config().cases {
        let call = strategy.new_tree(&mut runner).unwrap().current();
        *counts.entry(rpc_name(&call)).or_default() += 1;
        let shown: String = format!("{call:?}").chars().take(400).collect();
        if let Err(problem) = harness.send(call) {
            panic!("{problem}\nfor {shown}");
        }
    }
    harness.assert_alive();
    let total: u64 = counts.values().sum();
    let mut per_rpc: Vec<_> = counts.into_iter().collect();
    per_rpc.sort();
    println!(
        "RPC fuzzing: {total} fuzzed requests over {} RPCs, no panic: {per_rpc:?}",
        per_rpc.len()
    );
    assert_eq!(per_rpc.len(), 15, "every RPC was fuzzed");
    harness
        .runtime
        .block_on(harness.running.shutdown())
        .unwrap();
}

fn rpc_name(call: &Call) -> &'static str {
    match call {
        Call::Submit(_) => "SubmitJob",
        Call::Get(_) => "GetJob",
        Call::List(..) => "ListJobs",
        Call::Cancel(..) => "CancelJob",
        Call::Watch(_) => "WatchJob",
        Call::Metrics(_) => "GetMetrics",
        Call::Checkpoints(..) => "ListCheckpoints",
        Call::Register(..) => "Register",
        Call::Heartbeat(_) => "Heartbeat",
        Call::Assignments(_) => "WatchAssignments",
        Call::ReportMetrics(_) => "ReportMetrics",
        Call::ReportCheckpoint(_) => "ReportCheckpoint",
        Call::ReportState(_) => "ReportRunState",
        Call::Publish(_) => "PublishRendezvous",
        Call::Rendezvous(_) => "GetRendezvous",
    }
}

const PATHS: &[&str] = &[
    "/sgwam.v1.JobService/SubmitJob",
    "/sgwam.v1.JobService/GetJob",
    "/sgwam.v1.JobService/ListJobs",
    "/sgwam.v1.JobService/CancelJob",
    "/sgwam.v1.JobService/WatchJob",
    "/sgwam.v1.JobService/GetMetrics",
    "/sgwam.v1.JobService/ListCheckpoints",
    "/sgwam.v1.WorkerService/Register",
    "/sgwam.v1.WorkerService/Heartbeat",
    "/sgwam.v1.WorkerService/WatchAssignments",
    "/sgwam.v1.WorkerService/ReportMetrics",
    "/sgwam.v1.WorkerService/ReportCheckpoint",
    "/sgwam.v1.WorkerService/ReportEvaluation",
    "/sgwam.v1.WorkerService/ReportRunState",
    "/sgwam.v1.WorkerService/PublishRendezvous",
    "/sgwam.v1.WorkerService/GetRendezvous",
];

/// Sends bytes as they are and reads the answer's bytes: a client that is not protobuf.
#[derive(Debug, Clone, Default)]
struct RawCodec;

#[derive(Debug, Clone, Default)]
struct RawBytes;

impl Encoder for RawBytes {
    type Item = Vec<u8>;
    type Error = Status;

    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawBytes {
    type Item = Vec<u8>;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Status> {
        let mut out = vec![0; src.remaining()];
        src.copy_to_slice(&mut out);
        Ok(Some(out))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawBytes;
    type Decoder = RawBytes;

    fn encoder(&mut self) -> RawBytes {
        RawBytes
    }

    fn decoder(&mut self) -> RawBytes {
        RawBytes
    }
}

/// Sends `body` to `path`, with `token` when it is a valid header value (else without one);
/// the answer's status (a stream counts as answered once its headers arrive).
async fn send_raw(
    channel: tonic::transport::Channel,
    path: &str,
    body: Vec<u8>,
    token: Option<&str>,
) -> Result<(), Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|error| Status::unavailable(error.to_string()))?;
    let mut request = tonic::Request::new(body);
    if let Some(token) = token
        && let Ok(value) = format!("Bearer {token}").parse()
    {
        request.metadata_mut().insert("authorization", value);
    }
    let path = http::uri::PathAndQuery::from_str(path).expect("a valid path");
    if path.as_str().ends_with("/WatchJob") || path.as_str().ends_with("/WatchAssignments") {
        return grpc
            .server_streaming(request, path, RawCodec)
            .await
            .map(drop);
    }
    grpc.unary(request, path, RawCodec).await.map(drop)
}

/// The path and protobuf encoding of a call.
fn encoded(call: Call) -> (usize, Vec<u8>) {
    use prost::Message;
    let index = PATHS
        .iter()
        .position(|path| path.ends_with(&format!("/{}", rpc_name(&call))))
        .expect("a path per RPC");
    let bytes = match call {
        Call::Submit(spec) => SubmitJobRequest { spec }.encode_to_vec(),
        Call::Get(job_id) => GetJobRequest { job_id }.encode_to_vec(),
        Call::List(states, page_size, page_token) => ListJobsRequest {
            states,
            page_size,
            page_token,
        }
        .encode_to_vec(),
        Call::Cancel(job_id, reason) => CancelJobRequest { job_id, reason }.encode_to_vec(),
        Call::Watch(job_id) => WatchJobRequest { job_id }.encode_to_vec(),
        Call::Metrics(request) => request.encode_to_vec(),
        Call::Checkpoints(job_id, run_id) => {
            ListCheckpointsRequest { job_id, run_id }.encode_to_vec()
        }
        Call::Register(worker_id, capabilities) => RegisterRequest {
            worker_id,
            capabilities,
            version: String::new(),
        }
        .encode_to_vec(),
        Call::Heartbeat(request) => request.encode_to_vec(),
        Call::Assignments(worker_id) => WatchAssignmentsRequest { worker_id }.encode_to_vec(),
        Call::ReportMetrics(request) => request.encode_to_vec(),
        Call::ReportCheckpoint(request) => request.encode_to_vec(),
        Call::ReportState(request) => request.encode_to_vec(),
        Call::Publish(request) => request.encode_to_vec(),
        Call::Rendezvous(request) => request.encode_to_vec(),
    };
    (index, bytes)
}

/// A body for an RPC: random bytes, or a real request's encoding with bytes flipped and the
/// end cut off (which decodes far more often, so the handlers see broken-but-valid input).
fn body() -> impl Strategy<Value = (usize, Vec<u8>)> {
    let random = (0..PATHS.len(), prop::collection::vec(any::<u8>(), 0..512));
    let mutated = (
        call(),
        prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..3),
        prop::option::of(any::<prop::sample::Index>()),
    )
        .prop_map(|(call, flips, cut)| {
            let (index, mut bytes) = encoded(call);
            if !bytes.is_empty() {
                for (at, value) in flips {
                    let at = at.index(bytes.len());
                    bytes[at] ^= value;
                }
                if let Some(cut) = cut {
                    bytes.truncate(cut.index(bytes.len() + 1));
                }
            }
            (index, bytes)
        });
    prop_oneof![random, mutated]
}

#[test]
fn arbitrary_bytes_to_every_rpc_are_refused_cleanly() {
    let mut harness = harness();
    let channel = {
        let _entered = harness.runtime.enter();
        crate::support::channel(harness.running.grpc_addr)
    };
    let inputs = AtomicU64::new(0);
    let codes = std::sync::Mutex::new(std::collections::BTreeMap::<String, u64>::new());
    let strategy = body();
    let runtime = &harness.runtime;
    runner(1_500)
        .run(&strategy, |(index, body)| {
            inputs.fetch_add(1, Ordering::Relaxed);
            let answer =
                runtime.block_on(send_raw(channel.clone(), PATHS[index], body, Some(TOKEN)));
            let code = answer.as_ref().err().map_or(Code::Ok, Status::code);
            *codes
                .lock()
                .unwrap()
                .entry(format!("{code:?}"))
                .or_default() += 1;
            if let Err(status) = answer {
                // Undecodable bytes are tonic's Internal "failed to decode"; bytes that decode
                // are a request like any other.
                let decode_error =
                    status.code() == Code::Internal && status.message().contains("decode");
                prop_assert!(
                    decode_error
                        || matches!(
                            status.code(),
                            Code::InvalidArgument | Code::NotFound | Code::FailedPrecondition
                        ),
                    "{}: {status:?}",
                    PATHS[index]
                );
            }
            Ok(())
        })
        .unwrap();
    harness.assert_alive();
    let codes = codes.into_inner().unwrap();
    println!(
        "raw-bytes fuzzing: {} bodies over {} RPCs, no panic; answers {codes:?}",
        inputs.into_inner(),
        PATHS.len()
    );
    assert!(codes.len() > 2, "too few bodies decoded: {codes:?}");
    harness
        .runtime
        .block_on(harness.running.shutdown())
        .unwrap();
}

#[test]
fn oversized_messages_and_wrong_tokens_are_refused() {
    let mut harness = harness();
    let runtime = &harness.runtime;
    // Bigger than the 4 MiB limit: refused before SubmitJob's handler runs.
    let huge = JobSpec {
        name: "x".repeat(5 << 20),
        ..Default::default()
    };
    let refused = runtime
        .block_on(
            harness
                .jobs
                .submit_job(SubmitJobRequest { spec: Some(huge) }),
        )
        .unwrap_err();
    assert!(
        matches!(refused.code(), Code::OutOfRange | Code::ResourceExhausted),
        "{refused:?}"
    );
    // Under the limit but over the handler's bounds: InvalidArgument naming the field.
    let long = JobSpec {
        name: "y".repeat(1 << 20),
        ..Default::default()
    };
    let invalid = runtime
        .block_on(
            harness
                .jobs
                .submit_job(SubmitJobRequest { spec: Some(long) }),
        )
        .unwrap_err();
    assert_eq!(invalid.code(), Code::InvalidArgument);
    assert!(
        invalid.message().starts_with("spec.name: "),
        "{}",
        invalid.message()
    );
    let flood = ReportMetricsRequest {
        worker_id: "w".into(),
        job_id: "1".into(),
        run_id: 0,
        points: (0..20_000)
            .map(|step| MetricPoint {
                name: "loss".into(),
                step,
                value: 1.0,
                wall_time_unix_ms: 0,
            })
            .collect(),
    };
    let flooded = runtime
        .block_on(harness.workers.report_metrics(flood))
        .unwrap_err();
    assert_eq!(flooded.code(), Code::InvalidArgument);
    assert!(
        flooded.message().starts_with("points: at most 10000"),
        "{}",
        flooded.message()
    );

    // Wrong or missing tokens, on every RPC, with fuzzed token text.
    let channel = {
        let _entered = harness.runtime.enter();
        crate::support::channel(harness.running.grpc_addr)
    };
    let inputs = AtomicU64::new(0);
    let tokens = prop::option::of(text().prop_filter("not the token", |t| t != TOKEN));
    runner(300)
        .run(&(0..PATHS.len(), tokens), |(index, token)| {
            inputs.fetch_add(1, Ordering::Relaxed);
            let answer = runtime.block_on(send_raw(
                channel.clone(),
                PATHS[index],
                Vec::new(),
                token.as_deref(),
            ));
            let status = answer.expect_err("an unauthenticated call was served");
            prop_assert_eq!(status.code(), Code::Unauthenticated, "{}", PATHS[index]);
            Ok(())
        })
        .unwrap();
    harness.assert_alive();
    println!(
        "oversized (5 MiB) refused; {} unauthenticated calls over {} RPCs refused",
        inputs.into_inner(),
        PATHS.len()
    );
    harness
        .runtime
        .block_on(harness.running.shutdown())
        .unwrap();
}
