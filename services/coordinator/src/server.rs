//! Wires the store, the control plane, the gRPC services and the HTTP endpoint together.

use std::net::SocketAddr;
use std::sync::Arc;

use sgwam_proto::v1::job_service_server::JobServiceServer;
use sgwam_proto::v1::sweep_service_server::SweepServiceServer;
use sgwam_proto::v1::worker_service_server::WorkerServiceServer;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};

use crate::config::CoordinatorConfig;
use crate::control::{ControlSettings, Coordinator, spawn_background_tasks};
use crate::dashboard::DashboardState;
use crate::grpc::{BearerAuth, JobApi, RpcMetricsLayer, SweepApi, WorkerApi};
use crate::store::{JobStore, SqlJobStore, StoreError};
use crate::sweep::SweepController;
use crate::telemetry::Telemetry;

/// Why the coordinator could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The job store could not be opened or migrated.
    #[error("job store: {0}")]
    Store(#[from] StoreError),
    /// A listen address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// The TLS files could not be read.
    #[error("cannot read TLS file {path}: {source}")]
    TlsFile {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// tonic refused the configuration or the server failed.
    #[error("grpc server: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The reflection service could not load the descriptors.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// Running jobs could not be recovered from the store.
    #[error("recovering running jobs: {0}")]
    Recovery(#[from] crate::error::CoordinatorError),
}

/// A started coordinator. Drop it or call [`RunningCoordinator::shutdown`] to stop.
#[derive(Debug)]
pub struct RunningCoordinator {
    /// Where gRPC listens (the real port when configured with port 0).
    pub grpc_addr: SocketAddr,
    /// Where /metrics listens, if enabled.
    pub http_addr: Option<SocketAddr>,
    /// The control plane, for in-process tests and tools.
    pub coordinator: Arc<Coordinator>,
    /// The sweep operations (`None` when the job store has no sweep tables).
    pub sweeps: Option<Arc<SweepController>>,
    shutdown: Option<oneshot::Sender<()>>,
    grpc_task: Option<JoinHandle<Result<(), tonic::transport::Error>>>,
    /// The scheduling, liveness and sweep loops: stopped after their pass on shutdown.
    loops: Vec<JoinHandle<()>>,
    /// The HTTP server, if any: aborted once gRPC has drained.
    http_task: Option<JoinHandle<()>>,
}

/// How long a shutdown waits for a loop to finish its pass before aborting it.
const LOOP_STOP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

impl RunningCoordinator {
    /// Shuts down so that a successor on the same store carries on where this one stopped:
    /// the loops finish their pass and stop (so no run is failed while the heartbeats cannot
    /// reach a draining server), the assignment streams end, and the gRPC server stops
    /// accepting calls and drains.
    pub async fn shutdown(mut self) -> Result<(), ServerError> {
        self.coordinator.begin_shutdown();
        for mut task in self.loops.drain(..) {
            if tokio::time::timeout(LOOP_STOP_TIMEOUT, &mut task)
                .await
                .is_err()
            {
                tracing::warn!(timeout = ?LOOP_STOP_TIMEOUT, "a loop did not finish its pass; aborting it");
                task.abort();
            }
        }
        self.coordinator.close_streams().await;
        if let Some(shutdown) = self.shutdown.take() {
            let _ = shutdown.send(());
        }
        let result = match self.grpc_task.take() {
            Some(task) => task.await.unwrap_or(Ok(())),
            None => Ok(()),
        };
        if let Some(task) = self.http_task.take() {
            task.abort();
        }
        Ok(result?)
    }
}

impl Drop for RunningCoordinator {
    fn drop(&mut self) {
        self.coordinator.begin_shutdown();
        if let Some(shutdown) = self.shutdown.take() {
            let _ = shutdown.send(());
        }
        for task in self.loops.iter().chain(&self.http_task) {
            task.abort();
        }
    }
}

/// Every gRPC service the router below serves, and so all that reflection advertises: the
/// proto crate's descriptors also describe `PolicyService`, which `sgwam-policy` serves and
/// the coordinator does not.
pub const SERVED_SERVICES: [&str; 6] = [
    sgwam_proto::v1::job_service_server::SERVICE_NAME,
    sgwam_proto::v1::worker_service_server::SERVICE_NAME,
    sgwam_proto::v1::sweep_service_server::SERVICE_NAME,
    tonic_health::pb::health_server::SERVICE_NAME,
    tonic_reflection::pb::v1::server_reflection_server::SERVICE_NAME,
    tonic_reflection::pb::v1alpha::server_reflection_server::SERVICE_NAME,
];

/// Reflection over the API's descriptors, advertising only [`SERVED_SERVICES`].
fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    let builder = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(sgwam_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET);
    SERVED_SERVICES
        .iter()
        .fold(builder, |builder, name| builder.with_service_name(*name))
}

/// Opens the store, starts the loops and serves gRPC (and /metrics) until shut down.
pub async fn start(config: &CoordinatorConfig) -> Result<RunningCoordinator, ServerError> {
    let store = SqlJobStore::connect(&config.database_url).await?;
    tracing::info!(backend = store.backend_name(), "job store ready");
    start_with_store(config, Arc::new(store)).await
}

/// [`start`] over an already opened store.
pub async fn start_with_store(
    config: &CoordinatorConfig,
    store: Arc<dyn JobStore>,
) -> Result<RunningCoordinator, ServerError> {
    let telemetry = Arc::new(Telemetry::default());
    let settings = ControlSettings {
        heartbeat_interval: config.heartbeat_interval(),
        heartbeat_timeout: config.heartbeat_timeout(),
        schedule_interval: config.schedule_interval(),
        output_root: config.output_root.clone(),
        restart: config.restart.clone(),
    };
    let coordinator = Arc::new(Coordinator::new(store, settings, Arc::clone(&telemetry)));
    let recovery = coordinator.recover().await?;
    if recovery.active_jobs > 0 {
        tracing::info!(
            jobs = recovery.active_jobs,
            workers = recovery.restored_workers,
            "recovered running jobs from the store"
        );
    }
    let sweeps = coordinator.sweep_store().map(|sweep_store| {
        Arc::new(SweepController::new(
            Arc::clone(&coordinator),
            sweep_store,
            config.schedule_interval(),
        ))
    });

    // Bound (and the HTTP server spawned) only once every fallible step below has passed,
    // so a failed start leaves nothing running.
    let mut http = None;
    let http_addr = match config.http_addr {
        Some(addr) => {
            let listener = TcpListener::bind(addr)
                .await
                .map_err(|source| ServerError::Bind { addr, source })?;
            let local = listener
                .local_addr()
                .map_err(|source| ServerError::Bind { addr, source })?;
            let dashboard = DashboardState::new(
                Arc::clone(&coordinator),
                sweeps.clone(),
                config.auth_token.as_deref(),
            );
            http = Some((listener, dashboard));
            Some(local)
        }
        None => None,
    };

    if config.auth_token.is_none() {
        tracing::warn!("no auth token configured: every caller is accepted (use --auth-token)");
    }
    let auth = BearerAuth::new(config.auth_token.as_deref());
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<JobServiceServer<JobApi>>()
        .await;
    health_reporter
        .set_serving::<WorkerServiceServer<WorkerApi>>()
        .await;
    health_reporter
        .set_serving::<SweepServiceServer<SweepApi>>()
        .await;
    // Both reflection versions: newer grpcurl speaks v1, older tools only v1alpha.
    let reflection = reflection_builder().build_v1()?;
    let reflection_alpha = reflection_builder().build_v1alpha()?;

    let mut builder = Server::builder();
    if let Some(tls) = &config.tls {
        let read = |path: &std::path::Path| {
            std::fs::read(path).map_err(|source| ServerError::TlsFile {
                path: path.to_path_buf(),
                source,
            })
        };
        let identity = Identity::from_pem(read(&tls.cert_path)?, read(&tls.key_path)?);
        builder = builder.tls_config(ServerTlsConfig::new().identity(identity))?;
    }
    let router = builder
        .trace_fn(|request| tracing::info_span!("rpc", method = %request.uri().path()))
        .layer(RpcMetricsLayer::new(telemetry))
        .add_service(health_service)
        .add_service(InterceptedService::new(reflection, auth.clone()))
        .add_service(InterceptedService::new(reflection_alpha, auth.clone()))
        .add_service(InterceptedService::new(
            JobServiceServer::new(JobApi::new(Arc::clone(&coordinator)))
                .max_decoding_message_size(config.max_message_bytes),
            auth.clone(),
        ))
        .add_service(InterceptedService::new(
            WorkerServiceServer::new(WorkerApi::new(Arc::clone(&coordinator)))
                .max_decoding_message_size(config.max_message_bytes),
            auth.clone(),
        ))
        .add_service(SweepServiceServer::with_interceptor(
            SweepApi::new(sweeps.clone()),
            auth,
        ));

    let addr = config.grpc_addr;
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|source| ServerError::Bind { addr, source })?;
    let grpc_addr = listener
        .local_addr()
        .map_err(|source| ServerError::Bind { addr, source })?;
    let (shutdown, shutdown_signal) = oneshot::channel::<()>();
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
    let grpc_task = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async {
        let _ = shutdown_signal.await;
    }));
    let http_task = http.map(|(listener, dashboard)| {
        tokio::spawn(serve_http(listener, Arc::clone(&coordinator), dashboard))
    });
    let mut loops = spawn_background_tasks(&coordinator);
    if let Some(sweeps) = &sweeps {
        loops.push(sweeps.spawn_loop());
    }
    tracing::info!(%grpc_addr, http_addr = ?http_addr, tls = config.tls.is_some(), "coordinator listening");
    Ok(RunningCoordinator {
        grpc_addr,
        http_addr,
        coordinator,
        sweeps,
        shutdown: Some(shutdown),
        grpc_task: Some(grpc_task),
        loops,
        http_task,
    })
}

/// The HTTP side: `/metrics` (Prometheus text), `/healthz` and the dashboard (`/` and its
/// JSON API under `/api/v1`).
async fn serve_http(
    listener: TcpListener,
    coordinator: Arc<Coordinator>,
    dashboard: DashboardState,
) {
    use axum::extract::State;
    use axum::http::{StatusCode, header};
    use axum::response::IntoResponse;
    use axum::routing::get;

    async fn metrics(State(coordinator): State<Arc<Coordinator>>) -> axum::response::Response {
        match coordinator.gauges().await {
            Ok(gauges) => {
                let body = coordinator.telemetry().render(&gauges);
                ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], body).into_response()
            }
            Err(error) => (StatusCode::SERVICE_UNAVAILABLE, error.to_string()).into_response(),
        }
    }

    let app = axum::Router::new()
        .route("/metrics", get(metrics))
        .route("/healthz", get(|| async { "ok" }))
        .with_state(coordinator)
        .merge(crate::dashboard::router(dashboard));
    if let Err(error) = axum::serve(listener, app).await {
        tracing::error!(%error, "http server stopped");
    }
}
