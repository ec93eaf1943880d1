//! Artifact bytes between agents (checkpoints, above all): each agent serves the files of the
//! task folders it worked on, on `hdmi/files/<agent>`, over both backends at once:
//!
//! - iceoryx2 ([`shm`](crate::transport::shm)) for consumers on the same host: the file is read
//!   from disk straight into the loaned shared-memory response;
//! - a zenoh queryable for consumers elsewhere.
//!
//! A consumer picks the route by the producer's [`HostId`] ([`Route::for_peer`]) and checks every
//! file's sha256 against what the producer announced before using it.
//!
//! Replies start with one status byte: 0 and the file's bytes, or 1 and an error message.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::transport::shm::{Reply, ShmClient, ShmServer};
use crate::transport::{Bus, HostId, Result, Route, Service, Topic, TransportError};

/// Parent topic of the file services.
pub const FILES: &str = "hdmi/files";

/// The file service topic of `agent`.
pub fn files_topic(agent: &str) -> Result<Topic> {
    Topic::new(FILES)?.join(agent)
}

#[derive(Serialize, Deserialize)]
struct FileRequest {
    path: PathBuf,
}

/// The folders an agent serves.
#[derive(Clone, Default)]
pub struct Served(Arc<Mutex<Vec<PathBuf>>>);

impl Served {
    /// Serves the files under `dir` from now on.
    pub fn allow(&self, dir: &Path) {
        let mut v = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if !v.iter().any(|d| d == dir) {
            v.push(dir.to_owned());
        }
    }

    fn check(&self, path: &Path) -> std::result::Result<(), String> {
        let clean = path
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::RootDir));
        let v = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if clean && path.is_absolute() && v.iter().any(|d| path.starts_with(d)) {
            Ok(())
        } else {
            Err(format!("{} is not in a task folder this agent serves", path.display()))
        }
    }
}

/// A running file service (both backends); dropping it stops serving.
pub struct FileServer {
    _zenoh: Service,
    _shm: Option<ShmServer>,
    /// The folders served.
    pub served: Served,
}

fn frame_error(message: &str) -> Vec<u8> {
    let mut v = vec![1u8];
    v.extend_from_slice(message.as_bytes());
    v
}

/// Serves this agent's task folders.
pub async fn serve_files(bus: &Bus, agent: &str) -> Result<FileServer> {
    let topic = files_topic(agent)?;
    let served = Served::default();
    let s = served.clone();
    let zenoh = bus
        .create_bytes_service(&topic, move |bytes| {
            let s = s.clone();
            async move {
                let req: FileRequest = serde_json::from_slice(&bytes)
                    .map_err(|e| format!("malformed request: {e}"))?;
                Ok(tokio::task::spawn_blocking(move || {
                    match s.check(&req.path).and_then(|()| {
                        std::fs::read(&req.path).map_err(|e| format!("{}: {e}", req.path.display()))
                    }) {
                        Ok(data) => {
                            let mut v = Vec::with_capacity(data.len() + 1);
                            v.push(0);
                            v.extend_from_slice(&data);
                            v
                        }
                        Err(e) => frame_error(&e),
                    }
                })
                .await
                .unwrap_or_else(|e| frame_error(&e.to_string())))
            }
        })
        .await?;
    let s = served.clone();
    let shm = match ShmServer::create(&topic, 1 << 20, move |req| {
        let req: FileRequest =
            serde_json::from_slice(req).map_err(|e| format!("malformed request: {e}"))?;
        let opened = s.check(&req.path).and_then(|()| {
            std::fs::File::open(&req.path)
                .and_then(|f| f.metadata().map(|m| (f, m.len() as usize)))
                .map_err(|e| format!("{}: {e}", req.path.display()))
        });
        Ok(match opened {
            Ok((mut file, len)) => Reply {
                len: len + 1,
                write: Box::new(move |out| {
                    out[0] = 0;
                    file.read_exact(&mut out[1..]).map_err(|e| e.to_string())
                }),
            },
            Err(e) => Reply::bytes(frame_error(&e)),
        })
    }) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!("no shared-memory file service ({e}); same-host peers use zenoh");
            None
        }
    };
    Ok(FileServer { _zenoh: zenoh, _shm: shm, served })
}

fn unframe(topic: &Topic, bytes: &[u8]) -> Result<Vec<u8>> {
    match bytes.split_first() {
        Some((0, data)) => Ok(data.to_vec()),
        Some((_, msg)) => Err(TransportError::Remote {
            topic: topic.to_string(),
            message: String::from_utf8_lossy(msg).into_owned(),
        }),
        None => {
            Err(TransportError::Remote { topic: topic.to_string(), message: "empty reply".into() })
        }
    }
}

/// Fetches `path` from `agent` (on `host`): over shared memory when it is this host, else zenoh.
/// Returns the bytes and the route they took.
pub async fn fetch_file(
    bus: &Bus,
    agent: &str,
    host: &HostId,
    path: &Path,
    timeout: Duration,
) -> Result<(Vec<u8>, Route)> {
    let route = Route::for_peer(host);
    Ok((fetch_file_via(bus, route, agent, path, timeout).await?, route))
}

