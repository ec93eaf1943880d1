//! The one transport API every hdmi process uses (DESIGN.md §2): publish/subscribe and
//! request/reply on validated [`Topic`]s, liveliness, and bulk arrays.
//!
//! - [`Bus`] is a zenoh session with explicit TCP or TLS endpoints and scouting off (never multicast),
//!   optionally with user/password authentication ([`LinkSecurity`]):
//!   control messages (serde, JSON-encoded), events, liveliness tokens, and bulk bytes across hosts.
//! - [`shm`] is the iceoryx2 side: zero-copy slices between processes of one host, for bulk
//!   payloads (checkpoints, observation/action batches). [`Route::for_peer`] picks it when the
//!   peer's [`HostId`] is ours.
//! - [`bulk`]: arrays as raw little-endian buffers behind a small header (dtype, shape).
//!
//! Callers never see zenoh or iceoryx2 types: errors are [`TransportError`]s naming the topic.
//! Verbs follow iceoryx2's: `create_*` makes a thing others reach (a service, a token),
//! `open_*`/`request` reaches one.

pub mod bulk;
pub mod shm;

use std::fmt;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use serde::de::DeserializeOwned;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

/// Transport failures; each names the topic or endpoint at fault.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// A topic or endpoint string is malformed.
    #[error("invalid {what} `{value}`: {reason}")]
    Invalid {
        /// "topic", "endpoint", "security file"…
        what: &'static str,
        /// The string.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The zenoh session could not open (endpoint in use, unreachable…).
    #[error("cannot open the zenoh session ({endpoints}): {reason}")]
    Open {
        /// The endpoints asked for.
        endpoints: String,
        /// zenoh's message.
        reason: String,
    },
    /// A request got no reply in time: no peer serves the topic, or it died.
    #[error("no reply on `{topic}` within {timeout:?} (is the peer running?)")]
    NoReply {
        /// The topic.
        topic: String,
        /// How long we waited.
        timeout: Duration,
    },
    /// The peer replied with an error.
    #[error("`{topic}`: {message}")]
    Remote {
        /// The topic.
        topic: String,
        /// The peer's message.
        message: String,
    },
    /// A message did not decode as the type expected.
    #[error("`{topic}`: malformed message: {reason}")]
    Decode {
        /// The topic.
        topic: String,
        /// The decoder's message.
        reason: String,
    },
    /// zenoh or iceoryx2 failed on an operation.
    #[error("`{topic}`: {reason}")]
    Backend {
        /// The topic.
        topic: String,
        /// The library's message.
        reason: String,
    },
}

/// Transport results.
pub type Result<T> = std::result::Result<T, TransportError>;

/// A reply's payload after its status byte (0: ok), or the error message a non-zero status
/// carries (the framing of the file exchange's and the sim step service's replies).
pub(crate) fn unframe<'a>(topic: &Topic, reply: &'a [u8]) -> Result<&'a [u8]> {
    let remote = |message: String| TransportError::Remote { topic: topic.to_string(), message };
    match reply.split_first() {
        Some((0, payload)) => Ok(payload),
        Some((_, message)) => Err(remote(String::from_utf8_lossy(message).into_owned())),
        None => Err(remote("empty reply".into())),
    }
}

fn backend(topic: &impl fmt::Display, e: impl fmt::Display) -> TransportError {
    TransportError::Backend { topic: topic.to_string(), reason: e.to_string() }
}

/// A validated topic: `/`-separated segments of ASCII letters, digits, `_`, `-` and `.`; no empty
/// segment, no wildcard. Patterns for subscriptions end in `/*` or `/**` ([`Topic::pattern`]).
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Topic(String);

impl Topic {
    /// Validates `name`.
    pub fn new(name: impl Into<String>) -> Result<Self> {
        let name = name.into();
        let bad = |reason: &str| TransportError::Invalid {
            what: "topic",
            value: name.clone(),
            reason: reason.to_owned(),
        };
        if name.is_empty() {
            return Err(bad("empty"));
        }
        for seg in name.split('/') {
            if seg.is_empty() {
                return Err(bad("empty segment (leading, trailing or double `/`)"));
            }
            if let Some(c) =
                seg.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')))
            {
                return Err(bad(&format!("character `{c}` (allowed: letters, digits, _ - .)")));
            }
        }
        Ok(Self(name))
    }

