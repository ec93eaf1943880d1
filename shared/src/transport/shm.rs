//! Same-host bulk transport over iceoryx2: request/response on `[u8]` slices in shared memory.
//!
//! The client loans its request slice and writes into it; the server reads it in place, loans
//! the response slice and writes its payload straight into shared memory (a checkpoint file is
//! read from disk into it, a batch of observations is encoded into it); the client reads the
//! response in place. No byte is copied between the processes.
//!
//! iceoryx2 ports are not `Send`: a [`ShmServer`] runs on its own thread, and a [`ShmClient`]
//! lives on the thread that made it.

use std::mem::MaybeUninit;
use std::ops::Deref;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;

use super::{Endpoint, Result, Topic, TransportError};

type Rr = PortFactory<ipc::Service, [u8], (), [u8], ()>;

fn fail(topic: &Topic, what: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Backend { topic: topic.to_string(), reason: format!("iceoryx2 {what}: {e:?}") }
}

/// Removes the shared-memory resources left by processes that died without cleaning up (a
/// SIGKILLed worker's `/dev/shm/iox2_*`); returns how many dead nodes were cleaned.
pub fn remove_stale_resources() -> usize {
    let mut cleaned = 0;
    let config = Config::global_config();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

fn node(topic: &Topic) -> Result<Node<ipc::Service>> {
    set_log_level(LogLevel::Error);
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| fail(topic, "node", e))
}

/// The prefix of this process's service names ([`scope_to`]).
static SCOPE: OnceLock<String> = OnceLock::new();

/// Scopes this process's iceoryx2 services to the coordinator at `coordinator`: each topic's
/// service name starts with the coordinator's port. iceoryx2 names are global to the host, so
/// without it the agents of two coordinators on one host (two `hdmi run`s, whose local agents
/// have the same ids) would open each other's step and file services. Agents connect to their
/// coordinator by one port, however they spell its host. Call it before making any server or
/// client; later calls are ignored.
pub fn scope_to(coordinator: &Endpoint) {
    let _ = SCOPE.set(format!("hdmi-{}/", coordinator.port()));
}

/// The iceoryx2 service name of `topic` in this process's scope.
fn service_name(topic: &Topic) -> String {
    format!("{}{}", SCOPE.get().map_or("", String::as_str), topic.as_str())
}

/// The service of `topic`: a server creates it (or reopens its own after a restart); a client
/// only opens it, so that a client never leaves behind a service no server made.
fn service(node: &Node<ipc::Service>, topic: &Topic, create: bool) -> Result<Rr> {
    let name: ServiceName =
        service_name(topic).as_str().try_into().map_err(|e| fail(topic, "service name", e))?;
    let builder = node
        .service_builder(&name)
        .request_response::<[u8], [u8]>()
        .max_active_requests_per_client(1)
        .max_response_buffer_size(1)
        .max_servers(1)
        .max_clients(8)
        .max_nodes(10);
    if create {
        builder.open_or_create().map_err(|e| fail(topic, "service", e))
    } else {
        builder.open().map_err(|e| fail(topic, "open (is its server running?)", e))
    }
}

/// What a [`ShmServer`] runs on its thread.
pub trait ShmHandler {
    /// Answers one request, read in place.
    fn handle(&mut self, request: &[u8]) -> std::result::Result<Reply, String>;
    /// Called while no request is waiting; returns whether it did other work (requests that
    /// came another way), which keeps the server polling at full speed.
    fn idle(&mut self) -> bool {
        false
    }
}

