//! The batched-step protocol of sim actors, and its client (`hdmi_sim::remote` has the server,
//! which owns the MuJoCo envs). Clients hold sessions, each a vector env named by a client-chosen
//! u64 (an evaluation task uses its task id), so several clients can share one sim actor. On
//! `hdmi/sim/<agent>`, over iceoryx2 to clients on the same host and zenoh to the others (the same
//! bytes either way), a request is an op byte ([`Op`]), the session (u64 LE), a request number
//! (u64 LE), a 32-byte tag and a body:
//! - [`Op::Open`] + JSON [`OpenRequest`] (re)creates a session and answers a bulk f32 array
//!   (B, obs + target): each env's first observation and its target (Maze2D's goal position; none
//!   for the locomotion bodies); the sizes are the env's [`EnvDims`];
//! - [`Op::Step`] + a bulk f32 array of actions (B, act) steps it and answers a bulk f32 array
//!   (B, 2·obs + 3): observation, reward, done (the episode ended and the env was reset: the
//!   observation is the new episode's first), terminal (it ended in a terminal state, not at the
//!   time limit), and the ended episode's last observation (zeros where it did not end);
//! - [`Op::State`] answers a bulk f32 array (B, nq + nv): each locomotion env's simulator state,
//!   qpos (x included) then qvel, at its current observation (D4RL's `infos/qpos` and
//!   `infos/qvel`); Maze2D sessions refuse it;
//! - [`Op::Snapshot`] answers JSON: each locomotion env's whole state between steps
//!   ([`EnvSnapshot`]);
//! - [`Op::Restore`] + JSON snapshots puts each env of the session back in its snapshot's state
//!   and answers a bulk f32 array (B, obs): their observations. A learner's checkpoint holds its
//!   envs' snapshots, so that a resumed run steps on exactly as the interrupted one would have;
//! - [`Op::Close`] closes it.
//!
//! An answer is a 32-byte tag, a status byte (0 ok, 1 error + message) and the payload.
//!
//! **Who may step a session, and whose answers count.** The tags are HMACs under the client's
//! ticket for its sessions on that sim actor ([`crate::auth::TicketScope::SimSessions`]), which the
//! coordinator hands to registered agents with the list of sim actors and which never crosses the
//! wire. So a session answers only the client that opened it, each request once (its number
//! grows; an open's is the client's clock in ms, so an old open is refused too), and the client
//! takes only answers made with the same ticket: a process that answers the sim actor's topic
//! beside it cannot pass its own observations off as the sim actor's. Where the coordinator issues
//! no tickets (`--insecure`), tags are zeros and nothing is checked.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::auth::Secret;
use crate::body::Body;
use crate::transport::bulk::{decode_f32, encode_f32};
use crate::transport::shm::ShmClient;
use crate::transport::{Bus, Result, Route, Topic, TransportError, unframe};

/// Maze2D observation size: position and velocity.
pub const OBS_DIM: usize = 4;
/// Maze2D action size.
pub const ACT_DIM: usize = 2;

/// The sizes of one env of a session.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvDims {
    /// Values per observation.
    pub obs: usize,
    /// Values per action.
    pub act: usize,
    /// Values per target (Maze2D's goal position; 0 for the locomotion bodies).
    pub target: usize,
    /// Values per simulator state, qpos then qvel ([`Op::State`]; 0 for Maze2D, which has no
    /// state op).
    pub state: usize,
}

impl EnvDims {
    /// The sizes of the env `name`: a locomotion body's, else a Maze2D map's (a name that is
    /// neither is refused by the sim actor when the session opens).
    pub fn of(name: &str) -> Self {
        match Body::by_name(name) {
            Some(body) => {
                let (nq, nv, _) = body.model_dims();
                Self { obs: body.obs_dim(), act: body.act_dim(), target: 0, state: nq + nv }
            }
            None => Self { obs: OBS_DIM, act: ACT_DIM, target: 2, state: 0 },
        }
    }

    /// Values per env in an open answer: the first observation, the target.
    pub fn open_width(self) -> usize {
        self.obs + self.target
    }

    /// Values per env in a step answer: observation, reward, done, terminal, final observation.
    pub fn step_width(self) -> usize {
        2 * self.obs + 3
    }
}