    /// This topic with one more segment, validated.
    pub fn join(&self, segment: impl fmt::Display) -> Result<Self> {
        Self::new(format!("{}/{segment}", self.0))
    }

    /// The subscription pattern for every topic one level below this one.
    pub fn children(&self) -> String {
        format!("{}/*", self.0)
    }

    /// The last segment.
    pub fn last(&self) -> &str {
        self.0.rsplit('/').next().unwrap_or(&self.0)
    }

    /// The topic as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A zenoh endpoint: `tcp/HOST:PORT`, or `tls/HOST:PORT` for a TLS link (cluster profiles; the
/// session then needs the certificates of a [`LinkSecurity`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Endpoint(String);

impl Endpoint {
    /// Validates `s` (`tcp/127.0.0.1:7447`, `tcp/[::1]:7447`, `tls/node12:7447`); a bare
    /// `HOST:PORT` gets the `tcp/` prefix.
    pub fn parse(s: &str) -> Result<Self> {
        let full = if s.contains('/') { s.to_owned() } else { format!("tcp/{s}") };
        let bad = |reason: &str| TransportError::Invalid {
            what: "endpoint",
            value: s.to_owned(),
            reason: reason.to_owned(),
        };
        let rest = full
            .strip_prefix("tcp/")
            .or_else(|| full.strip_prefix("tls/"))
            .ok_or_else(|| bad("only tcp/ and tls/ endpoints"))?;
        let (host, port) = rest.rsplit_once(':').ok_or_else(|| bad("expected HOST:PORT"))?;
        if host.is_empty() {
            return Err(bad("empty host"));
        }
        port.parse::<u16>().map_err(|_| bad("the port is not a number 0-65535"))?;
        Ok(Self(full))
    }

    /// The endpoint string zenoh takes.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The port.
    pub fn port(&self) -> u16 {
        // `parse` checked that the text ends in `:PORT`.
        self.0.rsplit_once(':').and_then(|(_, p)| p.parse().ok()).unwrap_or(0)
    }

    /// Whether the link is TLS.
    pub fn is_tls(&self) -> bool {
        self.0.starts_with("tls/")
    }

    /// Whether the host is this machine's loopback (`localhost`, `127.x.y.z`, `[::1]`): only
    /// processes of this host can reach it.
    pub fn is_loopback(&self) -> bool {
        let host = self.0[4..].rsplit_once(':').map_or("", |(h, _)| h);
        let host = host.trim_start_matches('[').trim_end_matches(']');
        host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
    }
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The identity of a host: processes with equal ids share `/dev/shm` and use [`shm`]. It is
/// `/etc/machine-id` (or the hostname) plus the network namespace, so two namespaces of one
/// machine count as two hosts, as they cannot reach each other's loopback.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, serde::Deserialize)]
pub struct HostId(pub String);

impl HostId {
    /// This process's host.
    pub fn current() -> Self {
        let machine = std::fs::read_to_string("/etc/machine-id")
            .ok()
            .map(|s| s.trim().to_owned())
            .filter(|s| !s.is_empty())
            .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
            .map(|s| s.trim().to_owned())
            .unwrap_or_else(|| "unknown".into());
        let netns = std::fs::read_link("/proc/self/ns/net")
            .map(|p| p.to_string_lossy().into_owned())
            .unwrap_or_default();
        Self(format!("{machine}/{netns}"))
    }
}

/// How bulk bytes reach a peer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    /// iceoryx2 shared memory (same host).
    SharedMemory,
    /// zenoh over TCP (any host).
    Network,
}

impl Route {
    /// Shared memory when `peer` is this host, else the network.
    pub fn for_peer(peer: &HostId) -> Self {
        if *peer == HostId::current() { Self::SharedMemory } else { Self::Network }
    }
}

/// How a session proves who it is and checks its peers (DESIGN.md §2, security): TLS links
/// and zenoh's user/password authentication. All paths are PEM or text files read by zenoh at
/// open; [`LinkSecurity::check`] names a missing one first.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LinkSecurity {
    /// The CA certificate that signed the router's certificate (a client of `tls/` endpoints).
    pub tls_ca: Option<PathBuf>,
    /// The certificate and private key a `tls/` listener presents (the coordinator).
    pub tls_identity: Option<(PathBuf, PathBuf)>,
    /// The user name and the file holding the password this session presents.
    pub credentials: Option<(String, PathBuf)>,
    /// `user:password` lines, one per user, that a router accepts; with it set, sessions
    /// without valid credentials are refused.
    pub users_file: Option<PathBuf>,
}

