//! Connecting to the coordinator, with the bearer token on every call.

use std::path::Path;

use anyhow::Context;
use sgwam_proto::v1::job_service_client::JobServiceClient;
use sgwam_proto::v1::sweep_service_client::SweepServiceClient;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

/// The job API client the commands use.
pub type JobClient = JobServiceClient<InterceptedService<Channel, TokenInterceptor>>;
/// The sweep API client of `sgwam sweep`.
pub type SweepClient = SweepServiceClient<InterceptedService<Channel, TokenInterceptor>>;

/// Where the coordinator is when nothing says otherwise.
pub const DEFAULT_COORDINATOR: &str = "http://127.0.0.1:50051";

/// The coordinator's URL: `--coordinator` (or its alias `--addr`, or `SGWAM_COORDINATOR`, the
/// worker's names for it), else `SGWAM_ADDR`, else [`DEFAULT_COORDINATOR`].
pub fn coordinator_url(flag: Option<&str>) -> String {
    resolve_coordinator(flag, std::env::var("SGWAM_ADDR").ok().as_deref())
}

fn resolve_coordinator(flag: Option<&str>, addr_variable: Option<&str>) -> String {
    flag.or(addr_variable.filter(|value| !value.is_empty()))
        .unwrap_or(DEFAULT_COORDINATOR)
        .to_string()
}

/// Largest answer accepted (a GetMetrics answer at 100,000 points a series is large).
const MAX_DECODED_MESSAGE: usize = 64 * 1024 * 1024;

/// Adds `authorization: Bearer <token>` when a token is configured.
#[derive(Debug, Clone)]
pub struct TokenInterceptor {
    header: Option<MetadataValue<Ascii>>,
}

impl TokenInterceptor {
    /// An interceptor for `token` (none: calls go without credentials).
    pub fn new(token: Option<&str>) -> anyhow::Result<TokenInterceptor> {
        let header = match token {
            Some(token) => Some(
                format!("Bearer {token}")
                    .parse()
                    .context("the token must be printable ASCII")?,
            ),
            None => None,
        };
        Ok(TokenInterceptor { header })
    }
}

impl Interceptor for TokenInterceptor {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(header) = &self.header {
            request
                .metadata_mut()
                .insert("authorization", header.clone());
        }
        Ok(request)
    }
}

/// Connects to `addr` (`http://host:port`, or `https://` with `ca_cert`).
pub async fn connect(
    addr: &str,
    token: Option<&str>,
    ca_cert: Option<&Path>,
) -> anyhow::Result<JobClient> {
    let channel = connect_channel(addr, ca_cert).await?;
    let client = JobServiceClient::with_interceptor(channel, TokenInterceptor::new(token)?)
        .max_decoding_message_size(MAX_DECODED_MESSAGE);
    Ok(client)
}

/// The sweep API at `addr`, like [`connect`].
pub async fn connect_sweeps(
    addr: &str,
    token: Option<&str>,
    ca_cert: Option<&Path>,
) -> anyhow::Result<SweepClient> {
    let channel = connect_channel(addr, ca_cert).await?;
    let client = SweepServiceClient::with_interceptor(channel, TokenInterceptor::new(token)?)
        .max_decoding_message_size(MAX_DECODED_MESSAGE);
    Ok(client)
}

async fn connect_channel(addr: &str, ca_cert: Option<&Path>) -> anyhow::Result<Channel> {
    let mut endpoint = Endpoint::from_shared(addr.to_string())
        .with_context(|| format!("invalid address `{addr}`"))?;
    if let Some(ca_cert) = ca_cert {
        let pem =
            std::fs::read(ca_cert).with_context(|| format!("cannot read {}", ca_cert.display()))?;
        let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
        endpoint = endpoint
            .tls_config(tls)
            .context("invalid TLS configuration")?;
    }
    endpoint
        .connect()
        .await
        .with_context(|| format!("cannot connect to the coordinator at {addr}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_wins_then_sgwam_addr_then_the_default() {
        assert_eq!(
            resolve_coordinator(Some("http://a:1"), Some("http://b:2")),
            "http://a:1"
        );
        assert_eq!(resolve_coordinator(None, Some("http://b:2")), "http://b:2");
        assert_eq!(resolve_coordinator(None, Some("")), DEFAULT_COORDINATOR);
        assert_eq!(resolve_coordinator(None, None), DEFAULT_COORDINATOR);
    }
}