/// Parent topic of the sim actors' step services.
pub const SIM: &str = "hdmi/sim";

/// The step service topic of a sim actor.
pub fn sim_topic(agent: &str) -> Result<Topic> {
    Topic::new(SIM)?.join(agent)
}

/// The session a task's attempt opens for `purpose` (0, 1, …: an evaluation's episodes, a
/// learner's envs and its evaluations): a retry opens sessions of its own, so it never waits for
/// the dead attempt's to be given up.
pub fn task_session(task_id: u64, attempt: u32, purpose: u8) -> u64 {
    (task_id << 24) ^ (u64::from(attempt) << 8) ^ u64::from(purpose)
}

/// At most this many sessions live at once on one sim actor.
pub const MAX_SESSIONS: usize = 64;

/// Opens a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenRequest {
    /// The session's name (an open by the same client replaces it).
    pub session: u64,
    /// The opening agent's id: its ticket, the key of every request and answer of the session,
    /// is for this id's sessions.
    pub client: String,
    /// Env name: a Maze2D map or a locomotion body.
    pub env: String,
    /// Envs in the batch.
    pub batch: usize,
    /// Seed.
    pub seed: u64,
    /// Threads stepping them.
    pub threads: usize,
    /// Draw each env's target at random (D4RL `set_target()`: Diffuser's Multi2D protocol)
    /// instead of the map's fixed goal. The target is drawn once, when the session opens. Maze2D
    /// only.
    #[serde(default)]
    pub random_targets: bool,
}

/// A locomotion env's whole state between two steps: what its next steps depend on (MuJoCo's
/// positions, velocities and solver warm start; the episode clock; the reset noise's stream).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSnapshot {
    /// qpos.
    pub qpos: Vec<f64>,
    /// qvel.
    pub qvel: Vec<f64>,
    /// MuJoCo's `qacc_warmstart`, where the next step's constraint solver starts.
    pub qacc_warmstart: Vec<f64>,
    /// Steps since the episode's reset.
    pub elapsed: usize,
    /// The reset-noise RNG (ChaCha8): its seed, stream and word position.
    pub rng_seed: [u8; 32],
    /// Its stream.
    pub rng_stream: u64,
    /// Its word position.
    pub rng_word_pos: u128,
}

/// A request's op byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    /// Open (or re-create) a session.
    Open = 0,
    /// Step a session.
    Step = 1,
    /// Close a session.
    Close = 2,
    /// Read a locomotion session's simulator states.
    State = 3,
    /// Snapshot a locomotion session's envs.
    Snapshot = 4,
    /// Restore a locomotion session's envs from snapshots.
    Restore = 5,
}

/// Bytes of a request before its body: op, session, request number, tag.
const REQUEST_HEAD: usize = 1 + 8 + 8 + 32;
/// Bytes of an answer's tag.
const TAG: usize = 32;
/// Opens whose request number (the client's clock, ms) is further than this from ours are
/// refused.
pub const OPEN_WINDOW_MS: u64 = 60 * 1000;

impl Op {
    /// The request of this op on `session`, number `seq`, with `body`, tagged with `key`.
    pub fn request(
        self,
        key: Option<&Secret>,
        topic: &Topic,
        session: u64,
        seq: u64,
        body: &[u8],
    ) -> Vec<u8> {
        let (op, n) = ([self as u8], numbers(session, seq));
        let tag = key.map_or([0; 32], |k| k.tag(&request_parts(topic, &op, &n, body)));
        let mut v = Vec::with_capacity(REQUEST_HEAD + body.len());
        v.push(self as u8);
        v.extend_from_slice(&n);
        v.extend_from_slice(&tag);
        v.extend_from_slice(body);
        v
    }

    fn from_byte(op: u8) -> Option<Self> {
        Some(match op {
            0 => Self::Open,
            1 => Self::Step,
            2 => Self::Close,
            3 => Self::State,
            4 => Self::Snapshot,
            5 => Self::Restore,
            _ => return None,
        })
    }
}

/// What a request's tag covers.
fn request_parts<'a>(
    topic: &'a Topic,
    op: &'a [u8; 1],
    numbers: &'a [u8; 16],
    body: &'a [u8],
) -> [&'a [u8]; 5] {
    [b"sim-request", topic.as_str().as_bytes(), op, numbers, body]
}