/// The user names of a `user:password` users file.
pub fn users_in(file: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(file).map_err(|e| TransportError::Invalid {
        what: "users file",
        value: file.display().to_string(),
        reason: e.to_string(),
    })?;
    Ok(text.lines().filter_map(|l| l.split_once(':').map(|(u, _)| u.to_owned())).collect())
}

impl LinkSecurity {
    /// Checks that what `opts` needs is given and every named file is readable.
    pub fn check(&self, opts: &BusOptions) -> Result<()> {
        let missing = |e: &Endpoint, what: &str| TransportError::Invalid {
            what: "endpoint",
            value: e.to_string(),
            reason: format!("a TLS endpoint needs {what}"),
        };
        if let Some(e) = opts.listen.iter().find(|e| e.is_tls())
            && self.tls_identity.is_none()
        {
            return Err(missing(
                e,
                "a certificate and key to listen with (--zenoh-cert, --zenoh-key)",
            ));
        }
        if let Some(e) = opts.connect.iter().find(|e| e.is_tls())
            && self.tls_ca.is_none()
        {
            return Err(missing(
                e,
                "the CA certificate that signed the coordinator's (--zenoh-ca)",
            ));
        }
        let files = self
            .tls_ca
            .iter()
            .chain(self.users_file.iter())
            .chain(self.tls_identity.iter().flat_map(|(c, k)| [c, k]));
        for f in files.chain(self.credentials.iter().map(|(_, p)| p)) {
            std::fs::metadata(f).map_err(|e| TransportError::Invalid {
                what: "security file",
                value: f.display().to_string(),
                reason: e.to_string(),
            })?;
        }
        Ok(())
    }

    /// The zenoh config entries (key, JSON5 value).
    fn entries(&self) -> Result<Vec<(&'static str, String)>> {
        let path = |p: &PathBuf| serde_json::to_string(&p.to_string_lossy()).unwrap_or_default();
        let mut out = Vec::new();
        if let Some(ca) = &self.tls_ca {
            out.push(("transport/link/tls/root_ca_certificate", path(ca)));
        }
        if let Some((cert, key)) = &self.tls_identity {
            out.push(("transport/link/tls/listen_certificate", path(cert)));
            out.push(("transport/link/tls/listen_private_key", path(key)));
        }
        if let Some((user, file)) = &self.credentials {
            let password = std::fs::read_to_string(file).map_err(|e| TransportError::Invalid {
                what: "password file",
                value: file.display().to_string(),
                reason: e.to_string(),
            })?;
            let password = password.trim_end_matches(['\n', '\r']);
            if user.is_empty() || password.is_empty() {
                return Err(TransportError::Invalid {
                    what: "credentials",
                    value: format!("{user} ({})", file.display()),
                    reason: "the user and the password must not be empty".into(),
                });
            }
            let json = |v: &str| serde_json::to_string(v).unwrap_or_default();
            out.push(("transport/auth/usrpwd/user", json(user)));
            out.push(("transport/auth/usrpwd/password", json(password)));
        }
        if let Some(users) = &self.users_file {
            out.push(("transport/auth/usrpwd/dictionary_file", path(users)));
        }
        Ok(out)
    }
}

/// The default [`BusOptions::lease`]: 10 s. At 3 s, a 2-core laptop that stalled for 4 s
/// (linking a large binary beside a training run) had the coordinator declare its live agents
/// dead three times over and fail their task.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(10);

