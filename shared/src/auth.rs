//! Who speaks on the bus (DESIGN.md §2, security): the coordinator's agent-facing services admit
//! only agents that hold the run's **agent key**, and each request says who sent it.
//!
//! - **The agent key** is a 32-byte secret in a file only its owner can read (`hdmi run` makes one
//!   per run, as it makes its API token; a cluster puts one on the shared filesystem or in a
//!   Secret). A coordinator given none refuses agents unless it runs `--insecure`.
//! - **Registration** is signed with the agent key over a fresh nonce and a timestamp (a replayed
//!   registration is refused). Its reply carries the coordinator's nonce; agent and coordinator
//!   both derive the **session key** `HMAC(agent key, agent id, both nonces)`, which never
//!   crosses the wire.
//! - **Every later request** of that agent ([`NEXT`](crate::runtime::NEXT),
//!   [`REPORT`](crate::runtime::REPORT), [`AGENTS`](crate::runtime::AGENTS),
//!   [`CHECKPOINT`](crate::runtime::CHECKPOINT)) carries the agent id, a request number used once,
//!   and an HMAC under the session key over the topic, the number and the request's bytes. The
//!   coordinator checks that the body's agent is the signer, so a report is bound to
//!   (session, task, attempt): the scheduler takes it only for the attempt it gave that agent.
//! - **Tickets** open what one agent serves to others: `HMAC(serving agent's session key,
//!   scope)` ([`TicketScope`]). Only the coordinator and that agent can make one.
//!   - **Files** of a task folder ([`exchange`](crate::exchange)): the coordinator puts the
//!     folder's ticket into the [`CheckpointLocation`](crate::runtime::CheckpointLocation) it
//!     gives an agent session or an API-token holder (`hdmi checkpoint fetch`). A request carries
//!     a [`TicketProof`], never the ticket, and the serving agent takes each proof once.
//!   - **Sim sessions** of one client agent ([`sim`](crate::sim)): the coordinator lists each
//!     sim actor with the asking agent's ticket for its sessions there. Every request and answer
//!     of the session is tagged with it.
//!
//!   A process that answers an agent's topic beside it (agents may declare those services, so
//!   zenoh's access control cannot keep it off) thus hears nothing it could use, and its answers
//!   to a sim client are not taken.
//!
//! Every request travels as a [`Sealed`] envelope: the caller and the request's JSON text, so the
//! MAC covers the exact bytes the receiver parses.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hmac::{Hmac, Mac};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sha2::Sha256;

use crate::transport::{Bus, Topic, TransportError};

/// The agent key's file name in a run root (`hdmi coordinator`, `hdmi run`) and in the folder
/// `hdmi certs` writes.
pub const AGENT_KEY_FILE: &str = "agent.key";

/// What a caller or a key file did wrong; each message names it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// A key file cannot be used.
    #[error("agent key file {path}: {reason}")]
    KeyFile {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The caller gave no credential this service accepts.
    #[error("`{topic}` refused: {reason}")]
    Refused {
        /// The service.
        topic: String,
        /// Why.
        reason: String,
    },
    /// The caller's agent session is not (or no longer) known: it must register again.
    #[error("unknown agent {0}: register again")]
    UnknownSession(String),
    /// The envelope or its body did not decode.
    #[error("malformed request: {0}")]
    Malformed(String),
}

/// A 32-byte secret (an agent key, a session key). Never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret([u8; 32]);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(…)")
    }
}

type HmacSha256 = Hmac<Sha256>;

impl Secret {
    /// A fresh secret from the kernel's random source.
    pub fn random() -> std::io::Result<Self> {
        let mut bytes = [0u8; 32];
        std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom")?, &mut bytes)?;
        Ok(Self(bytes))
    }

