//! `hdmi checkpoint fetch`: a consumer of the checkpoint exchange. It asks the coordinator where
//! a task's latest checkpoint is, fetches its manifest and every file it lists from the agent
//! that wrote it (shared memory on the same host, zenoh otherwise), checks each sha256, and
//! writes the verified checkpoint into a folder of its own (temporary name, then rename).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use hdmi_shared::auth::Identity;
use hdmi_shared::exchange::{fetch_checkpoint, locate_checkpoint};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, Route};
use serde_json::json;

/// `hdmi checkpoint fetch`.
#[derive(Args)]
pub struct FetchArgs {
    /// The coordinator's zenoh endpoint.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    coordinator: String,
    /// The task whose latest checkpoint to fetch.
    #[arg(long)]
    task: u64,
    /// Folder to write the checkpoint into (created; a `step-N` folder inside).
    #[arg(long)]
    out: PathBuf,
    /// Print JSON (route, bytes, sha256 per file).
    #[arg(long)]
    json: bool,
    /// The coordinator's API token (or set HDMI_TOKEN): a coordinator that authenticates its
    /// agents hands checkpoints only to them and to holders of its token.
    #[arg(long, env = "HDMI_TOKEN", hide_env_values = true)]
    token: Option<String>,
    #[command(flatten)]
    security: crate::cli::roles::ZenohClientSecurity,
}

/// Fetches and verifies the checkpoint.
pub fn fetch(args: FetchArgs) -> Result<()> {
    let endpoint = Endpoint::parse(&args.coordinator)?;
    hdmi_shared::transport::shm::scope_to(&endpoint);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let bus = Bus::open(&BusOptions::client(
            endpoint,
            args.security.link(),
            Some(Duration::from_secs(30)),
        )).await?;
        let identity = Identity::Client(args.token.clone());
        let loc = locate_checkpoint(&bus, &identity, args.task, Duration::from_secs(10)).await?;
        let got = fetch_checkpoint(&bus, &loc, &args.out, Duration::from_secs(30))
            .await
            .with_context(|| format!("fetching the checkpoint in {}", loc.dir.display()))?;
        let route = match got.route {
            Route::SharedMemory => "iceoryx2",
            Route::Network => "zenoh",
        };
        if args.json {
            let files: Vec<_> = got
                .files
                .iter()
                .map(|(file, bytes, sha)| json!({ "file": file, "bytes": bytes, "sha256": sha }))
                .collect();
            println!(
                "{}",
                json!({ "dir": got.dir, "step": got.step, "agent": loc.agent, "route": route, "files": files })
            );
        } else {
            println!(
                "fetched step {} from {} over {route}: {} files verified into {}",
                got.step,
                loc.agent,
                got.files.len(),
                got.dir.display()
            );
        }
        bus.close().await.ok();
        Ok(())
    })
}