/// How a [`Bus`] joins the mesh. (The derived default has `patience: None`: wait forever.)
#[derive(Clone, Debug, Default)]
pub struct BusOptions {
    /// Endpoints to listen on (the coordinator's; workers usually listen on none).
    pub listen: Vec<Endpoint>,
    /// Endpoints to connect to (retried forever in the background when down).
    pub connect: Vec<Endpoint>,
    /// How long a silent peer is kept before its liveliness tokens vanish (default
    /// [`DEFAULT_LEASE`]). A peer that exits or is killed closes its links, and its tokens vanish
    /// at once whatever the lease; the lease only bounds how long a frozen or cut-off peer counts
    /// as alive.
    pub lease: Option<Duration>,
    /// Run as a zenoh router (the coordinator), which forwards between the sessions connected to
    /// it; otherwise the session is a zenoh client of the routers it connects to (agents, CLI), so
    /// agents on different hosts reach each other through the coordinator.
    pub router: bool,
    /// How long a client waits for its router to be reachable at open (`None`: forever, as
    /// agents started before their coordinator do).
    pub patience: Option<Duration>,
    /// TLS and authentication.
    pub security: LinkSecurity,
    /// For a router: what the sessions connected to it may do, enforced by zenoh's access
    /// control. `None`: anything.
    pub rights: Option<PeerRights>,
}

/// What the sessions connected to a router may do (zenoh's access control; a message that
/// breaks a rule is dropped).
#[derive(Clone, Debug, Default)]
pub struct PeerRights {
    /// The key expressions under which any session may serve requests (declare queryables):
    /// nobody can stand in for the router's own services elsewhere.
    pub served_by_peers: Vec<String>,
    /// Users (of the router's users file) who log in as clients: they serve nothing, declare no
    /// liveliness token, and do not query `agents_only`.
    pub clients: Vec<String>,
    /// With `clients`, the file's other users (agents). zenoh takes a message a session's
    /// subjects allow under any one of them, so clients and agents are disjoint subjects.
    pub agents: Vec<String>,
    /// The key expressions clients may not query.
    pub agents_only: Vec<String>,
}

impl BusOptions {
    /// A client of the coordinator at `endpoint`, waiting for it at most `patience`.
    pub fn client(endpoint: Endpoint, security: LinkSecurity, patience: Option<Duration>) -> Self {
        Self { connect: vec![endpoint], patience, security, ..Default::default() }
    }
}

/// A zenoh session set up the hdmi way. Cheap to clone.
#[derive(Clone)]
pub struct Bus {
    session: zenoh::Session,
}

impl Bus {
    /// Opens a session (client, or router when asked): explicit endpoints, multicast and gossip
    /// scouting off.
    pub async fn open(opts: &BusOptions) -> Result<Self> {
        // zenoh reports a refused log-in or certificate as "unable to connect": say what to check.
        let secured =
            opts.security != LinkSecurity::default() || opts.connect.iter().any(Endpoint::is_tls);
        let endpoints = || {
            format!(
                "listen {:?}, connect {:?}{}",
                opts.listen.iter().map(Endpoint::as_str).collect::<Vec<_>>(),
                opts.connect.iter().map(Endpoint::as_str).collect::<Vec<_>>(),
                if secured && !opts.connect.is_empty() {
                    "; if the coordinator is up, it refused the CA certificate or the user/password"
                } else {
                    ""
                }
            )
        };
        let open_err = |e: zenoh::Error| TransportError::Open {
            endpoints: endpoints(),
            reason: e.to_string(),
        };
        opts.security.check(opts)?;
        let mut config = zenoh::Config::default();
        let list = |v: &[Endpoint]| {
            serde_json::to_string(&v.iter().map(Endpoint::as_str).collect::<Vec<_>>())
                .unwrap_or_else(|_| "[]".into())
        };
        let lease = opts.lease.unwrap_or(DEFAULT_LEASE).as_millis().max(500);
        for (key, value) in [
            ("mode", if opts.router { "\"router\"" } else { "\"client\"" }.to_owned()),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
            ("listen/endpoints", list(&opts.listen)),
            ("connect/endpoints", list(&opts.connect)),
            // Open returns at once; connecting (and reconnecting to a restarted peer) goes on in
            // the background.
            ("connect/timeout_ms", "0".into()),
            ("connect/exit_on_failure", "false".into()),
            ("transport/link/tx/lease", lease.to_string()),
            ("transport/link/tx/keep_alive", "4".into()),
            ("adminspace/enabled", "false".into()),
        ]
        .into_iter()
        .chain(opts.security.entries()?)
        .chain(opts.rights.as_ref().map(|rights| ("access_control", access_control(rights))))
        {
            config.insert_json5(key, &value).map_err(open_err)?;
        }
        // A client cannot open before its router listens: retry until it does.
        let patience = if opts.router { Some(Duration::ZERO) } else { opts.patience };
        let deadline = patience.map(|p| std::time::Instant::now() + p);
        let mut warned = false;
        loop {
            match zenoh::open(config.clone()).await {
                Ok(session) => return Ok(Self { session }),
                Err(e) if deadline.is_some_and(|d| std::time::Instant::now() >= d) => {
                    return Err(open_err(e));
                }
                Err(e) => {
                    if !warned {
                        tracing::warn!("waiting for {}: {e}", endpoints());
                        warned = true;
                    }
                    tokio::time::sleep(Duration::from_millis(300)).await;
                }
            }
        }
    }

