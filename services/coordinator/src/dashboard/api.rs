//! The dashboard's JSON API: GetMetrics, jobs and sweeps over HTTP, for the page's polling.
//!
//! Each handler parses its query (unknown or malformed parameters are 400s that name the
//! parameter), calls the same control-plane operation as the gRPC handler, and writes JSON
//! whose field names are the proto's. Metric series are columnar (`steps`, `values`,
//! `run_ids`, `wall_times_unix_ms`), which is about half the bytes of one object per point
//! and what a plotting loop wants; non-finite values are `null` (JSON has no NaN).

use std::collections::BTreeMap;

use axum::Router;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Serialize;
use serde_json::Value;

use super::DashboardState;
use crate::control::{JobView, MetricsQuery, SeriesView};
use crate::error::CoordinatorError;
use crate::ids::JobId;
use crate::job_state::JobState;
use crate::store::{JobFilter, RunRecord};
use crate::sweep::settings::settings_of;
use crate::sweep::store::SweepFilter;
use crate::sweep::{SweepError, SweepId, SweepView, TrialView};
use crate::validate::MAX_STEP;

/// Most metric names one metrics request may ask for (as GetMetrics).
const MAX_METRIC_NAMES: usize = 64;
/// Default and largest job and sweep listings.
const DEFAULT_LIST_LIMIT: u32 = 100;
const MAX_LIST_LIMIT: u32 = 500;

/// The API routes, under `/api/v1`.
pub fn routes(state: DashboardState) -> Router {
    Router::new()
        .route("/api/v1/jobs", get(list_jobs))
        .route("/api/v1/jobs/{job_id}", get(get_job))
        .route("/api/v1/jobs/{job_id}/metrics", get(get_metrics))
        .route("/api/v1/sweeps", get(list_sweeps))
        .route("/api/v1/sweeps/{sweep_id}", get(get_sweep))
        .with_state(state)
}

/// An API error: an HTTP status and a message naming what is wrong.
#[derive(Debug)]
struct ApiError {
    status: StatusCode,
    message: String,
}