    /// Parses 64 hex digits.
    pub fn from_hex(text: &str) -> Option<Self> {
        let text = text.trim();
        if text.len() != 64 || !text.is_ascii() {
            return None;
        }
        let mut bytes = [0u8; 32];
        for (i, b) in bytes.iter_mut().enumerate() {
            *b = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(Self(bytes))
    }

    /// Lower-case hex.
    pub fn hex(&self) -> String {
        crate::fs::hex(&self.0)
    }

    /// Reads a key file: 64 hex digits, readable by its owner only (like an ssh key: a key that
    /// others can read is no secret).
    pub fn load(path: &Path) -> Result<Self, AuthError> {
        let bad = |reason: String| AuthError::KeyFile { path: path.display().to_string(), reason };
        let meta = std::fs::metadata(path).map_err(|e| bad(e.to_string()))?;
        if !meta.is_file() {
            return Err(bad("not a regular file".into()));
        }
        let mode = std::os::unix::fs::PermissionsExt::mode(&meta.permissions());
        if mode & 0o077 != 0 {
            return Err(bad(format!(
                "readable by other users (mode {:o}): chmod 600 it",
                mode & 0o777
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        Self::from_hex(&text)
            .ok_or_else(|| bad("not 64 hex digits (`hdmi certs` makes one)".into()))
    }

    /// Makes a new key file (mode 600), replacing any there, and returns its key.
    pub fn create(path: &Path) -> Result<Self, AuthError> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let bad = |e: std::io::Error| AuthError::KeyFile {
            path: path.display().to_string(),
            reason: e.to_string(),
        };
        let key = Self::random().map_err(bad)?;
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(bad)?;
        }
        let _ = std::fs::remove_file(path);
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(bad)?;
        writeln!(file, "{}", key.hex()).and_then(|()| file.sync_all()).map_err(bad)?;
        Ok(key)
    }

    /// HMAC-SHA256 over `parts`, each prefixed by its length (so that no two lists of parts
    /// give the same input).
    fn mac(&self, parts: &[&[u8]]) -> HmacSha256 {
        let mut mac = HmacSha256::new_from_slice(&self.0)
            .unwrap_or_else(|_| unreachable!("HMAC takes keys of any length"));
        for part in parts {
            mac.update(&(part.len() as u64).to_le_bytes());
            mac.update(part);
        }
        mac
    }

    fn sign(&self, parts: &[&[u8]]) -> String {
        crate::fs::hex(&self.mac(parts).finalize().into_bytes())
    }

    /// Whether `tag` (hex) is the HMAC of `parts`, compared in constant time.
    fn verify(&self, parts: &[&[u8]], tag: &str) -> bool {
        match Self::from_hex(tag) {
            Some(Secret(bytes)) => self.mac(parts).verify_slice(&bytes).is_ok(),
            None => false,
        }
    }

    fn derive(&self, parts: &[&[u8]]) -> Self {
        Self(self.tag(parts))
    }

    /// The HMAC of `parts`, as bytes (a binary frame's tag).
    pub fn tag(&self, parts: &[&[u8]]) -> [u8; 32] {
        self.mac(parts).finalize().into_bytes().into()
    }

    /// Whether `tag` is the HMAC of `parts`, compared in constant time.
    pub fn check_tag(&self, parts: &[&[u8]], tag: &[u8]) -> bool {
        self.mac(parts).verify_slice(tag).is_ok()
    }
}

/// What a ticket opens on the agent that serves it; the coordinator makes tickets with that
/// agent's session key, so the agent recomputes them and nobody else can.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TicketScope<'a> {
    /// The files of one task folder ([`crate::exchange`]).
    Files(&'a Path),
    /// The sim sessions of one client agent, by its id ([`crate::sim`]).
    SimSessions(&'a str),
}

impl TicketScope<'_> {
    fn parts(&self) -> [&[u8]; 2] {
        match self {
            Self::Files(dir) => [b"files", dir.as_os_str().as_encoded_bytes()],
            Self::SimSessions(client) => [b"sim", client.as_bytes()],
        }
    }
}

/// Who sent a request, and the proof.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Caller {
    /// Nobody in particular (accepted only by an `--insecure` coordinator).
    Anonymous,
    /// An agent registering: the HMAC under the agent key of the topic, a nonce, the time, and
    /// the body.
    Registering {
        /// 32 random hex digits, used once.
        nonce: String,
        /// When it was signed, ms since the epoch.
        issued_ms: u64,
        /// The HMAC.
        mac: String,
    },
    /// A registered agent: the HMAC under its session key of the topic, `seq` and the body.
    Agent {
        /// The agent id.
        agent: String,
        /// A number this session uses once.
        seq: u64,
        /// The HMAC.
        mac: String,
    },
    /// A user's client, with the coordinator's API token.
    Client {
        /// The bearer token.
        token: String,
    },
}

/// A request as it travels: who sends it, and its JSON text.
#[derive(Serialize, Deserialize)]
pub struct Sealed {
    /// The caller.
    pub caller: Caller,
    /// The request, JSON.
    pub body: String,
}

/// Unix time in ms: the clock that registrations, ticket proofs and sim opens are dated by.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn nonce() -> String {
    Secret::random().map(|s| s.hex()[..32].to_owned()).unwrap_or_else(|_| {
        // No /dev/urandom: the nonce only has to be unique, not secret.
        format!("{:016x}{:016x}", now_ms(), std::process::id())
    })
}

/// An agent's side of its session: the agent key it registers with, and the session key that
/// registration derived. Shared by the agent loop, its tasks and its file server.
pub struct AgentSession {
    agent: String,
    agent_key: Option<Secret>,
    key: Mutex<Option<Secret>>,
    seq: AtomicU64,
    /// The nonces of the ticket proofs taken.
    proofs: NonceWindow,
}

impl std::fmt::Debug for AgentSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Its keys stay out of logs.
        f.debug_struct("AgentSession").field("agent", &self.agent).finish_non_exhaustive()
    }
}