    /// Publishes `msg` on `topic`, blocking on congestion rather than dropping.
    pub async fn publish<T: Serialize>(&self, topic: &Topic, msg: &T) -> Result<()> {
        let bytes = serde_json::to_vec(msg).map_err(|e| backend(topic, e))?;
        self.put_bytes(topic, bytes).await
    }

    /// Publishes raw bytes (bulk payloads across hosts).
    pub async fn put_bytes(&self, topic: &Topic, bytes: Vec<u8>) -> Result<()> {
        count(&SENT, bytes.len());
        self.session
            .put(topic.as_str(), bytes)
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| backend(topic, e))
    }

    /// Subscribes to `pattern` (a topic, or [`Topic::children`]): messages arrive decoded, with
    /// the topic they came on; undecodable ones are reported as errors, not dropped silently.
    pub async fn open_subscriber<T: DeserializeOwned + Send + 'static>(
        &self,
        pattern: &str,
    ) -> Result<Subscription<T>> {
        let subscriber = self
            .session
            .declare_subscriber(pattern.to_owned())
            .await
            .map_err(|e| backend(&pattern, e))?;
        Ok(Subscription { inner: subscriber, _marker: std::marker::PhantomData })
    }

    /// Sends `request` to the one service on `topic` and decodes its reply.
    pub async fn request<Q: Serialize, R: DeserializeOwned>(
        &self,
        topic: &Topic,
        request: &Q,
        timeout: Duration,
    ) -> Result<R> {
        let bytes = self
            .request_bytes(
                topic,
                serde_json::to_vec(request).map_err(|e| backend(topic, e))?,
                timeout,
            )
            .await?;
        serde_json::from_slice(&bytes)
            .map_err(|e| TransportError::Decode { topic: topic.to_string(), reason: e.to_string() })
    }

    /// [`Bus::request`] with raw bytes both ways: the first reply, routed and consolidated as
    /// zenoh chooses. (Not [`Bus::request_bytes_genuine`] taking any reply: with every queryable
    /// asked and no consolidation, a single 64 MiB reply timed out in the runtime benchmark.)
    pub async fn request_bytes(
        &self,
        topic: &Topic,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<Vec<u8>> {
        count(&SENT, payload.len());
        let replies = self
            .session
            .get(topic.as_str())
            .payload(payload)
            .timeout(timeout)
            .await
            .map_err(|e| backend(topic, e))?;
        let Ok(reply) = replies.recv_async().await else {
            return Err(TransportError::NoReply { topic: topic.to_string(), timeout });
        };
        match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes().into_owned();
                count(&RECEIVED, bytes.len());
                Ok(bytes)
            }
            Err(e) => {
                let message = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                if message.contains("Timeout") {
                    Err(TransportError::NoReply { topic: topic.to_string(), timeout })
                } else {
                    Err(TransportError::Remote { topic: topic.to_string(), message })
                }
            }
        }
    }

    /// [`Bus::request_bytes`] to a service that anyone allowed to serve its topic could answer
    /// too (an agent's own): the query goes to every queryable of `topic`, and the first reply
    /// that `genuine` accepts is the answer. Without one, the first reply (its error, most
    /// likely) or [`TransportError::NoReply`].
    pub async fn request_bytes_genuine(
        &self,
        topic: &Topic,
        payload: Vec<u8>,
        timeout: Duration,
        genuine: impl Fn(&[u8]) -> bool,
    ) -> Result<Vec<u8>> {
        count(&SENT, payload.len());
        let replies = self
            .session
            .get(topic.as_str())
            .payload(payload)
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .await
            .map_err(|e| backend(topic, e))?;
        let mut first = None;
        while let Ok(reply) = replies.recv_async().await {
            let answer = match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            };
            if let Ok(bytes) = &answer {
                count(&RECEIVED, bytes.len());
                if genuine(bytes) {
                    return Ok(bytes.clone());
                }
            }
            first.get_or_insert(answer);
        }
        match first {
            Some(Ok(bytes)) => Ok(bytes),
            Some(Err(message)) if !message.contains("Timeout") => {
                Err(TransportError::Remote { topic: topic.to_string(), message })
            }
            _ => Err(TransportError::NoReply { topic: topic.to_string(), timeout }),
        }
    }

    /// Serves requests on `topic` with `handler` until the returned [`Service`] is dropped. The
    /// handler's `Err(message)` reaches the requester as [`TransportError::Remote`]; requests
    /// that do not decode are answered with an error naming the problem.
    pub async fn create_service<Q, R, F, Fut>(&self, topic: &Topic, handler: F) -> Result<Service>
    where
        Q: DeserializeOwned + Send + 'static,
        R: Serialize + Send + 'static,
        F: Fn(Q) -> Fut + Send + Sync + 'static,
        Fut: Future<Output = std::result::Result<R, String>> + Send + 'static,
    {
        let handler = Arc::new(handler);
        self.create_bytes_service(topic, move |bytes: Vec<u8>| {
            let handler = handler.clone();
            async move {
                let request: Q = serde_json::from_slice(&bytes)
                    .map_err(|e| format!("malformed request: {e}"))?;
                let reply = handler(request).await?;
                serde_json::to_vec(&reply).map_err(|e| e.to_string())
            }
        })
        .await
    }

    /// [`Bus::create_service`] with raw bytes both ways. Each request runs as its own task, so
    /// a slow one (a long poll) does not hold up the others.
    pub async fn create_bytes_service<F, Fut>(&self, topic: &Topic, handler: F) -> Result<Service>
    where
        F: Fn(Vec<u8>) -> Fut + Send + Sync + 'static,
        Fut: Future<Output = std::result::Result<Vec<u8>, String>> + Send + 'static,
    {
        let queryable = self
            .session
            .declare_queryable(topic.as_str())
            .complete(true)
            .await
            .map_err(|e| backend(topic, e))?;
        let handler = Arc::new(handler);
        let name = topic.to_string();
        let task = tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                let handler = handler.clone();
                let name = name.clone();
                tokio::spawn(async move {
                    let bytes =
                        query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                    count(&RECEIVED, bytes.len());
                    let sent = match handler(bytes).await {
                        Ok(reply) => {
                            count(&SENT, reply.len());
                            query.reply(name.as_str(), reply).await
                        }
                        Err(message) => query.reply_err(message).await,
                    };
                    if let Err(e) = sent {
                        tracing::warn!("`{name}`: reply not sent: {e}");
                    }
                });
            }
        });
        Ok(Service { task })
    }

    /// Declares a liveliness token: peers watching its pattern see it appear, and vanish when this
    /// process exits, crashes or goes silent past the lease.
    pub async fn create_liveliness(&self, topic: &Topic) -> Result<Liveliness> {
        let token = self
            .session
            .liveliness()
            .declare_token(topic.as_str())
            .await
            .map_err(|e| backend(topic, e))?;
        Ok(Liveliness { _token: token })
    }

    /// Watches liveliness tokens matching `pattern`: existing ones arrive first as alive.
    pub async fn open_liveliness(&self, pattern: &str) -> Result<LivelinessWatch> {
        let subscriber = self
            .session
            .liveliness()
            .declare_subscriber(pattern.to_owned())
            .history(true)
            .await
            .map_err(|e| backend(&pattern, e))?;
        Ok(LivelinessWatch { inner: subscriber })
    }

    /// Closes the session (undeclaring everything), waiting for it.
    pub async fn close(&self) -> Result<()> {
        self.session.close().await.map_err(|e| backend(&"session", e))
    }
}