/// Serves requests on a topic from a dedicated thread until dropped.
pub struct ShmServer {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Fills a loaned response slice.
pub type Writer = Box<dyn FnOnce(&mut [u8]) -> std::result::Result<(), String> + Send>;

/// What a handler answers: the response length, and a writer that fills the loaned slice.
pub struct Reply {
    /// Bytes of the response.
    pub len: usize,
    /// Fills exactly `len` bytes.
    pub write: Writer,
}

impl Reply {
    /// A reply that copies `bytes` (for small control answers).
    pub fn bytes(bytes: Vec<u8>) -> Self {
        Self {
            len: bytes.len(),
            write: Box::new(move |out| {
                out.copy_from_slice(&bytes);
                Ok(())
            }),
        }
    }
}

impl ShmServer {
    /// Creates the service for `topic` and serves it with `handler` (request bytes in place → a
    /// [`Reply`]). A handler error is answered with an empty response and logged.
    pub fn create<F>(topic: &Topic, initial_response_len: usize, handler: F) -> Result<Self>
    where
        F: FnMut(&[u8]) -> std::result::Result<Reply, String> + Send + 'static,
    {
        struct Plain<F>(F);
        impl<F: FnMut(&[u8]) -> std::result::Result<Reply, String>> ShmHandler for Plain<F> {
            fn handle(&mut self, request: &[u8]) -> std::result::Result<Reply, String> {
                (self.0)(request)
            }
        }
        Self::create_with(topic, initial_response_len, move || Plain(handler))
    }