/// A registration's proof, kept until its reply comes back.
pub struct Pending {
    nonce: String,
}

impl AgentSession {
    /// The session of `agent`; without an agent key it talks to `--insecure` coordinators only.
    pub fn new(agent: &str, agent_key: Option<Secret>) -> Arc<Self> {
        Arc::new(Self {
            agent: agent.to_owned(),
            agent_key,
            key: Mutex::new(None),
            seq: AtomicU64::new(1),
            proofs: NonceWindow::default(),
        })
    }

    /// The agent id.
    pub fn agent(&self) -> &str {
        &self.agent
    }

    /// Seals a registration (signed with the agent key when there is one).
    pub fn seal_registration<T: Serialize>(&self, topic: &Topic, body: &T) -> (Vec<u8>, Pending) {
        let body = serde_json::to_string(body).unwrap_or_default();
        let nonce = nonce();
        let caller = match &self.agent_key {
            Some(key) => {
                let issued_ms = now_ms();
                let mac = key.sign(&[
                    topic.as_str().as_bytes(),
                    nonce.as_bytes(),
                    &issued_ms.to_le_bytes(),
                    body.as_bytes(),
                ]);
                Caller::Registering { nonce: nonce.clone(), issued_ms, mac }
            }
            None => Caller::Anonymous,
        };
        (seal(caller, body), Pending { nonce })
    }

    /// Takes the coordinator's answer to a registration: its nonce (none from an insecure
    /// coordinator) gives the session key.
    pub fn establish(&self, pending: Pending, coordinator_nonce: Option<&str>) {
        let key = match (&self.agent_key, coordinator_nonce) {
            (Some(agent_key), Some(theirs)) => {
                Some(session_key(agent_key, &self.agent, &pending.nonce, theirs))
            }
            _ => None,
        };
        *self.key.lock().unwrap_or_else(|p| p.into_inner()) = key;
    }

    /// Seals a request of this session.
    pub fn seal<T: Serialize>(&self, topic: &Topic, body: &T) -> Vec<u8> {
        let body = serde_json::to_string(body).unwrap_or_default();
        let key = self.key.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let caller = match key {
            Some(key) => {
                let seq = self.seq.fetch_add(1, Ordering::Relaxed);
                let mac =
                    key.sign(&[topic.as_str().as_bytes(), &seq.to_le_bytes(), body.as_bytes()]);
                Caller::Agent { agent: self.agent.clone(), seq, mac }
            }
            None => Caller::Anonymous,
        };
        seal(caller, body)
    }

    /// The ticket the coordinator gives for `scope` on this agent, as a key (none without a
    /// session key: an insecure coordinator issues no tickets).
    pub fn ticket_key(&self, scope: TicketScope) -> Option<Secret> {
        self.key
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .map(|k| k.derive(&scope.parts()))
    }

    /// Checks that `proof` shows the sender of `request` on `topic` to hold the ticket for the
    /// files of `dir` that the coordinator made with this agent's current session, that it is
    /// fresh, and that it was not taken before. Without a session key (an insecure coordinator,
    /// which issues no tickets) every request is let through, as before; an agent serves no
    /// folder before it has registered and run a task.
    pub fn admits_files(
        &self,
        dir: &Path,
        topic: &Topic,
        request: &[u8],
        proof: &TicketProof,
    ) -> Result<(), String> {
        let Some(ticket) = self.ticket_key(TicketScope::Files(dir)) else {
            return Ok(());
        };
        if !ticket.verify(&proof.parts(topic, request).all(), &proof.mac) {
            return Err(format!("no valid ticket for {}", dir.display()));
        }
        if now_ms().abs_diff(proof.issued_ms) > PROOF_WINDOW_MS {
            return Err("the ticket's proof is more than a minute old (or ahead): is the clock \
                        right?"
                .into());
        }
        if !self.proofs.take(&proof.nonce, proof.issued_ms, PROOF_WINDOW_MS) {
            return Err("this request was seen before (a replay)".into());
        }
        Ok(())
    }
}

