//! `sgwam sweep ...`: submit a sweep file, show a sweep as a table, export it as CSV, list
//! and cancel sweeps, wait for one to end. Each is a call and a print: a table for people, or
//! with `--json` one document of [`crate::json`].

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use sgwam_proto::v1::{
    CancelSweepRequest, GetSweepRequest, ListSweepsRequest, SubmitSweepRequest, Sweep,
};

use crate::client::SweepClient;
use crate::commands::{WaitArgs, poll, status_error};
use crate::format::state_name;
use crate::outcome::Outcome;
use crate::output;
use crate::sweep_file::read_sweep_file;
use crate::sweep_format::{sweep_csv, sweep_state_name, sweep_table, sweeps_table, swept_paths};

/// `sgwam sweep submit FILE`.
pub async fn submit(client: &mut SweepClient, path: &Path, json: bool) -> anyhow::Result<()> {
    let spec = read_sweep_file(path)?;
    let sweep = client
        .submit_sweep(SubmitSweepRequest { spec: Some(spec) })
        .await
        .map_err(status_error)?
        .into_inner()
        .sweep
        .context("the coordinator returned no sweep")?;
    if json {
        return output::json(&crate::json::sweep(&sweep));
    }
    output::text(&submitted_text(&sweep))
}

/// What `sgwam sweep submit` prints for people: the sweep and its launched trials.
fn submitted_text(sweep: &Sweep) -> String {
    let launched = sweep.trials.iter().filter(|t| !t.job_id.is_empty()).count();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "submitted sweep {} ({}): {} trials over {}, {launched} launched",
        sweep.sweep_id,
        sweep_state_name(sweep.state),
        sweep.trials.len(),
        swept_paths(sweep).join(", ")
    );
    for trial in sweep.trials.iter().filter(|t| !t.job_id.is_empty()) {
        let _ = writeln!(
            out,
            "  trial {} -> job {} ({})",
            trial.trial_index,
            trial.job_id,
            state_name(trial.state)
        );
    }
    out
}

/// `sgwam sweep show ID`.
pub async fn show(client: &mut SweepClient, sweep_id: &str, json: bool) -> anyhow::Result<()> {
    let sweep = get(client, sweep_id).await?;
    if json {
        return output::json(&crate::json::sweep(&sweep));
    }
    output::text(&sweep_table(&sweep))
}

/// `sgwam sweep export ID` (CSV on standard output).
pub async fn export(client: &mut SweepClient, sweep_id: &str) -> anyhow::Result<()> {
    output::text(&sweep_csv(&get(client, sweep_id).await?))
}

/// `sgwam sweep list`.
pub async fn list(client: &mut SweepClient, limit: u32, json: bool) -> anyhow::Result<()> {
    let response = client
        .list_sweeps(ListSweepsRequest {
            page_size: limit,
            page_token: String::new(),
        })
        .await
        .map_err(status_error)?
        .into_inner();
    if json {
        return output::json(&crate::json::sweep_list(
            &response.sweeps,
            &response.next_page_token,
        ));
    }
    let mut text = sweeps_table(&response.sweeps);
    if !response.next_page_token.is_empty() {
        text.push_str("(more sweeps; raise --limit)\n");
    }
    output::text(&text)
}

/// `sgwam sweep cancel ID`.
pub async fn cancel(
    client: &mut SweepClient,
    sweep_id: &str,
    reason: &str,
    json: bool,
) -> anyhow::Result<()> {
    let sweep = client
        .cancel_sweep(CancelSweepRequest {
            sweep_id: sweep_id.to_string(),
            reason: reason.to_string(),
        })
        .await
        .map_err(status_error)?
        .into_inner()
        .sweep
        .context("the coordinator returned no sweep")?;
    if json {
        return output::json(&crate::json::sweep(&sweep));
    }
    output::text(&format!(
        "sweep {} is {}\n",
        sweep.sweep_id,
        sweep_state_name(sweep.state)
    ))
}

/// `sgwam sweep wait ID`: polls the sweep until it ends (or `--timeout`), prints it (the table,
/// or with `--json` its document) and returns how it ended, which is the exit status.
pub async fn wait(
    client: &mut SweepClient,
    sweep_id: &str,
    args: &WaitArgs,
) -> anyhow::Result<Outcome> {
    let client = client.clone();
    let fetch = || {
        let mut client = client.clone();
        let request = GetSweepRequest {
            sweep_id: sweep_id.to_string(),
        };
        async move {
            let sweep = client.get_sweep(request).await?.into_inner().sweep;
            sweep.ok_or_else(|| tonic::Status::internal("the coordinator returned no sweep"))
        }
    };
    let (sweep, outcome) = poll(fetch, Outcome::of_sweep, args).await?;
    if args.json {
        output::json(&crate::json::sweep(&sweep))?;
    } else {
        output::text(&sweep_table(&sweep))?;
    }
    Ok(outcome)
}

/// The sweep `sweep_id` as the coordinator has it now.
pub(crate) async fn get(client: &mut SweepClient, sweep_id: &str) -> anyhow::Result<Sweep> {
    client
        .get_sweep(GetSweepRequest {
            sweep_id: sweep_id.to_string(),
        })
        .await
        .map_err(status_error)?
        .into_inner()
        .sweep
        .context("the coordinator returned no sweep")
}