/// zenoh's access-control config for `rights`: remote sessions declare queryables only under
/// `served_by_peers` (everything else stays allowed: publications, subscriptions, queries,
/// replies, liveliness); clients lose the rights of agents (a deny wins over an allow).
fn access_control(rights: &PeerRights) -> String {
    let everything_else = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let mut rules = vec![
        serde_json::json!({ "id": "messages", "permission": "allow", "messages": everything_else,
                            "key_exprs": ["**"] }),
        serde_json::json!({ "id": "own-services", "permission": "allow", "flows": ["egress"],
                            "messages": ["declare_queryable"], "key_exprs": ["**"] }),
        serde_json::json!({ "id": "peer-services", "permission": "allow", "flows": ["ingress"],
                            "messages": ["declare_queryable"],
                            "key_exprs": rights.served_by_peers }),
    ];
    let allowed = ["messages", "own-services", "peer-services"];
    let (subjects, policies) = if rights.clients.is_empty() {
        let subjects = vec![serde_json::json!({ "id": "every-session" })];
        (subjects, vec![serde_json::json!({ "rules": allowed, "subjects": ["every-session"] })])
    } else {
        // Within one subject a deny wins over an allow; across subjects, any allow wins.
        rules.push(serde_json::json!({ "id": "clients-serve-nothing", "permission": "deny",
            "flows": ["ingress"], "messages": ["declare_queryable", "liveliness_token"],
            "key_exprs": ["**"] }));
        rules.push(serde_json::json!({ "id": "agents-only", "permission": "deny",
            "flows": ["ingress"], "messages": ["query"], "key_exprs": rights.agents_only }));
        let mut subjects =
            vec![serde_json::json!({ "id": "clients", "usernames": rights.clients })];
        let mut client_rules = allowed.to_vec();
        client_rules.extend(["clients-serve-nothing", "agents-only"]);
        let mut policies =
            vec![serde_json::json!({ "rules": client_rules, "subjects": ["clients"] })];
        if !rights.agents.is_empty() {
            subjects.push(serde_json::json!({ "id": "agents", "usernames": rights.agents }));
            policies.push(serde_json::json!({ "rules": allowed, "subjects": ["agents"] }));
        }
        (subjects, policies)
    };
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
    .to_string()
}

