//! `hdmi checkpoint fetch`: a consumer of the checkpoint exchange. It asks the coordinator where
//! a task's latest checkpoint is, fetches its manifest and every file it lists from the agent
//! that wrote it (shared memory on the same host, zenoh otherwise), checks each sha256, and
//! writes the verified checkpoint into a folder of its own (temporary name, then rename).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use hdmi_shared::exchange::fetch_verified;
use hdmi_shared::runtime::{CHECKPOINT, CheckpointLocation, topic};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, Route};
use hdmi_workers::train::checkpoint::{MANIFEST_FILE, Manifest};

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
}

/// Fetches and verifies the checkpoint.
pub fn fetch(args: FetchArgs) -> Result<()> {
    let endpoint = Endpoint::parse(&args.coordinator)?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let bus = Bus::open(&BusOptions::client(endpoint, Some(Duration::from_secs(30)))).await?;
        let timeout = Duration::from_secs(30);
        let mut location: Option<CheckpointLocation> = None;
        let mut last_error = String::new();
        for _ in 0..50 {
            match bus.request(&topic(CHECKPOINT), &args.task, Duration::from_secs(2)).await {
                Ok(Some(l)) => {
                    location = Some(l);
                    break;
                }
                Ok(None) => last_error = format!("task {} has no checkpoint yet", args.task),
                Err(e) => last_error = e.to_string(),
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let Some(loc) = location else { bail!("{last_error}") };
        let (bytes, route) = fetch_verified(&bus, &loc.agent, &loc.host, &loc.dir.join(MANIFEST_FILE), &loc.manifest_sha256, timeout)
            .await
            .with_context(|| format!("fetching the manifest of {}", loc.dir.display()))?;
        let manifest: Manifest = serde_json::from_slice(&bytes).context("the fetched manifest")?;
        let name = format!("step-{:09}", loc.step);
        let tmp = args.out.join(format!(".{name}.tmp"));
        std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        std::fs::write(tmp.join(MANIFEST_FILE), &bytes)?;
        let mut files = vec![serde_json::json!({ "file": MANIFEST_FILE, "bytes": bytes.len(), "sha256": loc.manifest_sha256 })];
        for (file, sha) in &manifest.files {
            let (data, _) = fetch_verified(&bus, &loc.agent, &loc.host, &loc.dir.join(file), sha, timeout)
                .await
                .with_context(|| format!("fetching {file} of {}", loc.dir.display()))?;
            std::fs::write(tmp.join(file), &data)?;
            files.push(serde_json::json!({ "file": file, "bytes": data.len(), "sha256": sha }));
        }
        let dest = args.out.join(&name);
        let _ = std::fs::remove_dir_all(&dest);
        std::fs::rename(&tmp, &dest)?;
        let route = match route {
            Route::SharedMemory => "iceoryx2",
            Route::Network => "zenoh",
        };
        if args.json {
            println!("{}", serde_json::json!({ "dir": dest, "step": loc.step, "agent": loc.agent, "route": route, "files": files }));
        } else {
            println!("fetched step {} from {} over {route}: {} files verified into {}", loc.step, loc.agent, files.len(), dest.display());
        }
        bus.close().await.ok();
        Ok(())
    })
}