/// A request as the sim actor reads it.
#[derive(Debug)]
pub struct Request<'a> {
    /// What it asks.
    pub op: Op,
    /// The session.
    pub session: u64,
    /// Its number: higher than the session's last one.
    pub seq: u64,
    tag: &'a [u8],
    /// The op's body.
    pub body: &'a [u8],
}

impl<'a> Request<'a> {
    /// Reads a request; `None` for a short one or an unknown op.
    pub fn parse(bytes: &'a [u8]) -> Option<Self> {
        let (head, body) = bytes.split_at_checked(REQUEST_HEAD)?;
        let op = Op::from_byte(head[0])?;
        let number = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or_default());
        let (session, seq) = (number(&head[1..9]), number(&head[9..17]));
        Some(Self { op, session, seq, tag: &head[17..], body })
    }

    /// Whether its tag is `key`'s (any tag, without a key).
    pub fn signed_with(&self, key: Option<&Secret>, topic: &Topic) -> bool {
        let Some(key) = key else { return true };
        let (op, n) = ([self.op as u8], numbers(self.session, self.seq));
        key.check_tag(&request_parts(topic, &op, &n, self.body), self.tag)
    }
}

fn answer_parts<'a>(topic: &'a Topic, numbers: &'a [u8; 16], status: &'a [u8]) -> [&'a [u8]; 4] {
    [b"sim-answer", topic.as_str().as_bytes(), numbers, status]
}

/// A session and a request number as they travel (LE).
fn numbers(session: u64, seq: u64) -> [u8; 16] {
    let mut v = [0u8; 16];
    v[..8].copy_from_slice(&session.to_le_bytes());
    v[8..].copy_from_slice(&seq.to_le_bytes());
    v
}

/// The answer to request `seq` of `session`: `status` ([`answer_ok`] or [`answer_error`]) tagged
/// with `key`.
pub fn answer(
    key: Option<&Secret>,
    topic: &Topic,
    session: u64,
    seq: u64,
    status: Vec<u8>,
) -> Vec<u8> {
    let n = numbers(session, seq);
    let tag = key.map_or([0; 32], |k| k.tag(&answer_parts(topic, &n, &status)));
    let mut v = Vec::with_capacity(TAG + status.len());
    v.extend_from_slice(&tag);
    v.extend_from_slice(&status);
    v
}

/// An answer's status and payload if `key` tagged it for request `seq` of `session` (any tag,
/// without a key); else `Err` with what it says.
pub fn checked_answer<'a>(
    key: Option<&Secret>,
    topic: &Topic,
    session: u64,
    seq: u64,
    bytes: &'a [u8],
) -> std::result::Result<&'a [u8], String> {
    let Some((tag, status)) = bytes.split_at_checked(TAG) else {
        return Err("an answer shorter than its tag".into());
    };
    match key {
        Some(k) if !k.check_tag(&answer_parts(topic, &numbers(session, seq), status), tag) => {
            let says = match status.split_first() {
                Some((0, _)) => "ok".to_owned(),
                Some((_, msg)) => String::from_utf8_lossy(msg).into_owned(),
                None => "nothing".to_owned(),
            };
            Err(format!("an answer not made with this session's ticket, saying: {says}"))
        }
        _ => Ok(status),
    }
}

/// The answer status of an error, followed by its message.
pub fn answer_error(message: &str) -> Vec<u8> {
    let mut v = vec![1u8];
    v.extend_from_slice(message.as_bytes());
    v
}

/// The answer status of success, followed by the payload.
pub fn answer_ok(payload: Vec<u8>) -> Vec<u8> {
    let mut v = Vec::with_capacity(payload.len() + 1);
    v.push(0);
    v.extend_from_slice(&payload);
    v
}

/// The key of a client's sessions on a sim actor: its ticket (hex, from the coordinator's list of
/// sim actors) as a key; `None` for the empty ticket of an insecure coordinator.
pub fn ticket_key(ticket: &str) -> Result<Option<Secret>> {
    if ticket.is_empty() {
        return Ok(None);
    }
    Secret::from_hex(ticket).map(Some).ok_or_else(|| TransportError::Invalid {
        what: "sim ticket",
        value: format!("{} characters", ticket.len()),
        reason: "not 64 hex digits".into(),
    })
}