static SENT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
static RECEIVED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn count(counter: &std::sync::atomic::AtomicU64, bytes: usize) {
    counter.fetch_add(bytes as u64, std::sync::atomic::Ordering::Relaxed);
}

/// Bytes this process sent and received over zenoh (payloads of puts, queries and replies).
pub fn traffic() -> (u64, u64) {
    use std::sync::atomic::Ordering::Relaxed;
    (SENT.load(Relaxed), RECEIVED.load(Relaxed))
}

/// Messages of one subscription.
pub struct Subscription<T> {
    inner: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    _marker: std::marker::PhantomData<fn() -> T>,
}

impl<T: DeserializeOwned> Subscription<T> {
    /// The next message and its topic; `None` when the session closed.
    pub async fn recv(&self) -> Option<(String, Result<T>)> {
        let sample = self.inner.recv_async().await.ok()?;
        let topic = sample.key_expr().to_string();
        let payload = sample.payload().to_bytes();
        count(&RECEIVED, payload.len());
        let decoded = serde_json::from_slice(&payload)
            .map_err(|e| TransportError::Decode { topic: topic.clone(), reason: e.to_string() });
        Some((topic, decoded))
    }
}

/// A running service; dropping it stops serving.
pub struct Service {
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Service {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// A declared liveliness token; dropping it withdraws it.
pub struct Liveliness {
    _token: zenoh::liveliness::LivelinessToken,
}

/// Liveliness changes of a pattern.
pub struct LivelinessWatch {
    inner: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

impl LivelinessWatch {
    /// The next change: the token's topic and whether it is alive; `None` when the session closed.
    pub async fn recv(&self) -> Option<(String, bool)> {
        let sample = self.inner.recv_async().await.ok()?;
        Some((sample.key_expr().to_string(), sample.kind() == SampleKind::Put))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_are_validated() {
        assert!(Topic::new("hdmi/coord/next").is_ok());
        assert!(Topic::new("hdmi/worker-1.local/alive").is_ok());
        for bad in ["", "/hdmi", "hdmi/", "hdmi//x", "hdmi/*", "hdmi/**", "hdmi/a b", "hdmi/$x"] {
            let e = Topic::new(bad).unwrap_err().to_string();
            assert!(e.contains("invalid topic"), "{bad}: {e}");
        }
        let t = Topic::new("hdmi/agents").unwrap();
        assert_eq!(t.join("w1").unwrap().as_str(), "hdmi/agents/w1");
        assert_eq!(t.join("w1").unwrap().last(), "w1");
        assert!(t.join("a/../b b").is_err());
        assert_eq!(t.children(), "hdmi/agents/*");
    }

    #[test]
    fn endpoints_are_validated() {
        assert_eq!(Endpoint::parse("127.0.0.1:7447").unwrap().as_str(), "tcp/127.0.0.1:7447");
        assert_eq!(Endpoint::parse("tcp/node1:80").unwrap().as_str(), "tcp/node1:80");
        let tls = Endpoint::parse("tls/head.cluster:7447").unwrap();
        assert!(tls.is_tls() && !Endpoint::parse("h:1").unwrap().is_tls());
        for (ep, loopback) in [
            ("tcp/127.0.0.1:1", true),
            ("tls/127.9.9.9:1", true),
            ("localhost:1", true),
            ("tcp/[::1]:1", true),
            ("tcp/0.0.0.0:1", false),
            ("tcp/10.0.0.5:1", false),
            ("tls/head.cluster:1", false),
        ] {
            assert_eq!(Endpoint::parse(ep).unwrap().is_loopback(), loopback, "{ep}");
        }
        for bad in ["udp/1.2.3.4:5", "tls/:80", "tcp/1.2.3.4", "tcp/:80", "tcp/h:99999", "h:x"] {
            assert!(Endpoint::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_route_follows_the_host() {
        assert_eq!(Route::for_peer(&HostId::current()), Route::SharedMemory);
        assert_eq!(Route::for_peer(&HostId("elsewhere/net:[1]".into())), Route::Network);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn request_reply_pubsub_and_liveliness_over_loopback() {
        let port = free_port();
        let ep = Endpoint::parse(&format!("127.0.0.1:{port}")).unwrap();
        let server =
            Bus::open(&BusOptions { listen: vec![ep.clone()], router: true, ..Default::default() })
                .await
                .unwrap();
        let client =
            Bus::open(&BusOptions { connect: vec![ep], ..Default::default() }).await.unwrap();
        let topic = Topic::new("test/double").unwrap();
        let _svc = server
            .create_service(&topic, |x: i64| async move {
                if x < 0 { Err(format!("{x} is negative")) } else { Ok(2 * x) }
            })
            .await
            .unwrap();
        let watch = server.open_liveliness("test/alive/*").await.unwrap();
        let token = client.create_liveliness(&Topic::new("test/alive/c1").unwrap()).await.unwrap();
        let timeout = Duration::from_secs(5);
        // The connection comes up in the background: retry the first request.
        let mut reply = None;
        for _ in 0..50 {
            match client.request::<i64, i64>(&topic, &21, timeout).await {
                Ok(r) => {
                    reply = Some(r);
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        assert_eq!(reply, Some(42));
        let e = client.request::<i64, i64>(&topic, &-1, timeout).await.unwrap_err();
        assert!(e.to_string().contains("-1 is negative"), "{e}");
        let e = client.request::<&str, i64>(&topic, &"x", timeout).await.unwrap_err();
        assert!(e.to_string().contains("malformed request"), "{e}");
        let none = Topic::new("test/nobody").unwrap();
        let e = client.request::<i64, i64>(&none, &1, Duration::from_millis(300)).await;
        assert!(matches!(e, Err(TransportError::NoReply { .. })), "{e:?}");

        assert_eq!(watch.recv().await, Some(("test/alive/c1".into(), true)));
        let events: Subscription<String> = server.open_subscriber("test/events/*").await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        client.publish(&Topic::new("test/events/a").unwrap(), &"hello").await.unwrap();
        let (t, msg) = events.recv().await.unwrap();
        assert_eq!((t.as_str(), msg.unwrap().as_str()), ("test/events/a", "hello"));
        drop(token);
        assert_eq!(watch.recv().await, Some(("test/alive/c1".into(), false)));
    }

    /// A TCP port free right now on loopback.
    pub(crate) fn free_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }
}