/// Proofs of a ticket older (or further ahead) than this are refused.
const PROOF_WINDOW_MS: u64 = 60 * 1000;

/// What a request to an agent's file service carries instead of the ticket itself: that its
/// sender holds the coordinator's ticket for the folder, shown by an HMAC under the ticket. A
/// process that answers the same topic learns nothing it could use (a ticket sent as such would
/// open the folder to it), and the serving agent takes each proof once.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TicketProof {
    /// When it was made, Unix ms.
    pub issued_ms: u64,
    /// Used once.
    pub nonce: String,
    /// HMAC under the ticket over the topic, `issued_ms`, the nonce and the request's bytes.
    pub mac: String,
}

impl TicketProof {
    /// The proof for `request` on `topic` with `ticket` (hex, as the coordinator issued it; the
    /// empty ticket of an insecure coordinator makes an empty proof).
    pub fn new(ticket: &str, topic: &Topic, request: &[u8]) -> Self {
        let mut proof = Self { issued_ms: now_ms(), nonce: nonce(), mac: String::new() };
        if let Some(ticket) = Secret::from_hex(ticket) {
            proof.mac = ticket.sign(&proof.parts(topic, request).all());
        }
        proof
    }

    fn parts<'a>(&'a self, topic: &'a Topic, request: &'a [u8]) -> ProofParts<'a> {
        ProofParts { topic, issued: self.issued_ms.to_le_bytes(), nonce: &self.nonce, request }
    }
}

/// What a [`TicketProof`]'s HMAC covers.
struct ProofParts<'a> {
    topic: &'a Topic,
    issued: [u8; 8],
    nonce: &'a str,
    request: &'a [u8],
}

impl<'a> ProofParts<'a> {
    fn all(&'a self) -> [&'a [u8]; 5] {
        [
            b"proof",
            self.topic.as_str().as_bytes(),
            &self.issued,
            self.nonce.as_bytes(),
            self.request,
        ]
    }
}

/// Nonces seen within a window of their issue time, each taken once.
#[derive(Default)]
struct NonceWindow(Mutex<HashMap<String, u64>>);

impl NonceWindow {
    /// Takes `nonce`, issued at `issued_ms`: false if it was taken before. Forgets the nonces
    /// issued more than `window_ms` from now (older requests are refused by their age).
    fn take(&self, nonce: &str, issued_ms: u64, window_ms: u64) -> bool {
        let now = now_ms();
        let mut seen = self.0.lock().unwrap_or_else(|p| p.into_inner());
        seen.retain(|_, issued| now.abs_diff(*issued) <= window_ms);
        seen.insert(nonce.to_owned(), issued_ms).is_none()
    }
}

fn session_key(agent_key: &Secret, agent: &str, ours: &str, theirs: &str) -> Secret {
    agent_key.derive(&[b"session", agent.as_bytes(), ours.as_bytes(), theirs.as_bytes()])
}

fn seal(caller: Caller, body: String) -> Vec<u8> {
    serde_json::to_vec(&Sealed { caller, body }).unwrap_or_default()
}

/// How a process calls the coordinator's bus services.
#[derive(Clone)]
pub enum Identity {
    /// An agent, through its session.
    Agent(Arc<AgentSession>),
    /// A user's client with the API token (or none, for an insecure coordinator).
    Client(Option<String>),
}

impl Identity {
    /// Seals `body` for `topic`.
    pub fn seal<T: Serialize>(&self, topic: &Topic, body: &T) -> Vec<u8> {
        match self {
            Self::Agent(session) => session.seal(topic, body),
            Self::Client(token) => seal(
                token.clone().map_or(Caller::Anonymous, |token| Caller::Client { token }),
                serde_json::to_string(body).unwrap_or_default(),
            ),
        }
    }

    /// Sends `body` sealed to the service on `topic` and decodes its (JSON) reply.
    pub async fn request<Q: Serialize, R: DeserializeOwned>(
        &self,
        bus: &Bus,
        topic: &Topic,
        body: &Q,
        timeout: Duration,
    ) -> crate::transport::Result<R> {
        let reply = bus.request_bytes(topic, self.seal(topic, body), timeout).await?;
        serde_json::from_slice(&reply)
            .map_err(|e| TransportError::Decode { topic: topic.to_string(), reason: e.to_string() })
    }
}