/// How a [`SimClient`] reaches its sim actor.
pub enum SimLink {
    /// iceoryx2 (same host).
    Shm(ShmClient),
    /// zenoh, driven from synchronous code through a runtime handle.
    Zenoh {
        /// A session connected to the coordinator.
        bus: Bus,
        /// The runtime to drive it on.
        runtime: tokio::runtime::Handle,
    },
}

/// A batched-step client of one session (synchronous: it runs on a task's own thread). Dropping
/// it closes the session.
pub struct SimClient {
    link: SimLink,
    topic: Topic,
    session: u64,
    /// The session's key: the client's ticket for its sessions there.
    key: Option<Secret>,
    /// The last request's number.
    seq: std::cell::Cell<u64>,
    batch: usize,
    dims: EnvDims,
    timeout: Duration,
}

/// A session's first observations and targets.
#[derive(Clone, Debug, PartialEq)]
pub struct Opened {
    /// (B, obs).
    pub observations: Vec<f32>,
    /// (B, target): each env's goal position (Maze2D; empty for the locomotion bodies).
    pub targets: Vec<f32>,
}

/// One step's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct StepBatch {
    /// (B, obs): where an episode ended, the new episode's first observation.
    pub observations: Vec<f32>,
    /// (B,).
    pub rewards: Vec<f32>,
    /// (B,): the episode ended and the env was reset.
    pub dones: Vec<bool>,
    /// (B,): the episode ended in a terminal state (not at the time limit).
    pub terminals: Vec<bool>,
    /// (B, obs): the ended episode's last observation (zeros where `dones` is false).
    pub final_observations: Vec<f32>,
}

/// An answer's payload as a bulk f32 array.
fn values(payload: &[u8]) -> Result<Vec<f32>> {
    if payload.is_empty() {
        return Ok(Vec::new());
    }
    Ok(decode_f32(payload)?.1)
}

impl SimClient {
    /// Connects to `agent`'s step service by `route` and opens the session `open` names, with
    /// `ticket`: the coordinator's for `open.client`'s sessions there (empty from an insecure
    /// coordinator).
    pub fn open(
        route: Route,
        agent: &str,
        bus: Option<(Bus, tokio::runtime::Handle)>,
        open: &OpenRequest,
        ticket: &str,
    ) -> Result<(Self, Opened)> {
        let topic = sim_topic(agent)?;
        let link = match (route, bus) {
            (Route::SharedMemory, _) => SimLink::Shm(ShmClient::open(&topic, 4096)?),
            (Route::Network, Some((bus, runtime))) => SimLink::Zenoh { bus, runtime },
            (Route::Network, None) => {
                return Err(TransportError::Backend {
                    topic: topic.to_string(),
                    reason: "the network route needs a zenoh session".into(),
                });
            }
        };
        let dims = EnvDims::of(&open.env);
        // An open's number is our clock: the sim actor refuses old ones.
        let c = Self {
            link,
            topic,
            session: open.session,
            key: ticket_key(ticket)?,
            seq: std::cell::Cell::new(crate::auth::now_ms().saturating_sub(1)),
            batch: open.batch,
            dims,
            timeout: Duration::from_secs(10),
        };
        let values = c.call(Op::Open, &serde_json::to_vec(open).unwrap_or_default())?;
        c.check_len(&values, dims.open_width())?;
        let mut opened = Opened {
            observations: Vec::with_capacity(open.batch * dims.obs),
            targets: Vec::with_capacity(open.batch * dims.target),
        };
        for row in values.chunks_exact(dims.open_width()) {
            opened.observations.extend_from_slice(&row[..dims.obs]);
            opened.targets.extend_from_slice(&row[dims.obs..]);
        }
        Ok((c, opened))
    }

    /// Refuses an answer that is not `width` values for each env of the batch.
    fn check_len(&self, values: &[f32], width: usize) -> Result<()> {
        if values.len() == self.batch * width {
            return Ok(());
        }
        Err(TransportError::Decode {
            topic: self.topic.to_string(),
            reason: format!(
                "the answer holds {} values, not {} envs × {width}",
                values.len(),
                self.batch
            ),
        })
    }