impl ApiError {
    fn bad_request(message: impl Into<String>) -> ApiError {
        ApiError {
            status: StatusCode::BAD_REQUEST,
            message: message.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::json!({ "error": self.message });
        json_response(self.status, &body)
    }
}

impl From<CoordinatorError> for ApiError {
    fn from(error: CoordinatorError) -> ApiError {
        let status = match &error {
            CoordinatorError::InvalidArgument(_) => StatusCode::BAD_REQUEST,
            CoordinatorError::JobNotFound(_) => StatusCode::NOT_FOUND,
            CoordinatorError::UnknownWorker(_) | CoordinatorError::FailedPrecondition(_) => {
                StatusCode::CONFLICT
            }
            CoordinatorError::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            CoordinatorError::Store(store_error) => {
                tracing::error!(error = %store_error, "job store error");
                return ApiError {
                    status: StatusCode::SERVICE_UNAVAILABLE,
                    message: "job store unavailable, try again".into(),
                };
            }
        };
        ApiError {
            status,
            message: error.to_string(),
        }
    }
}

impl From<SweepError> for ApiError {
    fn from(error: SweepError) -> ApiError {
        match error {
            SweepError::Coordinator(error) => error.into(),
            SweepError::InvalidArgument(_) => ApiError::bad_request(error.to_string()),
            SweepError::NotFound(_) => ApiError {
                status: StatusCode::NOT_FOUND,
                message: error.to_string(),
            },
            SweepError::Store(store_error) => {
                tracing::error!(error = %store_error, "sweep store error");
                ApiError {
                    status: StatusCode::SERVICE_UNAVAILABLE,
                    message: "job store unavailable, try again".into(),
                }
            }
        }
    }
}

type ApiResult = Result<Response, ApiError>;

fn json_response<T: Serialize>(status: StatusCode, body: &T) -> Response {
    let bytes = serde_json::to_vec(body).expect("API bodies serialize");
    (
        status,
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        bytes,
    )
        .into_response()
}

fn ok<T: Serialize>(body: &T) -> ApiResult {
    Ok(json_response(StatusCode::OK, body))
}

/// Checks `Authorization: Bearer <token>` when a token is configured, in constant time.
fn authorize(state: &DashboardState, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(expected) = &state.auth_token else {
        return Ok(());
    };
    let presented = headers
        .get(header::AUTHORIZATION)
        .map(|value| value.as_bytes())
        .and_then(|value| value.strip_prefix(b"Bearer "))
        .unwrap_or(&[]);
    let matches = presented.len() == expected.len()
        && presented
            .iter()
            .zip(expected.iter())
            .fold(0u8, |diff, (a, b)| diff | (a ^ b))
            == 0;
    if matches {
        Ok(())
    } else {
        Err(ApiError {
            status: StatusCode::UNAUTHORIZED,
            message: "missing or invalid Authorization: Bearer <token>".into(),
        })
    }
}

/// The decoded query parameters, refusing names the endpoint does not take.
fn parameters(raw: Option<String>, allowed: &[&str]) -> Result<Vec<(String, String)>, ApiError> {
    let raw = raw.unwrap_or_default();
    let pairs: Vec<(String, String)> = url::form_urlencoded::parse(raw.as_bytes())
        .map(|(key, value)| (key.into_owned(), value.into_owned()))
        .collect();
    for (key, _) in &pairs {
        if !allowed.contains(&key.as_str()) {
            return Err(ApiError::bad_request(format!(
                "unknown query parameter `{key}`, expected one of {}",
                allowed.join(", ")
            )));
        }
    }
    Ok(pairs)
}

/// The last value of parameter `key` as a number, if given.
fn number<T: std::str::FromStr>(
    pairs: &[(String, String)],
    key: &str,
) -> Result<Option<T>, ApiError> {
    match pairs.iter().rev().find(|(name, _)| name == key) {
        None => Ok(None),
        Some((_, text)) => text.trim().parse().map(Some).map_err(|_| {
            ApiError::bad_request(format!("{key}: `{text}` is not a non-negative integer"))
        }),
    }
}

fn job_id_of(text: &str) -> Result<JobId, ApiError> {
    JobId::parse(text).ok_or_else(|| ApiError::bad_request(format!("`{text}` is not a job id")))
}

fn sweep_id_of(text: &str) -> Result<SweepId, ApiError> {
    SweepId::parse(text).ok_or_else(|| ApiError::bad_request(format!("`{text}` is not a sweep id")))
}

/// A job as the page shows it.
#[derive(Debug, Serialize)]
struct JobJson {
    job_id: String,
    name: String,
    state: String,
    failure_reason: String,
    run_id: u32,
    sweep_id: Option<String>,
    world_size: u32,
    submitted_unix_ms: i64,
    finished_unix_ms: i64,
    progress: ProgressJson,
    /// Only for one job: where each run started, for the restart markers.
    #[serde(skip_serializing_if = "Option::is_none")]
    runs: Option<Vec<RunJson>>,
    /// The evaluation its spec asks for (absent when none).
    #[serde(skip_serializing_if = "Option::is_none")]
    evaluation: Option<EvaluationJson>,
}

/// A job's evaluation: its state and, when done, the per-suite rates with intervals.
#[derive(Debug, Serialize)]
struct EvaluationJson {
    state: String,
    message: String,
    checkpoint_step: u64,
    suites: Vec<crate::evaluation::SuiteRates>,
}

fn evaluation_json(row: crate::store::EvaluationRow) -> EvaluationJson {
    EvaluationJson {
        state: row.state.as_str().to_ascii_lowercase(),
        message: row.message,
        checkpoint_step: row.checkpoint_step,
        suites: row.suites,
    }
}

#[derive(Debug, Serialize)]
struct ProgressJson {
    step: u64,
    total_steps: u64,
    latest_metrics: BTreeMap<String, f64>,
    updated_unix_ms: i64,
}

#[derive(Debug, Serialize)]
struct RunJson {
    run_id: u32,
    resume_step: u64,
    scheduled_unix_ms: i64,
}

fn state_name(state: JobState) -> String {
    state.as_str().to_ascii_lowercase()
}

fn job_json(view: JobView, runs: Option<Vec<RunRecord>>) -> JobJson {
    let record = view.record;
    JobJson {
        evaluation: view.evaluation.map(evaluation_json),
        job_id: record.id.to_string(),
        world_size: record.world_size(),
        name: record.spec.name,
        state: state_name(record.state),
        failure_reason: record.failure_reason,
        run_id: record.run_id,
        sweep_id: record.sweep_id,
        submitted_unix_ms: record.submitted_ms,
        finished_unix_ms: record.finished_ms,
        progress: ProgressJson {
            step: view.progress.step,
            total_steps: view.progress.total_steps,
            latest_metrics: view.progress.latest_metrics,
            updated_unix_ms: view.progress.updated_ms,
        },
        runs: runs.map(|runs| {
            runs.into_iter()
                .map(|run| RunJson {
                    run_id: run.run_id,
                    resume_step: run.resume_step,
                    scheduled_unix_ms: run.scheduled_ms,
                })
                .collect()
        }),
    }
}

/// `GET /api/v1/jobs?limit=N`: the newest jobs.
async fn list_jobs(
    State(state): State<DashboardState>,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
) -> ApiResult {
    authorize(&state, &headers)?;
    let pairs = parameters(query, &["limit"])?;
    let limit = number::<u32>(&pairs, "limit")?
        .unwrap_or(DEFAULT_LIST_LIMIT)
        .clamp(1, MAX_LIST_LIMIT);
    let filter = JobFilter {
        states: Vec::new(),
        before: None,
        limit,
    };
    let (views, _) = state.coordinator.list_jobs(filter).await?;
    let jobs: Vec<JobJson> = views.into_iter().map(|view| job_json(view, None)).collect();
    ok(&serde_json::json!({ "jobs": jobs }))
}

/// `GET /api/v1/jobs/{id}`: one job with its runs.
async fn get_job(
    State(state): State<DashboardState>,
    headers: HeaderMap,
    Path(job_id): Path<String>,
    RawQuery(query): RawQuery,
) -> ApiResult {
    authorize(&state, &headers)?;
    parameters(query, &[])?;
    let job_id = job_id_of(&job_id)?;
    let view = state.coordinator.get_job(job_id).await?;
    let runs = state.coordinator.list_runs(job_id).await?;
    ok(&job_json(view, Some(runs)))
}

/// One series of a metrics answer, columnar.
#[derive(Debug, Serialize)]
struct SeriesJson {
    name: String,
    steps: Vec<u64>,
    values: Vec<f64>,
    run_ids: Vec<u32>,
    wall_times_unix_ms: Vec<i64>,
    points_in_range: u64,
    downsampled: bool,
    last_step: u64,
}

fn series_json(view: SeriesView) -> SeriesJson {
    let count = view.points.len();
    let mut series = SeriesJson {
        name: view.name,
        steps: Vec::with_capacity(count),
        values: Vec::with_capacity(count),
        run_ids: Vec::with_capacity(count),
        wall_times_unix_ms: Vec::with_capacity(count),
        points_in_range: view.points_in_range,
        downsampled: view.downsampled,
        last_step: view.last_step,
    };
    for point in view.points {
        series.steps.push(point.step);
        series.values.push(point.value);
        series.run_ids.push(point.run_id);
        series.wall_times_unix_ms.push(point.wall_time_ms);
    }
    series
}

/// `GET /api/v1/jobs/{id}/metrics?name=..&name=..&since_step=&until_step=&max_points=&run_id=`:
/// GetMetrics over HTTP, with its semantics (see `GetMetricsRequest`).
async fn get_metrics(
    State(state): State<DashboardState>,
    headers: HeaderMap,
    Path(job_id): Path<String>,
    RawQuery(query): RawQuery,
) -> ApiResult {
    authorize(&state, &headers)?;
    let pairs = parameters(
        query,
        &["name", "since_step", "until_step", "max_points", "run_id"],
    )?;
    let job_id = job_id_of(&job_id)?;
    let names: Vec<String> = pairs
        .iter()
        .filter(|(key, _)| key == "name")
        .map(|(_, value)| value.clone())
        .collect();
    if names.len() > MAX_METRIC_NAMES {
        return Err(ApiError::bad_request(format!(
            "name: at most {MAX_METRIC_NAMES} names"
        )));
    }
    if let Some(bad) = names
        .iter()
        .find(|name| name.is_empty() || name.len() > 128)
    {
        return Err(ApiError::bad_request(format!(
            "name: `{bad}` must be 1 to 128 bytes"
        )));
    }
    let step = |key: &str| -> Result<Option<u64>, ApiError> {
        let value = number::<u64>(&pairs, key)?;
        if value.is_some_and(|step| step > MAX_STEP) {
            return Err(ApiError::bad_request(format!(
                "{key}: must be <= {MAX_STEP}"
            )));
        }
        Ok(value)
    };
    let query = MetricsQuery {
        job_id,
        names,
        run_id: number::<u32>(&pairs, "run_id")?,
        since_step: step("since_step")?,
        until_step: step("until_step")?,
        max_points: number::<u32>(&pairs, "max_points")?.unwrap_or(0),
    };
    let series = state.coordinator.get_metrics(query).await?;
    let series: Vec<SeriesJson> = series.into_iter().map(series_json).collect();
    ok(&serde_json::json!({ "series": series }))
}

/// A sweep as the page shows it: the spec's gist, the objective and every trial.
#[derive(Debug, Serialize)]
struct SweepJson {
    sweep_id: String,
    name: String,
    state: String,
    submitted_unix_ms: i64,
    finished_unix_ms: i64,
    cancel_reason: String,
    method: String,
    parameters: Vec<String>,
    objective_metric: String,
    objective_goal: String,
    max_concurrent_trials: u32,
    early_stopping: Option<EarlyStoppingJson>,
    /// Suites the base job evaluates (empty: no evaluation), one table column each.
    evaluated_suites: Vec<String>,
    trials: Vec<TrialJson>,
}

#[derive(Debug, Serialize)]
struct EarlyStoppingJson {
    metric: String,
    goal: String,
    grace_steps: u64,
    reduction_factor: u32,
}

#[derive(Debug, Serialize)]
struct TrialJson {
    trial_index: u32,
    job_id: Option<String>,
    values: BTreeMap<String, Value>,
    state: String,
    step: u64,
    total_steps: u64,
    final_metrics: BTreeMap<String, f64>,
    best_objective: Option<f64>,
    early_stopped: bool,
    stop_reason: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    evaluation: Option<EvaluationJson>,
}

fn goal_name(goal: crate::sweep::asha::Goal) -> String {
    match goal {
        crate::sweep::asha::Goal::Minimize => "minimize".into(),
        crate::sweep::asha::Goal::Maximize => "maximize".into(),
    }
}

fn sweep_json(view: SweepView) -> SweepJson {
    let record = view.record;
    let settings = settings_of(&record.spec).ok();
    let method = sgwam_proto::v1::SearchMethod::try_from(record.spec.method)
        .map(|method| method.as_str_name())
        .unwrap_or("SEARCH_METHOD_UNSPECIFIED")
        .trim_start_matches("SEARCH_METHOD_")
        .to_ascii_lowercase();
    SweepJson {
        sweep_id: record.id.to_string(),
        name: record.spec.name.clone(),
        state: record.state.as_str().to_ascii_lowercase(),
        submitted_unix_ms: record.submitted_ms,
        finished_unix_ms: record.finished_ms,
        cancel_reason: record.cancel_reason,
        method,
        parameters: record
            .spec
            .parameters
            .iter()
            .map(|p| p.path.clone())
            .collect(),
        objective_metric: settings
            .as_ref()
            .map(|s| s.objective.metric.clone())
            .unwrap_or_default(),
        objective_goal: settings
            .as_ref()
            .map(|s| goal_name(s.objective.goal))
            .unwrap_or_default(),
        max_concurrent_trials: record.spec.max_concurrent_trials,
        early_stopping: settings
            .and_then(|s| s.early_stopping)
            .map(|rule| EarlyStoppingJson {
                metric: rule.metric,
                goal: goal_name(rule.goal),
                grace_steps: rule.grace_steps,
                reduction_factor: rule.reduction_factor,
            }),
        evaluated_suites: record
            .spec
            .base
            .as_ref()
            .and_then(|base| base.evaluation.as_ref())
            .map(crate::evaluation::suites_of)
            .unwrap_or_default(),
        trials: view.trials.into_iter().map(trial_json).collect(),
    }
}

fn trial_json(view: TrialView) -> TrialJson {
    TrialJson {
        trial_index: view.trial_index,
        job_id: view.job_id.map(|id| id.to_string()),
        values: view.values,
        state: state_name(view.state),
        step: view.step,
        total_steps: view.total_steps,
        final_metrics: view.final_metrics,
        best_objective: view.best_objective,
        early_stopped: view.early_stopped,
        stop_reason: view.stop_reason,
        evaluation: view.evaluation.map(evaluation_json),
    }
}

fn sweeps_of(state: &DashboardState) -> Result<&crate::sweep::SweepController, ApiError> {
    state.sweeps.as_deref().ok_or_else(|| ApiError {
        status: StatusCode::NOT_IMPLEMENTED,
        message: "this coordinator's job store has no sweep tables".into(),
    })
}

/// `GET /api/v1/sweeps?limit=N`: the newest sweeps with their trials (no best objectives).
async fn list_sweeps(
    State(state): State<DashboardState>,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
) -> ApiResult {
    authorize(&state, &headers)?;
    let pairs = parameters(query, &["limit"])?;
    let limit = number::<u32>(&pairs, "limit")?
        .unwrap_or(DEFAULT_LIST_LIMIT)
        .clamp(1, MAX_LIST_LIMIT);
    let (views, _) = sweeps_of(&state)?
        .list(SweepFilter {
            before: None,
            limit,
        })
        .await?;
    let sweeps: Vec<SweepJson> = views.into_iter().map(sweep_json).collect();
    ok(&serde_json::json!({ "sweeps": sweeps }))
}

/// `GET /api/v1/sweeps/{id}`: one sweep with every trial's best objective.
async fn get_sweep(
    State(state): State<DashboardState>,
    headers: HeaderMap,
    Path(sweep_id): Path<String>,
    RawQuery(query): RawQuery,
) -> ApiResult {
    authorize(&state, &headers)?;
    parameters(query, &[])?;
    let sweep_id = sweep_id_of(&sweep_id)?;
    let view = sweeps_of(&state)?.get(sweep_id).await?;
    ok(&sweep_json(view))
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use axum::body::Body;
    use axum::http::Request;
    use sgwam_proto::v1::JobSpec;
    use tower::ServiceExt;

    use super::*;
    use crate::control::{ControlSettings, Coordinator};
    use crate::store::{JobStore, MetricSample, NewJob, RunRecord, SqlJobStore};
    use crate::telemetry::Telemetry;

    async fn setup(token: Option<&str>) -> (Router, Arc<SqlJobStore>) {
        let store = Arc::new(SqlJobStore::connect("sqlite::memory:").await.unwrap());
        let settings = ControlSettings {
            heartbeat_interval: Duration::from_secs(1),
            heartbeat_timeout: Duration::from_secs(5),
            schedule_interval: Duration::from_secs(1),
            output_root: "runs".into(),
            restart: crate::restart::RestartPolicy::default(),
        };
        let coordinator = Arc::new(Coordinator::new(
            store.clone(),
            settings,
            Arc::new(Telemetry::default()),
        ));
        let sweeps = coordinator.sweep_store().map(|sweep_store| {
            Arc::new(crate::sweep::SweepController::new(
                coordinator.clone(),
                sweep_store,
                Duration::from_secs(1),
            ))
        });
        let state = DashboardState::new(coordinator, sweeps, token);
        (super::super::router(state), store)
    }

    async fn get(router: &Router, uri: &str, token: Option<&str>) -> (StatusCode, Value) {
        let mut request = Request::get(uri);
        if let Some(token) = token {
            request = request.header("authorization", format!("Bearer {token}"));
        }
        let response = router
            .clone()
            .oneshot(request.body(Body::empty()).unwrap())
            .await
            .unwrap();
        let status = response.status();
        let bytes = axum::body::to_bytes(response.into_body(), 64 << 20)
            .await
            .unwrap();
        let body = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        (status, body)
    }

    async fn job_with_points(store: &SqlJobStore, points: u64) -> JobId {
        let job = store
            .insert_job(NewJob {
                spec: JobSpec {
                    name: "curve".into(),
                    ..Default::default()
                },
                submitted_ms: 1,
                sweep_id: None,
            })
            .await
            .unwrap();
        let samples: Vec<MetricSample> = (1..=points)
            .flat_map(|step| {
                let spike = if step == 777 { 100.0 } else { 0.0 };
                [
                    MetricSample {
                        name: "loss/act".into(),
                        step,
                        // A falling curve with noise, so buckets have interior extremes.
                        value: 1.0 / step as f64 + ((step * 7919) % 13) as f64 * 1e-3 + spike,
                        wall_time_ms: step as i64,
                    },
                    MetricSample {
                        name: "grad_norm".into(),
                        step,
                        value: if step == 3 { f64::NAN } else { 2.0 },
                        wall_time_ms: step as i64,
                    },
                ]
            })
            .collect();
        store.append_metrics(job.id, 0, &samples, 5).await.unwrap();
        job.id
    }

    #[tokio::test]
    async fn metrics_are_getmetrics_over_http() {
        let (router, store) = setup(None).await;
        let job = job_with_points(&store, 5000).await;
        let uri = format!("/api/v1/jobs/{job}/metrics?name=loss%2Fact&max_points=400");
        let (status, body) = get(&router, &uri, None).await;
        assert_eq!(status, StatusCode::OK, "{body}");
        let series = &body["series"][0];
        assert_eq!(series["name"], "loss/act");
        assert_eq!(series["points_in_range"], 5000);
        assert_eq!(series["downsampled"], true);
        assert_eq!(series["last_step"], 5000);
        let steps = series["steps"].as_array().unwrap();
        assert!(steps.len() <= 400 && steps.len() > 300, "{}", steps.len());
        assert_eq!(steps.len(), series["values"].as_array().unwrap().len());
        let spike = steps
            .iter()
            .position(|s| s == 777)
            .expect("the spike survives");
        assert!(series["values"][spike].as_f64().unwrap() > 100.0);

        // A zoom window at the full budget is not downsampled, and polling returns new points.
        let window = format!(
            "/api/v1/jobs/{job}/metrics?name=loss%2Fact&since_step=1000&until_step=1300&max_points=400"
        );
        let (_, body) = get(&router, &window, None).await;
        let series = &body["series"][0];
        assert_eq!(series["downsampled"], false);
        assert_eq!(series["steps"][0], 1001);
        assert_eq!(series["steps"].as_array().unwrap().len(), 300);

        // Every name when none is asked for; NaN travels as null.
        let (_, body) = get(
            &router,
            &format!("/api/v1/jobs/{job}/metrics?since_step=2&until_step=4"),
            None,
        )
        .await;
        let names: Vec<&str> = body["series"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["grad_norm", "loss/act"]);
        assert_eq!(body["series"][0]["values"], serde_json::json!([null, 2.0]));
    }

    #[tokio::test]
    async fn bad_requests_name_the_parameter() {
        let (router, store) = setup(None).await;
        let job = job_with_points(&store, 10).await;
        let cases = [
            (
                format!("/api/v1/jobs/{job}/metrics?since_step=x"),
                StatusCode::BAD_REQUEST,
                "since_step: `x`",
            ),
            (
                format!("/api/v1/jobs/{job}/metrics?max_point=3"),
                StatusCode::BAD_REQUEST,
                "unknown query parameter `max_point`",
            ),
            (
                format!("/api/v1/jobs/{job}/metrics?since_step=9&until_step=3"),
                StatusCode::BAD_REQUEST,
                "until_step: must be >= since_step",
            ),
            (
                "/api/v1/jobs/abc".to_string(),
                StatusCode::BAD_REQUEST,
                "`abc` is not a job id",
            ),
            (
                "/api/v1/jobs/99".to_string(),
                StatusCode::NOT_FOUND,
                "job 99 not found",
            ),
            (
                "/api/v1/sweeps/7".to_string(),
                StatusCode::NOT_FOUND,
                "sweep 7 not found",
            ),
        ];
        for (uri, want_status, want_message) in cases {
            let (status, body) = get(&router, &uri, None).await;
            assert_eq!(status, want_status, "{uri}: {body}");
            let message = body["error"].as_str().unwrap();
            assert!(message.contains(want_message), "{uri}: {message}");
        }
    }

    #[tokio::test]
    async fn the_api_needs_the_token_and_the_page_does_not() {
        let (router, _) = setup(Some("s3cret")).await;
        let (status, _) = get(&router, "/api/v1/jobs", None).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED);
        let (status, _) = get(&router, "/api/v1/jobs", Some("wrong")).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED);
        let (status, body) = get(&router, "/api/v1/jobs", Some("s3cret")).await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(body["jobs"], serde_json::json!([]));
        let page = router
            .clone()
            .oneshot(Request::get("/").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(page.status(), StatusCode::OK);
        let script = router
            .clone()
            .oneshot(Request::get("/assets/app.js").body(Body::empty()).unwrap())
            .await
            .unwrap();
        assert_eq!(
            script.headers()[header::CONTENT_TYPE],
            "text/javascript; charset=utf-8"
        );
    }

    #[tokio::test]
    async fn a_job_shows_its_runs_and_progress() {
        let (router, store) = setup(None).await;
        let job = job_with_points(&store, 10).await;
        for (run_id, resume_step) in [(0, 0), (1, 6)] {
            store
                .insert_run(&RunRecord {
                    job_id: job,
                    run_id,
                    resume_step,
                    resume_checkpoint_uri: String::new(),
                    scheduled_ms: 1,
                })
                .await
                .unwrap();
        }
        let (status, body) = get(&router, &format!("/api/v1/jobs/{job}"), None).await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(body["state"], "queued");
        assert_eq!(body["progress"]["step"], 10);
        assert_eq!(body["progress"]["latest_metrics"]["grad_norm"], 2.0);
        assert_eq!(body["runs"][1]["resume_step"], 6);
        let (_, list) = get(&router, "/api/v1/jobs?limit=5", None).await;
        assert_eq!(list["jobs"][0]["job_id"], job.to_string());
        assert!(
            list["jobs"][0].get("runs").is_none(),
            "listings leave runs out"
        );
    }
}