/// Who a request verifiably came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verified {
    /// An agent, by its session (or by its word, on an insecure coordinator).
    Agent(Option<String>),
    /// A holder of the API token.
    Client,
    /// Nobody in particular, on an insecure coordinator.
    Anonymous,
}

/// Which callers a service takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Audience {
    /// Registration: agents with the agent key.
    Registering,
    /// Registered agents' sessions.
    Agents,
    /// Registered agents' sessions, or clients with the API token.
    AgentsAndClients,
}

/// Registrations older (or further ahead) than this are refused.
const REGISTRATION_WINDOW_MS: u64 = 10 * 60 * 1000;
/// Request numbers further than this below a session's highest are refused.
const SEQ_WINDOW: u64 = 4096;

struct CoordinatorSession {
    key: Secret,
    highest: u64,
    seen: BTreeSet<u64>,
}

/// The coordinator's side: checks every request against the agent key, the sessions it has
/// made and the API token.
pub struct Gate {
    agent_key: Option<Secret>,
    api_token: Option<String>,
    sessions: Mutex<HashMap<String, CoordinatorSession>>,
    /// Registration nonces seen.
    nonces: NonceWindow,
}

impl Gate {
    /// A gate that admits agents holding `agent_key` (`None`: an insecure coordinator, which
    /// admits anybody) and clients holding `api_token` (`None`: any client, as the API does).
    pub fn new(agent_key: Option<Secret>, api_token: Option<String>) -> Self {
        Self { agent_key, api_token, sessions: Mutex::default(), nonces: NonceWindow::default() }
    }

    fn refused(topic: &Topic, reason: impl Into<String>) -> AuthError {
        AuthError::Refused { topic: topic.to_string(), reason: reason.into() }
    }

    /// Opens a sealed request for a service of `audience`: checks the caller, then decodes the
    /// body. A registration that passes makes its session with [`Gate::register`].
    pub fn open<T: DeserializeOwned>(
        &self,
        topic: &Topic,
        audience: Audience,
        bytes: &[u8],
    ) -> Result<(Verified, T), AuthError> {
        let sealed: Sealed =
            serde_json::from_slice(bytes).map_err(|e| AuthError::Malformed(e.to_string()))?;
        let who = self.check(topic, audience, &sealed)?;
        let body: T =
            serde_json::from_str(&sealed.body).map_err(|e| AuthError::Malformed(e.to_string()))?;
        Ok((who, body))
    }

    fn check(
        &self,
        topic: &Topic,
        audience: Audience,
        sealed: &Sealed,
    ) -> Result<Verified, AuthError> {
        let Some(agent_key) = &self.agent_key else {
            // Insecure: anybody, as they say.
            return Ok(match &sealed.caller {
                Caller::Agent { agent, .. } => Verified::Agent(Some(agent.clone())),
                Caller::Client { .. } => Verified::Client,
                Caller::Anonymous | Caller::Registering { .. } => Verified::Anonymous,
            });
        };
        match (&sealed.caller, audience) {
            (Caller::Registering { nonce, issued_ms, mac }, Audience::Registering) => {
                let parts: [&[u8]; 4] = [
                    topic.as_str().as_bytes(),
                    nonce.as_bytes(),
                    &issued_ms.to_le_bytes(),
                    sealed.body.as_bytes(),
                ];
                if !agent_key.verify(&parts, mac) {
                    return Err(Self::refused(
                        topic,
                        "the registration is not signed with this coordinator's agent key",
                    ));
                }
                let now = now_ms();
                if now.abs_diff(*issued_ms) > REGISTRATION_WINDOW_MS {
                    return Err(Self::refused(
                        topic,
                        "the registration is more than 10 minutes old (or ahead): is the clock right?",
                    ));
                }
                if !self.nonces.take(nonce, *issued_ms, REGISTRATION_WINDOW_MS) {
                    return Err(Self::refused(
                        topic,
                        "this registration was seen before (a replay)",
                    ));
                }
                Ok(Verified::Anonymous)
            }
            (Caller::Agent { agent, seq, mac }, Audience::Agents | Audience::AgentsAndClients) => {
                let mut sessions = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
                let Some(session) = sessions.get_mut(agent) else {
                    return Err(AuthError::UnknownSession(agent.clone()));
                };
                let parts: [&[u8]; 3] =
                    [topic.as_str().as_bytes(), &seq.to_le_bytes(), sealed.body.as_bytes()];
                if !session.key.verify(&parts, mac) {
                    // Signed by another session of this id (an older one, before a
                    // re-registration) or by nobody: either way, not this session.
                    return Err(AuthError::UnknownSession(agent.clone()));
                }
                if *seq + SEQ_WINDOW <= session.highest || !session.seen.insert(*seq) {
                    return Err(Self::refused(
                        topic,
                        format!("request {seq} of {agent} was seen before (a replay)"),
                    ));
                }
                session.highest = session.highest.max(*seq);
                let floor = session.highest.saturating_sub(SEQ_WINDOW);
                session.seen = session.seen.split_off(&floor);
                Ok(Verified::Agent(Some(agent.clone())))
            }
            // A coordinator without an API token serves its API to anybody: clients too.
            (Caller::Anonymous | Caller::Client { .. }, Audience::AgentsAndClients)
                if self.api_token.is_none() =>
            {
                Ok(Verified::Client)
            }
            (Caller::Client { token }, Audience::AgentsAndClients) => {
                let matches = self.api_token.as_ref().is_some_and(|t| {
                    // Constant time: compare the tokens' HMACs under the agent key.
                    agent_key.sign(&[t.as_bytes()]) == agent_key.sign(&[token.as_bytes()])
                });
                if matches {
                    Ok(Verified::Client)
                } else {
                    Err(Self::refused(topic, "wrong API token"))
                }
            }
            (Caller::Anonymous, _) => Err(Self::refused(
                topic,
                "this coordinator authenticates its agents: start the agent with --agent-key-file \
                 (the file `hdmi run` writes as RUN_ROOT/agent.key, or the coordinator's), or a \
                 client with its API token",
            )),
            (_, _) => Err(Self::refused(topic, "this credential is not accepted here")),
        }
    }

