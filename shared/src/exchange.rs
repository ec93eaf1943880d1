//! Artifact bytes between agents (checkpoints, above all): each agent serves the files of the
//! task folders it worked on, on `hdmi/files/<agent>`, over both backends at once:
//!
//! - iceoryx2 ([`shm`](crate::transport::shm)) for consumers on the same host: the file is read
//!   from disk straight into the loaned shared-memory response;
//! - a zenoh queryable for consumers elsewhere, in pieces of at most [`CHUNK`] bytes and
//!   [`CONCURRENT_READS`] requests at once, so that serving never holds a whole large file.
//!
//! A consumer picks the route by the producer's [`HostId`] ([`Route::for_peer`]) and checks every
//! file's sha256 against what the producer announced before using it.
//!
//! A request names the file and proves that its sender holds the ticket the coordinator issued
//! for its task's folder ([`crate::auth::TicketProof`]; the ticket itself never crosses the wire,
//! so a process that answers the same topic cannot reuse it): an agent hands out a file only from
//! the folder of a task it ran, only against a ticket for that folder made with its current
//! session, and each proof once.
//!
//! Replies start with one status byte: 0 and the file's bytes, or 1 and an error message.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::auth::{AgentSession, Identity, TicketProof};
use crate::transport::shm::{Reply, ShmClient, ShmServer};
use crate::transport::{Bus, HostId, Result, Route, Service, Topic, TransportError, unframe};

/// Parent topic of the file services.
pub const FILES: &str = "hdmi/files";

/// The file service topic of `agent`.
pub fn files_topic(agent: &str) -> Result<Topic> {
    Topic::new(FILES)?.join(agent)
}

/// A file request: what it asks (JSON text, the exact bytes its proof covers) and the proof.
#[derive(Serialize, Deserialize)]
struct FileRequest {
    ask: String,
    #[serde(default)]
    proof: TicketProof,
}

/// What a file request asks for.
#[derive(Serialize, Deserialize)]
struct FileAsk {
    path: PathBuf,
    /// Where the piece asked for starts (zenoh replies carry at most [`CHUNK`] bytes).
    #[serde(default)]
    offset: u64,
}

impl FileRequest {
    /// `ask`, proven with `ticket` for `topic`.
    fn encode(topic: &Topic, ticket: &str, ask: &FileAsk) -> Vec<u8> {
        let ask = serde_json::to_string(ask).unwrap_or_default();
        let proof = TicketProof::new(ticket, topic, ask.as_bytes());
        serde_json::to_vec(&Self { ask, proof }).unwrap_or_default()
    }
}

/// The most bytes of a file one zenoh reply carries: a consumer asks piece by piece, so that
/// serving a large file never holds more than this in memory per request.
pub const CHUNK: usize = 8 << 20;

/// File requests one agent serves over zenoh at once; more wait their turn (at most
/// `CONCURRENT_READS` × [`CHUNK`] bytes in flight).
pub const CONCURRENT_READS: usize = 4;

/// Reads the piece of `path` at `offset`: the file's length, then at most [`CHUNK`] bytes.
fn read_piece(path: &Path, offset: u64) -> std::io::Result<(u64, Vec<u8>)> {
    use std::io::{Seek, SeekFrom};
    let mut file = std::fs::File::open(path)?;
    let len = file.metadata()?.len();
    file.seek(SeekFrom::Start(offset.min(len)))?;
    let want = (len.saturating_sub(offset) as usize).min(CHUNK);
    let mut piece = vec![0u8; want];
    file.read_exact(&mut piece)?;
    Ok((len, piece))
}

/// The folders an agent serves, and the session that checks tickets.
#[derive(Clone)]
pub struct Served {
    dirs: Arc<Mutex<Vec<PathBuf>>>,
    session: Arc<AgentSession>,
    topic: Topic,
}

impl Served {
    /// Serves the files under `dir` from now on.
    pub fn allow(&self, dir: &Path) {
        let mut v = self.dirs.lock().unwrap_or_else(|p| p.into_inner());
        if !v.iter().any(|d| d == dir) {
            v.push(dir.to_owned());
        }
    }

    /// What `request` asks for, if this agent serves it to this sender.
    fn check(&self, request: &[u8]) -> std::result::Result<FileAsk, String> {
        let malformed = |e: serde_json::Error| format!("malformed request: {e}");
        let req: FileRequest = serde_json::from_slice(request).map_err(malformed)?;
        let ask: FileAsk = serde_json::from_str(&req.ask).map_err(malformed)?;
        let path = &ask.path;
        let clean = path
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::RootDir));
        let v = self.dirs.lock().unwrap_or_else(|p| p.into_inner());
        let folder = v.iter().find(|d| clean && path.is_absolute() && path.starts_with(d));
        let Some(folder) = folder else {
            return Err(format!("{} is not in a task folder this agent serves", path.display()));
        };
        self.session.admits_files(folder, &self.topic, req.ask.as_bytes(), &req.proof).map_err(
            |why| {
                format!("{}: {why} (ask the coordinator where the checkpoint is)", path.display())
            },
        )?;
        Ok(ask)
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

