//! The API client of the coordinator's gRPC service, as every command that talks to a running
//! coordinator uses it (`hdmi job`, `hdmi sweep`, `hdmi top`): its address and token, and its errors
//! as one line.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use hdmi_shared::api;
use hdmi_shared::api::coordinator_client::CoordinatorClient;
use tonic::transport::Channel;

/// The default gRPC address of a standalone coordinator.
pub const DEFAULT_API: &str = "http://127.0.0.1:50051";

/// How to reach the API.
#[derive(Args, Clone)]
pub struct ApiArgs {
    /// The coordinator's gRPC URL.
    #[arg(long, env = "HDMI_API", default_value = DEFAULT_API)]
    pub(crate) api: String,
    /// Bearer token (or HDMI_TOKEN).
    #[arg(long, env = "HDMI_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    /// The CA certificate (PEM) that signed the coordinator's, for an https:// API.
    #[arg(long, env = "HDMI_API_CA")]
    pub(crate) api_ca: Option<PathBuf>,
}

impl ApiArgs {
    /// A client of this API, retrying for up to 3 s (a command's patience for its coordinator).
    pub async fn connect(&self) -> Result<Client> {
        Client::connect(self, Duration::from_secs(3)).await
    }
}

/// An API client that adds the bearer token to each call.
pub struct Client {
    pub(crate) inner: CoordinatorClient<Channel>,
    token: Option<String>,
}

impl Client {
    /// Connects to the API `api` names, retrying for up to `patience`.
    pub async fn connect(api: &ApiArgs, patience: Duration) -> Result<Self> {
        let url = &api.api;
        let mut endpoint = tonic::transport::Endpoint::from_shared(url.clone())
            .with_context(|| format!("invalid API URL {url}"))?;
        match &api.api_ca {
            Some(ca) => {
                let pem = std::fs::read(ca)
                    .with_context(|| format!("cannot read the API CA {}", ca.display()))?;
                let tls = tonic::transport::ClientTlsConfig::new()
                    .ca_certificate(tonic::transport::Certificate::from_pem(pem));
                endpoint = endpoint.tls_config(tls).with_context(|| format!("TLS for {url}"))?;
            }
            None if url.starts_with("https://") => {
                bail!(
                    "{url} is https: give the CA certificate that signed the coordinator's (--api-ca)"
                )
            }
            None => {}
        }
        let token = api.token.clone();
        let deadline = std::time::Instant::now() + patience;
        loop {
            match endpoint.connect().await {
                Ok(channel) => {
                    let inner = CoordinatorClient::new(channel).max_decoding_message_size(64 << 20);
                    return Ok(Self { inner, token });
                }
                Err(e) if std::time::Instant::now() >= deadline => {
                    bail!(
                        "cannot reach the coordinator at {url}: {e} (is `hdmi coordinator` running?)"
                    )
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    }

    pub(crate) fn req<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = &self.token
            && let Ok(v) = format!("Bearer {t}").parse()
        {
            r.metadata_mut().insert("authorization", v);
        }
        r
    }

    /// SubmitJob.
    pub async fn submit(&mut self, config: &str, origin: &str) -> Result<api::Job> {
        let r = self.req(api::SubmitJobRequest {
            config_toml: config.to_owned(),
            origin: origin.to_owned(),
        });
        Ok(self.inner.submit_job(r).await.map_err(status)?.into_inner())
    }

    /// GetJob.
    pub async fn job(&mut self, id: u64) -> Result<api::Job> {
        let r = self.req(api::GetJobRequest { job_id: id });
        Ok(self.inner.get_job(r).await.map_err(status)?.into_inner())
    }

    /// CancelJob.
    pub async fn cancel(&mut self, id: u64) -> Result<api::Job> {
        let r = self.req(api::CancelJobRequest { job_id: id });
        Ok(self.inner.cancel_job(r).await.map_err(status)?.into_inner())
    }
}

pub(crate) fn status(s: tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{}: {}", code_name(s.code()), s.message())
}

fn code_name(c: tonic::Code) -> &'static str {
    match c {
        tonic::Code::InvalidArgument => "invalid argument",
        tonic::Code::Unauthenticated => "unauthenticated",
        tonic::Code::NotFound => "not found",
        tonic::Code::Unavailable => "coordinator unavailable",
        tonic::Code::FailedPrecondition => "failed precondition",
        _ => "error",
    }
}