/// Fetches `path` from `agent` by the given route (benchmarks compare the two).
pub async fn fetch_file_via(
    bus: &Bus,
    route: Route,
    agent: &str,
    path: &Path,
    timeout: Duration,
) -> Result<Vec<u8>> {
    let topic = files_topic(agent)?;
    let request = serde_json::to_vec(&FileRequest { path: path.to_owned() })
        .map_err(|e| TransportError::Backend { topic: topic.to_string(), reason: e.to_string() })?;
    match route {
        Route::SharedMemory => {
            let t = topic.clone();
            tokio::task::spawn_blocking(move || -> Result<Vec<u8>> {
                let client = ShmClient::open(&t, request.len())?;
                let response =
                    client.request(request.len(), |b| b.copy_from_slice(&request), timeout)?;
                unframe(&t, &response)
            })
            .await
            .map_err(|e| TransportError::Backend {
                topic: topic.to_string(),
                reason: e.to_string(),
            })?
        }
        Route::Network => unframe(&topic, &bus.request_bytes(&topic, request, timeout).await?),
    }
}

/// [`fetch_file`], then checks the bytes' sha256.
pub async fn fetch_verified(
    bus: &Bus,
    agent: &str,
    host: &HostId,
    path: &Path,
    sha256: &str,
    timeout: Duration,
) -> Result<(Vec<u8>, Route)> {
    use sha2::{Digest, Sha256};
    let (bytes, route) = fetch_file(bus, agent, host, path, timeout).await?;
    let actual = crate::fs::hex(&Sha256::digest(&bytes));
    if actual != sha256 {
        return Err(TransportError::Decode {
            topic: path.display().to_string(),
            reason: format!(
                "sha256 {actual}, but {sha256} was announced: the bytes were corrupted or changed"
            ),
        });
    }
    Ok((bytes, route))
}
/// The manifest file of a checkpoint folder: JSON whose `files` maps each file to its sha256.
pub const CHECKPOINT_MANIFEST: &str = "manifest.json";

/// A checkpoint fetched and verified into a folder of the consumer's own.
#[derive(Clone, Debug)]
pub struct FetchedCheckpoint {
    /// The folder written (`step-NNNNNNNNN` under the requested parent).
    pub dir: PathBuf,
    /// The training step.
    pub step: u64,
    /// How the bytes came.
    pub route: Route,
    /// (file, bytes, sha256), the manifest first.
    pub files: Vec<(String, usize, String)>,
}

/// Asks the coordinator where task `task_id`'s latest checkpoint is, retrying for up to `patience`
/// while it has none (or the coordinator does not answer).
pub async fn locate_checkpoint(
    bus: &Bus,
    task_id: u64,
    patience: Duration,
) -> Result<crate::runtime::CheckpointLocation> {
    use crate::runtime::{CHECKPOINT, CheckpointLocation, topic};
    let deadline = std::time::Instant::now() + patience;
    loop {
        let answer = bus
            .request::<_, Option<CheckpointLocation>>(
                &topic(CHECKPOINT),
                &task_id,
                Duration::from_secs(2),
            )
            .await;
        let problem = match answer {
            Ok(Some(location)) => return Ok(location),
            Ok(None) => TransportError::Remote {
                topic: CHECKPOINT.into(),
                message: format!("task {task_id} has no checkpoint yet"),
            },
            Err(e) => e,
        };
        if std::time::Instant::now() >= deadline {
            return Err(problem);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Fetches the checkpoint at `loc` from the agent that wrote it (iceoryx2 on the same host, zenoh
/// otherwise): the manifest, checked against the announced sha256, then every file it lists,
/// each checked against the manifest. The checkpoint is written under `parent` with a temporary
/// name and renamed into place, so a reader never sees half of it.
pub async fn fetch_checkpoint(
    bus: &Bus,
    loc: &crate::runtime::CheckpointLocation,
    parent: &Path,
    timeout: Duration,
) -> Result<FetchedCheckpoint> {
    let io = |path: &Path, e: std::io::Error| TransportError::Backend {
        topic: path.display().to_string(),
        reason: e.to_string(),
    };
    let manifest_path = loc.dir.join(CHECKPOINT_MANIFEST);
    let (bytes, route) =
        fetch_verified(bus, &loc.agent, &loc.host, &manifest_path, &loc.manifest_sha256, timeout)
            .await?;
    #[derive(Deserialize)]
    struct Listing {
        files: std::collections::BTreeMap<String, String>,
    }
    let listing: Listing = serde_json::from_slice(&bytes).map_err(|e| TransportError::Decode {
        topic: manifest_path.display().to_string(),
        reason: format!("not a checkpoint manifest: {e}"),
    })?;
    let name = format!("step-{:09}", loc.step);
    let staging = crate::fs::Staging::new(parent.join(format!(".{name}.tmp")));
    let tmp = staging.path();
    std::fs::create_dir_all(tmp).map_err(|e| io(tmp, e))?;
    std::fs::write(tmp.join(CHECKPOINT_MANIFEST), &bytes).map_err(|e| io(tmp, e))?;
    let mut files =
        vec![(CHECKPOINT_MANIFEST.to_owned(), bytes.len(), loc.manifest_sha256.clone())];
    for (file, sha) in &listing.files {
        if file.contains('/') || file.starts_with('.') {
            return Err(TransportError::Decode {
                topic: manifest_path.display().to_string(),
                reason: format!("the manifest lists `{file}`, which is not a plain file name"),
            });
        }
        let (data, _) =
            fetch_verified(bus, &loc.agent, &loc.host, &loc.dir.join(file), sha, timeout).await?;
        std::fs::write(tmp.join(file), &data).map_err(|e| io(tmp, e))?;
        files.push((file.clone(), data.len(), sha.clone()));
    }
    let dir = parent.join(&name);
    let _ = std::fs::remove_dir_all(&dir);
    staging.commit(&dir).map_err(|e| io(&dir, e))?;
    Ok(FetchedCheckpoint { dir, step: loc.step, route, files })
}
