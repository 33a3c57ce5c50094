//! `sgwam.v1.PolicyService` over the batching thread.

use sgwam_proto::v1::policy_service_server::{PolicyService, PolicyServiceServer};
use sgwam_proto::v1::{
    GetPolicyInfoRequest, GetPolicyInfoResponse, InferRequest, InferResponse, RgbImage,
};
use sgwam_trainer::serving::{PolicyInput, VIEWS};
use tonic::{Request, Response, Status};

use crate::batcher::BatcherHandle;

/// What GetPolicyInfo reports besides the latency counters.
#[derive(Debug, Clone)]
pub struct PolicyDescription {
    pub checkpoint: String,
    pub step: u64,
    pub horizon: u32,
    pub action_dim: u32,
    pub integration_steps: u32,
    pub device: String,
}

pub struct PolicyServiceImpl {
    batcher: BatcherHandle,
    description: PolicyDescription,
}

impl PolicyServiceImpl {
    pub fn new(batcher: BatcherHandle, description: PolicyDescription) -> Self {
        Self {
            batcher,
            description,
        }
    }

    pub fn into_server(self) -> PolicyServiceServer<Self> {
        // Two 256x256 views are ~390 kB; leave room for larger cameras.
        PolicyServiceServer::new(self).max_decoding_message_size(64 << 20)
    }
}

/// Checks a request's fields and turns it into the policy's input; errors name the field.
pub fn policy_input(request: InferRequest) -> Result<PolicyInput, Status> {
    if request.images.len() != VIEWS {
        return Err(Status::invalid_argument(format!(
            "images: expected {VIEWS} views (main camera, then wrist camera), got {}",
            request.images.len()
        )));
    }
    if request.instruction.trim().is_empty() {
        return Err(Status::invalid_argument("instruction: must not be empty"));
    }
    let images = request
        .images
        .into_iter()
        .enumerate()
        .map(|(i, image)| rgb(i, image))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(i) = request.state.iter().position(|v| !v.is_finite()) {
        return Err(Status::invalid_argument(format!(
            "state[{i}]: must be a finite number"
        )));
    }
    Ok(PolicyInput {
        images,
        instruction: request.instruction,
        state: request.state,
    })
}

fn rgb(index: usize, image: RgbImage) -> Result<sgwam_dataset::RgbImage, Status> {
    let RgbImage { height, width, rgb } = image;
    if height == 0 || width == 0 || height > 4096 || width > 4096 {
        return Err(Status::invalid_argument(format!(
            "images[{index}]: {width}x{height} is not a camera image size (1..=4096 per side)"
        )));
    }
    let expected = height as usize * width as usize * 3;
    if rgb.len() != expected {
        return Err(Status::invalid_argument(format!(
            "images[{index}].rgb: {width}x{height} RGB needs {expected} bytes, got {}",
            rgb.len()
        )));
    }
    Ok(sgwam_dataset::RgbImage {
        height,
        width,
        data: rgb,
    })
}

#[tonic::async_trait]
impl PolicyService for PolicyServiceImpl {
    #[tracing::instrument(skip_all, fields(rpc = "Infer"))]
    async fn infer(
        &self,
        request: Request<InferRequest>,
    ) -> Result<Response<InferResponse>, Status> {
        let input = policy_input(request.into_inner())?;
        let answer = self.batcher.infer(input).await.map_err(Status::internal)?;
        let horizon = answer.actions.len() as u32;
        let action_dim = answer.actions.first().map_or(0, Vec::len) as u32;
        Ok(Response::new(InferResponse {
            horizon,
            action_dim,
            actions: answer.actions.into_iter().flatten().collect(),
            batch_size: answer.batch_size as u32,
            queue_ms: answer.queue.as_secs_f64() * 1e3,
            compute_ms: answer.compute.as_secs_f64() * 1e3,
        }))
    }

    #[tracing::instrument(skip_all, fields(rpc = "GetPolicyInfo"))]
    async fn get_policy_info(
        &self,
        _: Request<GetPolicyInfoRequest>,
    ) -> Result<Response<GetPolicyInfoResponse>, Status> {
        let stats = self
            .batcher
            .stats
            .lock()
            .expect("the stats lock is never poisoned")
            .clone();
        let d = &self.description;
        Ok(Response::new(GetPolicyInfoResponse {
            checkpoint: d.checkpoint.clone(),
            step: d.step,
            horizon: d.horizon,
            action_dim: d.action_dim,
            views: VIEWS as u32,
            integration_steps: d.integration_steps,
            requests: stats.requests,
            batches: stats.batches,
            latency_p50_ms: stats.quantile_ms(0.5),
            latency_p95_ms: stats.quantile_ms(0.95),
            latency_max_ms: stats.quantile_ms(1.0),
            device: d.device.clone(),
        }))
    }
}

/// Serves the policy on `listener` until `shutdown` resolves.
pub async fn serve(
    service: PolicyServiceImpl,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let incoming = tonic::transport::server::TcpIncoming::from(listener);
    tonic::transport::Server::builder()
        .add_service(service.into_server())
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}
