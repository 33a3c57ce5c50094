//! The coordinator's integration tests, one binary: its gRPC API end to end, restarts,
//! hostile input, sweeps, evaluations, the job-store conformance suite over both databases and
//! the dashboard in a browser.

mod support;

mod dashboard_browser;
mod end_to_end;
mod evaluations;
mod hostile_input;
mod restarts;
mod store_conformance;
mod sweeps;