    /// Sends the next request of `op` and hands `read` its answer's payload (in place, from
    /// shared memory), once the answer is found to be the sim actor's.
    fn exchange<T>(&self, op: Op, body: &[u8], read: impl FnOnce(&[u8]) -> Result<T>) -> Result<T> {
        let seq = self.seq.get() + 1;
        self.seq.set(seq);
        let (key, topic, session) = (self.key.as_ref(), &self.topic, self.session);
        let request = op.request(key, topic, session, seq, body);
        let checked = |bytes: &[u8]| -> Result<T> {
            let status = checked_answer(key, topic, session, seq, bytes)
                .map_err(|reason| TransportError::Decode { topic: topic.to_string(), reason })?;
            read(unframe(topic, status)?)
        };
        match &self.link {
            SimLink::Shm(client) => checked(&client.request(
                request.len(),
                |b| b.copy_from_slice(&request),
                self.timeout,
            )?),
            SimLink::Zenoh { bus, runtime } => {
                // Whoever else answers this topic, the answer taken is the one made with our key.
                let genuine =
                    |bytes: &[u8]| checked_answer(key, topic, session, seq, bytes).is_ok();
                let answer = runtime.block_on(bus.request_bytes_genuine(
                    topic,
                    request,
                    self.timeout,
                    genuine,
                ))?;
                checked(&answer)
            }
        }
    }

    /// A request's answer, as a bulk f32 array.
    fn call(&self, op: Op, body: &[u8]) -> Result<Vec<f32>> {
        self.exchange(op, body, values)
    }

    /// Envs in the session.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// The sizes of the session's envs.
    pub fn dims(&self) -> EnvDims {
        self.dims
    }

    /// Each env's simulator state at its current observation, (B, nq + nv): qpos (x included),
    /// then qvel (locomotion sessions only).
    pub fn states(&self) -> Result<Vec<f32>> {
        let values = self.call(Op::State, &[])?;
        self.check_len(&values, self.dims.state)?;
        Ok(values)
    }

    /// Each env's [`EnvSnapshot`] (locomotion sessions only).
    pub fn snapshot(&self) -> Result<Vec<EnvSnapshot>> {
        let bytes = self.exchange(Op::Snapshot, &[], |payload| Ok(payload.to_vec()))?;
        let snapshots: Vec<EnvSnapshot> = serde_json::from_slice(&bytes).map_err(|e| {
            TransportError::Decode { topic: self.topic.to_string(), reason: e.to_string() }
        })?;
        if snapshots.len() != self.batch {
            return Err(TransportError::Decode {
                topic: self.topic.to_string(),
                reason: format!("{} snapshots for {} envs", snapshots.len(), self.batch),
            });
        }
        Ok(snapshots)
    }

    /// Puts each env back in its snapshot's state; returns their observations (B, obs).
    pub fn restore(&mut self, snapshots: &[EnvSnapshot]) -> Result<Vec<f32>> {
        let json = serde_json::to_vec(snapshots).unwrap_or_default();
        let values = self.call(Op::Restore, &json)?;
        self.check_len(&values, self.dims.obs)?;
        Ok(values)
    }

    /// Steps every env with its row of `actions` (B, act).
    pub fn step(&mut self, actions: &[f32]) -> Result<StepBatch> {
        let (n, obs) = (self.batch, self.dims.obs);
        let actions = encode_f32(&[n as u64, self.dims.act as u64], actions);
        let values = self.call(Op::Step, &actions)?;
        self.check_len(&values, self.dims.step_width())?;
        let mut b = StepBatch {
            observations: Vec::with_capacity(n * obs),
            rewards: Vec::with_capacity(n),
            dones: Vec::with_capacity(n),
            terminals: Vec::with_capacity(n),
            final_observations: Vec::with_capacity(n * obs),
        };
        for row in values.chunks_exact(self.dims.step_width()) {
            b.observations.extend_from_slice(&row[..obs]);
            b.rewards.push(row[obs]);
            b.dones.push(row[obs + 1] > 0.5);
            b.terminals.push(row[obs + 2] > 0.5);
            b.final_observations.extend_from_slice(&row[obs + 3..]);
        }
        Ok(b)
    }
}

impl Drop for SimClient {
    fn drop(&mut self) {
        let _ = self.call(Op::Close, &[]);
    }
}