    /// Like [`ShmServer::create`], with a handler made by `make` *on the server thread*: it may
    /// own things that are not `Send` (MuJoCo envs), and its [`ShmHandler::idle`] runs between
    /// requests (to serve other queues from the same thread).
    pub fn create_with<H, M>(topic: &Topic, initial_response_len: usize, make: M) -> Result<Self>
    where
        H: ShmHandler,
        M: FnOnce() -> H + Send + 'static,
    {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let topic = topic.clone();
        let stop_flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name(format!("shm:{}", topic.last()))
            .spawn(move || {
                let setup = || -> Result<_> {
                    let node = node(&topic)?;
                    let service = service(&node, &topic, true)?;
                    let server = service
                        .server_builder()
                        .initial_max_slice_len(initial_response_len.max(1))
                        .allocation_strategy(AllocationStrategy::PowerOfTwo)
                        .create()
                        .map_err(|e| fail(&topic, "server", e))?;
                    Ok((node, service, server))
                };
                let mut handler = make();
                let (_node, _service, server) = match setup() {
                    Ok(s) => {
                        let _ = ready_tx.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                // Spin for a while after each request (the next often follows at once), then
                // poll every 50 µs; once idle for 100 ms, every millisecond, so that an idle
                // server costs next to no CPU (at 50 µs it kept a fifth of a core busy).
                let mut last = Instant::now();
                while !stop_flag.load(Ordering::Relaxed) {
                    let request = match server.receive() {
                        Ok(Some(r)) => r,
                        Ok(None) => {
                            if handler.idle() {
                                last = Instant::now();
                            }
                            let idle = last.elapsed();
                            if idle < Duration::from_millis(2) {
                                std::thread::yield_now();
                            } else if idle < Duration::from_millis(100) {
                                std::thread::sleep(Duration::from_micros(50));
                            } else {
                                std::thread::sleep(Duration::from_millis(1));
                            }
                            continue;
                        }
                        Err(e) => {
                            tracing::warn!("`{topic}`: receive failed: {e:?}");
                            std::thread::sleep(Duration::from_millis(10));
                            continue;
                        }
                    };
                    last = Instant::now();
                    let reply = handler.handle(request.payload()).unwrap_or_else(|e| {
                        tracing::warn!("`{topic}`: {e}");
                        Reply::bytes(Vec::new())
                    });
                    let sent = request
                        .loan_slice_uninit(reply.len)
                        .map_err(|e| format!("loan of {} bytes: {e:?}", reply.len))
                        .and_then(|mut slice| {
                            let out = uninit_bytes(slice.payload_mut());
                            (reply.write)(out)?;
                            // SAFETY: `write` filled every byte of the slice.
                            let slice = unsafe { slice.assume_init() };
                            slice.send().map(|_| ()).map_err(|e| format!("send: {e:?}"))
                        });
                    if let Err(e) = sent {
                        tracing::warn!("`{topic}`: reply not sent: {e}");
                    }
                }
            })
            .map_err(|e| TransportError::Backend {
                topic: "shm".into(),
                reason: format!("cannot start the server thread: {e}"),
            })?;
        ready_rx.recv().unwrap_or_else(|_| {
            Err(TransportError::Backend {
                topic: "shm".into(),
                reason: "server thread died".into(),
            })
        })?;
        Ok(Self { stop, thread: Some(thread) })
    }
}

impl Drop for ShmServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Treats a loaned, uninitialised byte slice as writable bytes (every caller fills all of it
/// before `assume_init`; u8 has no invalid bit patterns).
fn uninit_bytes(slice: &mut [MaybeUninit<u8>]) -> &mut [u8] {
    // SAFETY: MaybeUninit<u8> and u8 share layout; the bytes are only written before being read.
    unsafe { std::slice::from_raw_parts_mut(slice.as_mut_ptr().cast::<u8>(), slice.len()) }
}

/// A client of one [`ShmServer`] topic (not `Send`: use it on the thread that opened it).
pub struct ShmClient {
    topic: Topic,
    _node: Node<ipc::Service>,
    _service: Rr,
    client: iceoryx2::port::client::Client<ipc::Service, [u8], (), [u8], ()>,
}

/// A response, read in place from shared memory.
pub struct ShmResponse {
    inner: iceoryx2::response::Response<ipc::Service, [u8], ()>,
}

impl Deref for ShmResponse {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        self.inner.payload()
    }
}

impl ShmClient {
    /// Opens the service of `topic`; fails if no server has created it.
    pub fn open(topic: &Topic, initial_request_len: usize) -> Result<Self> {
        let node = node(topic)?;
        let service = service(&node, topic, false)?;
        let client = service
            .client_builder()
            .initial_max_slice_len(initial_request_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| fail(topic, "client", e))?;
        Ok(Self { topic: topic.clone(), _node: node, _service: service, client })
    }

    /// Sends a request of `len` bytes filled by `write` in shared memory, and waits for the
    /// response.
    pub fn request(
        &self,
        len: usize,
        write: impl FnOnce(&mut [u8]),
        timeout: Duration,
    ) -> Result<ShmResponse> {
        let mut slice =
            self.client.loan_slice_uninit(len).map_err(|e| fail(&self.topic, "loan", e))?;
        write(uninit_bytes(slice.payload_mut()));
        // SAFETY: `write` filled the slice.
        let request = unsafe { slice.assume_init() };
        let pending = request.send().map_err(|e| fail(&self.topic, "send", e))?;
        let start = Instant::now();
        loop {
            if let Some(inner) = pending.receive().map_err(|e| fail(&self.topic, "receive", e))? {
                return Ok(ShmResponse { inner });
            }
            if start.elapsed() > timeout {
                return Err(TransportError::NoReply { topic: self.topic.to_string(), timeout });
            }
            std::hint::spin_loop();
            if start.elapsed() > Duration::from_millis(1) {
                std::thread::sleep(Duration::from_micros(20));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_and_large_responses_cross_shared_memory() {
        let topic = Topic::new(format!("hdmi/test/shm-{}", std::process::id())).unwrap();
        let _server = ShmServer::create(&topic, 16, |req| {
            let n = u32::from_le_bytes(req[..4].try_into().map_err(|_| "short request")?) as usize;
            Ok(Reply {
                len: n,
                write: Box::new(move |out| {
                    for (i, b) in out.iter_mut().enumerate() {
                        *b = (i % 251) as u8;
                    }
                    Ok(())
                }),
            })
        })
        .unwrap();
        let client = ShmClient::open(&topic, 4).unwrap();
        let e =
            ShmClient::open(&Topic::new("hdmi/test/nobody-serves-this").unwrap(), 4).err().unwrap();
        assert!(e.to_string().contains("is its server running?"), "{e}");
        for n in [3usize, 5000, 3 << 20] {
            let r = client
                .request(
                    4,
                    |b| b.copy_from_slice(&(n as u32).to_le_bytes()),
                    Duration::from_secs(5),
                )
                .unwrap();
            assert_eq!(r.len(), n);
            assert!(r.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
        }
    }
}