    /// Makes the session of `agent` after its registration passed [`Gate::open`]: returns the
    /// coordinator's nonce for the reply (none on an insecure coordinator). A new session
    /// replaces the agent's old one.
    pub fn register(&self, agent: &str, bytes: &[u8]) -> Option<String> {
        let agent_key = self.agent_key.as_ref()?;
        let sealed: Sealed = serde_json::from_slice(bytes).ok()?;
        let Caller::Registering { nonce: ours, .. } = &sealed.caller else { return None };
        let theirs = nonce();
        let key = session_key(agent_key, agent, ours, &theirs);
        self.sessions.lock().unwrap_or_else(|p| p.into_inner()).insert(
            agent.to_owned(),
            CoordinatorSession { key, highest: 0, seen: BTreeSet::new() },
        );
        Some(theirs)
    }

    /// The ticket that opens `scope` on `agent` to its holder (empty when `agent` has no
    /// session, or on an insecure coordinator).
    pub fn ticket(&self, agent: &str, scope: TicketScope) -> String {
        self.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(agent)
            .map(|s| s.key.sign(&scope.parts()))
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> (Gate, Arc<AgentSession>, Topic) {
        let key = Secret::random().unwrap();
        let gate = Gate::new(Some(key.clone()), Some("api-token".into()));
        let session = AgentSession::new("w1", Some(key));
        (gate, session, Topic::new("hdmi/coord/next").unwrap())
    }

    /// Registers `session` with `gate`, as the coordinator's register service does.
    fn register(gate: &Gate, session: &AgentSession) {
        let topic = Topic::new("hdmi/coord/register").unwrap();
        let (bytes, pending) = session.seal_registration(&topic, &"w1");
        let (who, body): (Verified, String) =
            gate.open(&topic, Audience::Registering, &bytes).unwrap();
        assert_eq!((who, body.as_str()), (Verified::Anonymous, "w1"));
        let theirs = gate.register("w1", &bytes);
        session.establish(pending, theirs.as_deref());
    }

    #[test]
    fn hmac_matches_an_independent_implementation() {
        // RFC 4231 test case 2 ("Jefe"), through the same HMAC, checks the crate; our framing
        // (length-prefixed parts) is checked against a hand-built input.
        let mut mac = HmacSha256::new_from_slice(b"Jefe").unwrap();
        mac.update(b"what do ya want for nothing?");
        assert_eq!(
            crate::fs::hex(&mac.finalize().into_bytes()),
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
        let key = Secret([7; 32]);
        let mut framed = Vec::new();
        for part in [&b"ab"[..], b"c"] {
            framed.extend_from_slice(&(part.len() as u64).to_le_bytes());
            framed.extend_from_slice(part);
        }
        let mut direct = HmacSha256::new_from_slice(&[7; 32]).unwrap();
        direct.update(&framed);
        assert_eq!(key.sign(&[b"ab", b"c"]), crate::fs::hex(&direct.finalize().into_bytes()));
        assert_ne!(key.sign(&[b"ab", b"c"]), key.sign(&[b"a", b"bc"]), "the parts are framed");
    }

    #[test]
    fn a_registered_agent_is_verified_and_replays_and_forgeries_are_refused() {
        let (gate, session, next) = pair();
        // Before registering, the session signs nothing: the coordinator refuses it.
        let e =
            gate.open::<String>(&next, Audience::Agents, &session.seal(&next, &"x")).unwrap_err();
        assert!(e.to_string().contains("--agent-key-file"), "{e}");
        register(&gate, &session);
        let bytes = session.seal(&next, &"hello");
        let (who, body): (Verified, String) = gate.open(&next, Audience::Agents, &bytes).unwrap();
        assert_eq!((who, body.as_str()), (Verified::Agent(Some("w1".into())), "hello"));
        // The same bytes again: a replay.
        let e = gate.open::<String>(&next, Audience::Agents, &bytes).unwrap_err();
        assert!(e.to_string().contains("replay"), "{e}");
        // The signature does not carry over to another topic or another body.
        let report = Topic::new("hdmi/coord/report").unwrap();
        assert!(matches!(
            gate.open::<String>(&report, Audience::Agents, &session.seal(&next, &"a")),
            Err(AuthError::UnknownSession(_))
        ));
        let mut sealed: Sealed = serde_json::from_slice(&session.seal(&next, &"a")).unwrap();
        sealed.body = "\"b\"".into();
        let forged = serde_json::to_vec(&sealed).unwrap();
        assert!(gate.open::<String>(&next, Audience::Agents, &forged).is_err());
        // Another agent's id with this session's signature.
        let Caller::Agent { seq, mac, .. } = sealed.caller else { panic!("an agent caller") };
        let other =
            Sealed { caller: Caller::Agent { agent: "w2".into(), seq, mac }, body: "\"a\"".into() };
        assert!(
            gate.open::<String>(&next, Audience::Agents, &serde_json::to_vec(&other).unwrap())
                .is_err()
        );
        // A client's token is no agent session, and a wrong token is refused.
        let client = Identity::Client(Some("api-token".into()));
        assert!(gate.open::<String>(&next, Audience::Agents, &client.seal(&next, &"a")).is_err());
        let (who, _) = gate
            .open::<String>(&next, Audience::AgentsAndClients, &client.seal(&next, &"a"))
            .unwrap();
        assert_eq!(who, Verified::Client);
        let wrong = Identity::Client(Some("guess".into()));
        let e = gate.open::<String>(&next, Audience::AgentsAndClients, &wrong.seal(&next, &"a"));
        assert!(e.unwrap_err().to_string().contains("wrong API token"));
        // Without an API token, the coordinator's clients need none (its API needs none
        // either); agents still need their session.
        let open = Gate::new(Some(Secret::random().unwrap()), None);
        let anybody = Identity::Client(None);
        let (who, _) = open
            .open::<String>(&next, Audience::AgentsAndClients, &anybody.seal(&next, &"a"))
            .unwrap();
        assert_eq!(who, Verified::Client);
        assert!(open.open::<String>(&next, Audience::Agents, &anybody.seal(&next, &"a")).is_err());
    }

    #[test]
    fn registrations_need_the_agent_key_and_are_used_once() {
        let (gate, _, _) = pair();
        let topic = Topic::new("hdmi/coord/register").unwrap();
        let stranger = AgentSession::new("w1", Some(Secret::random().unwrap()));
        let (bytes, _) = stranger.seal_registration(&topic, &"w1");
        let e = gate.open::<String>(&topic, Audience::Registering, &bytes).unwrap_err();
        assert!(e.to_string().contains("not signed with this coordinator's agent key"), "{e}");
        let keyless = AgentSession::new("w1", None);
        let (bytes, _) = keyless.seal_registration(&topic, &"w1");
        assert!(gate.open::<String>(&topic, Audience::Registering, &bytes).is_err());
        let key = Secret::random().unwrap();
        let gate = Gate::new(Some(key.clone()), None);
        let good = AgentSession::new("w1", Some(key));
        let (bytes, _) = good.seal_registration(&topic, &"w1");
        assert!(gate.open::<String>(&topic, Audience::Registering, &bytes).is_ok());
        let e = gate.open::<String>(&topic, Audience::Registering, &bytes).unwrap_err();
        assert!(e.to_string().contains("replay"), "{e}");
    }

    #[test]
    fn a_new_registration_retires_the_old_session_and_tickets_follow_the_session() {
        let (gate, session, next) = pair();
        register(&gate, &session);
        let dir = Path::new("/runs/artifacts/train-1/checkpoints/step-000000100");
        let files = Topic::new("hdmi/files/w1").unwrap();
        let ticket = gate.ticket("w1", TicketScope::Files(dir));
        let ask = br#"{"path":"/runs/artifacts/train-1/checkpoints/step-000000100/model.pt"}"#;
        let admits = |dir: &Path, proof: &TicketProof| {
            session.admits_files(dir, &files, ask, proof).map_err(|e| e.to_string())
        };
        let proof = TicketProof::new(&ticket, &files, ask);
        assert!(!serde_json::to_string(&proof).unwrap().contains(&ticket), "the ticket stays home");
        assert_eq!(admits(dir, &proof), Ok(()));
        assert!(admits(dir, &proof).unwrap_err().contains("replay"), "a proof is taken once");
        let e = admits(Path::new("/etc"), &TicketProof::new(&ticket, &files, ask)).unwrap_err();
        assert!(e.contains("no valid ticket for /etc"), "a ticket names one folder: {e}");
        let other_request = TicketProof::new(&ticket, &files, b"{}");
        assert!(admits(dir, &other_request).is_err(), "a proof covers its request");
        let other_topic = TicketProof::new(&ticket, &Topic::new("hdmi/files/w2").unwrap(), ask);
        assert!(admits(dir, &other_topic).is_err(), "a proof covers its topic");
        assert!(admits(dir, &TicketProof::new("", &files, ask)).is_err());
        // A proof signed long ago (an old capture, re-signed by no one) is refused by its age.
        let mut old = TicketProof::new(&ticket, &files, ask);
        old.issued_ms -= 2 * PROOF_WINDOW_MS;
        old.mac = Secret::from_hex(&ticket).unwrap().sign(&old.parts(&files, ask).all());
        assert!(admits(dir, &old).unwrap_err().contains("a minute old"));
        assert_eq!(gate.ticket("nobody", TicketScope::Files(dir)), "");
        let old = session.seal(&next, &"a");
        register(&gate, &session);
        assert!(matches!(
            gate.open::<String>(&next, Audience::Agents, &old),
            Err(AuthError::UnknownSession(_))
        ));
        let stale = TicketProof::new(&ticket, &files, ask);
        assert!(admits(dir, &stale).is_err(), "the old session's tickets are void");
        assert_eq!(
            admits(
                dir,
                &TicketProof::new(&gate.ticket("w1", TicketScope::Files(dir)), &files, ask)
            ),
            Ok(())
        );
    }

    #[test]
    fn an_insecure_coordinator_admits_anybody_and_keyless_agents_serve_anybody() {
        let gate = Gate::new(None, None);
        let next = Topic::new("hdmi/coord/next").unwrap();
        let keyless = AgentSession::new("w1", None);
        let (who, _) =
            gate.open::<String>(&next, Audience::Agents, &keyless.seal(&next, &"a")).unwrap();
        assert_eq!(who, Verified::Anonymous);
        let files = Topic::new("hdmi/files/w1").unwrap();
        let anyone = TicketProof::new("", &files, b"{}");
        assert_eq!(keyless.admits_files(Path::new("/x"), &files, b"{}", &anyone), Ok(()));
        // An agent with a key, told no session by an insecure coordinator (which issues no
        // tickets), serves as a keyless one does.
        let keyed = AgentSession::new("w1", Some(Secret::random().unwrap()));
        let (_, pending) = keyed.seal_registration(&next, &"a");
        keyed.establish(pending, None);
        assert_eq!(keyed.admits_files(Path::new("/x"), &files, b"{}", &anyone), Ok(()));
    }

    #[test]
    fn key_files_are_private_and_well_formed() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("agent.key");
        let key = Secret::create(&path).unwrap();
        assert_eq!(Secret::load(&path).unwrap(), key);
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = Secret::load(&path).unwrap_err().to_string();
        assert!(e.contains("readable by other users") && e.contains("chmod 600"), "{e}");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::write(&path, "abc\n").unwrap();
        let e = Secret::load(&path).unwrap_err().to_string();
        assert!(e.contains("not 64 hex digits"), "{e}");
        let e = Secret::load(&dir.path().join("missing")).unwrap_err().to_string();
        assert!(e.contains("missing"), "{e}");
        assert_eq!(format!("{key:?}"), "Secret(…)", "never printed");
    }
}