/// Serves this agent's task folders, against tickets of `session`.
pub async fn serve_files(bus: &Bus, session: Arc<AgentSession>) -> Result<FileServer> {
    let topic = files_topic(session.agent())?;
    let served = Served { dirs: Arc::default(), session, topic: topic.clone() };
    let s = served.clone();
    let reads = Arc::new(tokio::sync::Semaphore::new(CONCURRENT_READS));
    let zenoh = bus
        .create_bytes_service(&topic, move |bytes| {
            let (s, reads) = (s.clone(), reads.clone());
            async move {
                let _turn = reads.acquire_owned().await.map_err(|e| e.to_string())?;
                Ok(tokio::task::spawn_blocking(move || {
                    match s.check(&bytes).and_then(|ask| {
                        read_piece(&ask.path, ask.offset)
                            .map_err(|e| format!("{}: {e}", ask.path.display()))
                    }) {
                        Ok((len, piece)) => {
                            let mut v = Vec::with_capacity(piece.len() + 9);
                            v.push(0);
                            v.extend_from_slice(&len.to_le_bytes());
                            v.extend_from_slice(&piece);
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
        let opened = s.check(req).and_then(|ask| {
            std::fs::File::open(&ask.path)
                .and_then(|f| f.metadata().map(|m| (f, m.len() as usize)))
                .map_err(|e| format!("{}: {e}", ask.path.display()))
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

/// Where a file is: the agent that serves it, its host, and the ticket for its folder.
#[derive(Clone, Copy)]
pub struct FileSource<'a> {
    /// The serving agent.
    pub agent: &'a str,
    /// Its host.
    pub host: &'a HostId,
    /// The coordinator's ticket for the folder.
    pub ticket: &'a str,
}

/// Fetches `path` from `source`: over shared memory when it is this host, else zenoh. Returns
/// the bytes and the route they took.
pub async fn fetch_file(
    bus: &Bus,
    source: FileSource<'_>,
    path: &Path,
    timeout: Duration,
) -> Result<(Vec<u8>, Route)> {
    let route = Route::for_peer(source.host);
    Ok((fetch_file_via(bus, route, source, path, timeout).await?, route))
}

/// Fetches `path` from `source` by the given route (benchmarks compare the two).
pub async fn fetch_file_via(
    bus: &Bus,
    route: Route,
    source: FileSource<'_>,
    path: &Path,
    timeout: Duration,
) -> Result<Vec<u8>> {
    let topic = files_topic(source.agent)?;
    // A fresh proof for every piece: the agent takes each proof once.
    let ask = |offset: u64| {
        FileRequest::encode(&topic, source.ticket, &FileAsk { path: path.to_owned(), offset })
    };
    let request = ask(0);
    match route {
        Route::SharedMemory => {
            let t = topic.clone();
            tokio::task::spawn_blocking(move || -> Result<Vec<u8>> {
                let client = ShmClient::open(&t, request.len())?;
                let response =
                    client.request(request.len(), |b| b.copy_from_slice(&request), timeout)?;
                unframe(&t, &response).map(<[u8]>::to_vec)
            })
            .await
            .map_err(|e| TransportError::Backend {
                topic: topic.to_string(),
                reason: e.to_string(),
            })?
        }
        Route::Network => {
            // Piece by piece: each reply is the file's length and the next piece.
            let mut data = Vec::new();
            loop {
                let reply = bus.request_bytes(&topic, ask(data.len() as u64), timeout).await?;
                let framed = unframe(&topic, &reply)?;
                let short = || TransportError::Decode {
                    topic: topic.to_string(),
                    reason: "a file reply shorter than its header".into(),
                };
                let (len, piece) = framed.split_at_checked(8).ok_or_else(short)?;
                let len = u64::from_le_bytes(len.try_into().map_err(|_| short())?) as usize;
                data.extend_from_slice(piece);
                if data.len() >= len {
                    data.truncate(len);
                    return Ok(data);
                }
                if piece.is_empty() {
                    return Err(TransportError::Decode {
                        topic: topic.to_string(),
                        reason: format!(
                            "{} shrank to {} bytes while being read",
                            path.display(),
                            data.len()
                        ),
                    });
                }
            }
        }
    }
}

/// [`fetch_file`], then checks the bytes' sha256.
pub async fn fetch_verified(
    bus: &Bus,
    source: FileSource<'_>,
    path: &Path,
    sha256: &str,
    timeout: Duration,
) -> Result<(Vec<u8>, Route)> {
    use sha2::{Digest, Sha256};
    let (bytes, route) = fetch_file(bus, source, path, timeout).await?;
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

/// Asks the coordinator, as `identity`, where task `task_id`'s latest checkpoint is, retrying for
/// up to `patience` while it has none (or the coordinator does not answer).
pub async fn locate_checkpoint(
    bus: &Bus,
    identity: &Identity,
    task_id: u64,
    patience: Duration,
) -> Result<crate::runtime::CheckpointLocation> {
    use crate::runtime::{CHECKPOINT, CheckpointLocation, topic};
    let deadline = std::time::Instant::now() + patience;
    loop {
        let answer = identity
            .request::<_, Option<CheckpointLocation>>(
                bus,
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
            // A refusal does not pass with time.
            Err(e @ TransportError::Remote { .. }) if e.to_string().contains("refused") => {
                return Err(e);
            }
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
    let source = FileSource { agent: &loc.agent, host: &loc.host, ticket: &loc.ticket };
    let (bytes, route) =
        fetch_verified(bus, source, &manifest_path, &loc.manifest_sha256, timeout).await?;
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
        let (data, _) = fetch_verified(bus, source, &loc.dir.join(file), sha, timeout).await?;
        std::fs::write(tmp.join(file), &data).map_err(|e| io(tmp, e))?;
        files.push((file.clone(), data.len(), sha.clone()));
    }
    let dir = parent.join(&name);
    let _ = std::fs::remove_dir_all(&dir);
    staging.commit(&dir).map_err(|e| io(&dir, e))?;
    Ok(FetchedCheckpoint { dir, step: loc.step, route, files })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auth::{Audience, Gate, Secret, TicketScope};
    use crate::transport::{BusOptions, Endpoint};

    /// A file of several pieces crosses zenoh whole, only against a ticket of the serving
    /// agent's session, and a file outside its task folders never does.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn files_cross_zenoh_in_pieces_and_only_against_a_ticket() {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let ep = Endpoint::parse(&format!("127.0.0.1:{port}")).unwrap();
        let router =
            Bus::open(&BusOptions { listen: vec![ep.clone()], router: true, ..Default::default() })
                .await
                .unwrap();
        let client =
            Bus::open(&BusOptions { connect: vec![ep], ..Default::default() }).await.unwrap();
        // The serving agent's session, registered with a gate as the coordinator does.
        let key = Secret::random().unwrap();
        let gate = Gate::new(Some(key.clone()), None);
        let session = AgentSession::new("exchange-test-agent", Some(key));
        let register = Topic::new("hdmi/coord/register").unwrap();
        let (sealed, pending) = session.seal_registration(&register, &());
        gate.open::<()>(&register, Audience::Registering, &sealed).unwrap();
        session.establish(pending, gate.register("exchange-test-agent", &sealed).as_deref());
        let server = serve_files(&router, session).await.unwrap();

        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("task-1");
        std::fs::create_dir_all(&folder).unwrap();
        let data: Vec<u8> = (0..2 * CHUNK + 12345).map(|i| (i * 31 % 251) as u8).collect();
        let path = folder.join("weights.bin");
        std::fs::write(&path, &data).unwrap();
        server.served.allow(&folder);
        let ticket = gate.ticket("exchange-test-agent", TicketScope::Files(&folder));
        let host = HostId("another-host/net".into());
        let source = FileSource { agent: "exchange-test-agent", host: &host, ticket: &ticket };
        let timeout = Duration::from_secs(10);
        let mut got = Err(TransportError::NoReply { topic: String::new(), timeout });
        for _ in 0..50 {
            got = fetch_file_via(&client, Route::Network, source, &path, timeout).await;
            if got.is_ok() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(got.unwrap() == data, "the pieces make the file");
        let empty = folder.join("empty");
        std::fs::write(&empty, b"").unwrap();
        assert_eq!(
            fetch_file_via(&client, Route::Network, source, &empty, timeout).await.unwrap(),
            b""
        );
        for (ticket, file, why) in [
            ("", path.clone(), "no valid ticket"),
            (ticket.as_str(), dir.path().join("outside"), "not in a task folder"),
            (ticket.as_str(), folder.join("../task-1/weights.bin"), "not in a task folder"),
        ] {
            let source = FileSource { ticket, ..source };
            let e =
                fetch_file_via(&client, Route::Network, source, &file, timeout).await.unwrap_err();
            assert!(e.to_string().contains(why), "{file:?}: {e}");
        }
        // A request as a process answering this topic beside the agent would hear it: no ticket
        // in it, and its replay is refused.
        let topic = files_topic("exchange-test-agent").unwrap();
        let heard =
            FileRequest::encode(&topic, &ticket, &FileAsk { path: empty.clone(), offset: 0 });
        assert!(!String::from_utf8_lossy(&heard).contains(&ticket));
        let first = client.request_bytes(&topic, heard.clone(), timeout).await.unwrap();
        assert_eq!(unframe(&topic, &first).unwrap().len(), 8, "the empty file's length, no bytes");
        let replayed = client.request_bytes(&topic, heard, timeout).await.unwrap();
        let e = unframe(&topic, &replayed).unwrap_err();
        assert!(e.to_string().contains("seen before (a replay)"), "{e}");
    }
}
