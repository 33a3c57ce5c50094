//! SweepService handlers: translate, delegate to [`SweepController`], translate back.

use std::sync::Arc;

use sgwam_proto::v1 as pb;
use sgwam_proto::v1::sweep_service_server::SweepService;
use sgwam_proto::v1::{
    CancelSweepRequest, CancelSweepResponse, GetSweepRequest, GetSweepResponse, ListSweepsRequest,
    ListSweepsResponse, SubmitSweepRequest, SubmitSweepResponse,
};
use tonic::{Request, Response, Status};

use super::convert::job_state;
use super::status_of;
use crate::sweep::search_space::value_text;
use crate::sweep::store::SweepFilter;
use crate::sweep::{SweepController, SweepError, SweepId, SweepState, SweepView, TrialView};

/// Default and largest ListSweeps page.
const DEFAULT_PAGE_SIZE: u32 = 20;
const MAX_PAGE_SIZE: u32 = 200;

/// The SweepService implementation. Without a sweep store (a job store with no sweep tables)
/// every call says so.
#[derive(Debug, Clone)]
pub struct SweepApi {
    controller: Option<Arc<SweepController>>,
}

impl SweepApi {
    /// Handlers over `controller`.
    pub fn new(controller: Option<Arc<SweepController>>) -> SweepApi {
        SweepApi { controller }
    }

    fn controller(&self) -> Result<&SweepController, Status> {
        self.controller.as_deref().ok_or_else(|| {
            Status::unimplemented("this coordinator's job store has no sweep tables")
        })
    }
}

/// The status a client sees for a sweep error.
pub fn sweep_status(error: SweepError) -> Status {
    match error {
        SweepError::InvalidArgument(_) => Status::invalid_argument(error.to_string()),
        SweepError::NotFound(_) => Status::not_found(error.to_string()),
        SweepError::Coordinator(error) => status_of(error),
        SweepError::Store(store_error) => {
            tracing::error!(error = %store_error, "sweep store error");
            Status::unavailable("job store unavailable, try again")
        }
    }
}

/// Parses a sweep id field, naming the field when it is wrong.
fn parse_sweep_id(field: &str, text: &str) -> Result<SweepId, Status> {
    SweepId::parse(text)
        .ok_or_else(|| Status::invalid_argument(format!("{field}: `{text}` is not a sweep id")))
}

#[tonic::async_trait]
impl SweepService for SweepApi {
    async fn submit_sweep(
        &self,
        request: Request<SubmitSweepRequest>,
    ) -> Result<Response<SubmitSweepResponse>, Status> {
        let spec = request.into_inner().spec;
        let view = self
            .controller()?
            .submit(spec)
            .await
            .map_err(sweep_status)?;
        Ok(Response::new(SubmitSweepResponse {
            sweep: Some(sweep(view)),
        }))
    }

    async fn get_sweep(
        &self,
        request: Request<GetSweepRequest>,
    ) -> Result<Response<GetSweepResponse>, Status> {
        let sweep_id = parse_sweep_id("sweep_id", &request.into_inner().sweep_id)?;
        let view = self
            .controller()?
            .get(sweep_id)
            .await
            .map_err(sweep_status)?;
        Ok(Response::new(GetSweepResponse {
            sweep: Some(sweep(view)),
        }))
    }

    async fn cancel_sweep(
        &self,
        request: Request<CancelSweepRequest>,
    ) -> Result<Response<CancelSweepResponse>, Status> {
        let request = request.into_inner();
        let sweep_id = parse_sweep_id("sweep_id", &request.sweep_id)?;
        if request.reason.len() > 1024 {
            return Err(Status::invalid_argument(
                "reason: must be at most 1024 bytes",
            ));
        }
        let view = self
            .controller()?
            .cancel(sweep_id, request.reason)
            .await
            .map_err(sweep_status)?;
        Ok(Response::new(CancelSweepResponse {
            sweep: Some(sweep(view)),
        }))
    }

    async fn list_sweeps(
        &self,
        request: Request<ListSweepsRequest>,
    ) -> Result<Response<ListSweepsResponse>, Status> {
        let request = request.into_inner();
        let before = if request.page_token.is_empty() {
            None
        } else {
            Some(parse_sweep_id("page_token", &request.page_token)?)
        };
        let limit = match request.page_size {
            0 => DEFAULT_PAGE_SIZE,
            size => size.min(MAX_PAGE_SIZE),
        };
        let (views, next) = self
            .controller()?
            .list(SweepFilter { before, limit })
            .await
            .map_err(sweep_status)?;
        Ok(Response::new(ListSweepsResponse {
            sweeps: views.into_iter().map(sweep).collect(),
            next_page_token: next.map(|id| id.to_string()).unwrap_or_default(),
        }))
    }
}

fn sweep(view: SweepView) -> pb::Sweep {
    let record = view.record;
    pb::Sweep {
        sweep_id: record.id.to_string(),
        state: sweep_state(record.state) as i32,
        trials: view.trials.into_iter().map(trial).collect(),
        submitted_unix_ms: record.submitted_ms,
        finished_unix_ms: record.finished_ms,
        cancel_reason: record.cancel_reason,
        spec: Some(record.spec),
    }
}

fn sweep_state(state: SweepState) -> pb::SweepState {
    match state {
        SweepState::Running => pb::SweepState::Running,
        SweepState::Completed => pb::SweepState::Completed,
        SweepState::Cancelled => pb::SweepState::Cancelled,
    }
}

fn trial(view: TrialView) -> pb::SweepTrial {
    pb::SweepTrial {
        trial_index: view.trial_index,
        job_id: view.job_id.map(|id| id.to_string()).unwrap_or_default(),
        values: view
            .values
            .iter()
            .map(|(path, value)| (path.clone(), value_text(value)))
            .collect(),
        state: job_state(view.state) as i32,
        final_metrics: view.final_metrics.into_iter().collect(),
        best_objective: view.best_objective,
        early_stopped: view.early_stopped,
        stop_reason: view.stop_reason,
        rung_values: view
            .rung_values
            .into_iter()
            .map(|value| value.unwrap_or(f64::NAN))
            .collect(),
        step: view.step,
        total_steps: view.total_steps,
        evaluation: view.evaluation.map(super::convert::evaluation),
    }
}
