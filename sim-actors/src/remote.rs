//! Batched environment stepping served by a sim actor, on `hdmi/sim/<agent>`: over iceoryx2 to
//! clients on the same host, over zenoh to the others (the same bytes either way).
//!
//! Requests start with an op byte: `0` + JSON [`OpenRequest`] (re)creates the session's
//! [`VecEnv`] and answers its observations; `1` + a bulk f32 array of actions (B, 2) steps it and
//! answers a bulk f32 array (B, 6): observation (4), reward, done. Answers start with a status
//! byte (0 ok, 1 error + message).
//!
//! MuJoCo envs are not `Send`, so the iceoryx2 server's thread owns the session: shared-memory
//! requests are answered right there (actions decoded from the request in place, the answer
//! copied once into the loaned response: 1.5 KiB for 64 envs), and zenoh requests reach the same
//! thread through a channel it drains between shared-memory requests.

use std::sync::mpsc;
use std::time::Duration;

use hdmi_shared::transport::bulk::{decode_f32, encode_f32};
use hdmi_shared::transport::shm::{Reply, ShmClient, ShmHandler, ShmServer};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, Route, Service, Topic, TransportError};
use serde::{Deserialize, Serialize};

use crate::env::{ACT_DIM, OBS_DIM};
use crate::{CompiledMaze, VecEnv};

/// Values per env in a step answer: observation, reward, done.
pub const STEP_WIDTH: usize = OBS_DIM + 2;

/// The step service topic of a sim actor.
pub fn sim_topic(agent: &str) -> hdmi_shared::transport::Result<Topic> {
    Topic::new("hdmi/sim")?.join(agent)
}

/// Opens a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenRequest {
    /// Map name.
    pub env: String,
    /// Envs in the batch.
    pub batch: usize,
    /// Seed.
    pub seed: u64,
    /// Threads stepping them.
    pub threads: usize,
}

type Job = (Vec<u8>, mpsc::Sender<Vec<u8>>);

fn answer_error(message: &str) -> Vec<u8> {
    let mut v = vec![1u8];
    v.extend_from_slice(message.as_bytes());
    v
}

fn answer_ok(payload: Vec<u8>) -> Vec<u8> {
    let mut v = Vec::with_capacity(payload.len() + 1);
    v.push(0);
    v.extend_from_slice(&payload);
    v
}

/// The session and the requests it answers.
struct Session {
    env: Option<VecEnv>,
    /// Requests from the zenoh side.
    jobs: mpsc::Receiver<Job>,
}

impl Session {
    fn answer(&mut self, request: &[u8]) -> Vec<u8> {
        let session = &mut self.env;
        match request.split_first() {
            Some((0, json)) => match serde_json::from_slice::<OpenRequest>(json) {
                Ok(open) => match CompiledMaze::by_name(&open.env) {
                    Ok(compiled) if open.batch > 0 => {
                        let env = VecEnv::with_threads(
                            &compiled,
                            open.batch,
                            open.seed,
                            open.threads.max(1),
                        );
                        let obs =
                            encode_f32(&[open.batch as u64, OBS_DIM as u64], &env.observations);
                        *session = Some(env);
                        answer_ok(obs)
                    }
                    Ok(_) => answer_error("batch must be at least 1"),
                    Err(e) => answer_error(&e.to_string()),
                },
                Err(e) => answer_error(&format!("malformed open request: {e}")),
            },
            Some((1, bulk)) => match (session, decode_f32(bulk)) {
                (None, _) => answer_error("no session: open one first"),
                (_, Err(e)) => answer_error(&e.to_string()),
                (Some(env), Ok((shape, actions))) => {
                    if shape != [env.len() as u64, ACT_DIM as u64] {
                        answer_error(&format!(
                            "actions of shape {shape:?}, the session needs [{}, {ACT_DIM}]",
                            env.len()
                        ))
                    } else {
                        env.actions.copy_from_slice(&actions);
                        env.step();
                        let mut out = Vec::with_capacity(env.len() * STEP_WIDTH);
                        for i in 0..env.len() {
                            out.extend_from_slice(
                                &env.observations[i * OBS_DIM..(i + 1) * OBS_DIM],
                            );
                            out.push(env.rewards[i]);
                            out.push(f32::from(env.dones[i]));
                        }
                        answer_ok(encode_f32(&[env.len() as u64, STEP_WIDTH as u64], &out))
                    }
                }
            },
            _ => answer_error("unknown op"),
        }
    }

    /// Answers zenoh requests until the channel is empty; false when it is closed.
    fn drain(&mut self) -> bool {
        loop {
            match self.jobs.try_recv() {
                Ok((request, reply)) => {
                    let answer = self.answer(&request);
                    let _ = reply.send(answer);
                }
                Err(mpsc::TryRecvError::Empty) => return true,
                Err(mpsc::TryRecvError::Disconnected) => return false,
            }
        }
    }
}

impl ShmHandler for Session {
    fn handle(&mut self, request: &[u8]) -> std::result::Result<Reply, String> {
        Ok(Reply::bytes(self.answer(request)))
    }

    fn idle(&mut self) {
        self.drain();
    }
}

/// A running step service; dropping it stops it.
pub struct StepServer {
    _zenoh: Service,
    _shm: ShmServer,
    _bus: Bus,
}

/// Serves batched steps for `agent`, connected to the coordinator at `coordinator`.
pub async fn serve_steps(
    coordinator: &Endpoint,
    agent: &str,
) -> hdmi_shared::transport::Result<StepServer> {
    let topic = sim_topic(agent)?;
    let (tx, rx) = mpsc::channel::<Job>();
    let bus = Bus::open(&BusOptions::client(coordinator.clone(), None)).await?;
    let shm = ShmServer::create_with(&topic, 4096, move || Session { env: None, jobs: rx })?;
    let ztx = std::sync::Mutex::new(tx);
    let zenoh = bus
        .create_bytes_service(&topic, move |request| {
            let tx = ztx.lock().unwrap_or_else(|p| p.into_inner()).clone();
            async move {
                tokio::task::spawn_blocking(move || {
                    let (rtx, rrx) = mpsc::channel();
                    tx.send((request, rtx)).map_err(|_| "the env thread is gone".to_owned())?;
                    rrx.recv().map_err(|_| "the env thread is gone".to_owned())
                })
                .await
                .map_err(|e| e.to_string())?
            }
        })
        .await?;
    Ok(StepServer { _zenoh: zenoh, _shm: shm, _bus: bus })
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

/// A batched-step client (synchronous: it runs on a task's own thread).
pub struct SimClient {
    link: SimLink,
    topic: Topic,
    batch: usize,
    timeout: Duration,
}

/// One step's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct StepBatch {
    /// (B, 4).
    pub observations: Vec<f32>,
    /// (B,).
    pub rewards: Vec<f32>,
    /// (B,): the episode ended and the env was reset.
    pub dones: Vec<bool>,
}

fn unframe(topic: &Topic, bytes: &[u8]) -> hdmi_shared::transport::Result<Vec<f32>> {
    match bytes.split_first() {
        Some((0, bulk)) => Ok(decode_f32(bulk)?.1),
        Some((_, msg)) => Err(TransportError::Remote {
            topic: topic.to_string(),
            message: String::from_utf8_lossy(msg).into_owned(),
        }),
        None => {
            Err(TransportError::Remote { topic: topic.to_string(), message: "empty answer".into() })
        }
    }
}

impl SimClient {
    /// Connects to `agent`'s step service by `route` and opens a session; returns the client and
    /// the first observations (B, 4).
    pub fn open(
        route: Route,
        agent: &str,
        bus: Option<(Bus, tokio::runtime::Handle)>,
        open: &OpenRequest,
    ) -> hdmi_shared::transport::Result<(Self, Vec<f32>)> {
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
        let mut c = Self { link, topic, batch: open.batch, timeout: Duration::from_secs(10) };
        let mut request = vec![0u8];
        request.extend(serde_json::to_vec(open).unwrap_or_default());
        let obs = c.call(&request)?;
        Ok((c, obs))
    }

    fn call(&mut self, request: &[u8]) -> hdmi_shared::transport::Result<Vec<f32>> {
        match &self.link {
            SimLink::Shm(client) => {
                let answer =
                    client.request(request.len(), |b| b.copy_from_slice(request), self.timeout)?;
                unframe(&self.topic, &answer)
            }
            SimLink::Zenoh { bus, runtime } => {
                let answer = runtime.block_on(bus.request_bytes(
                    &self.topic,
                    request.to_vec(),
                    self.timeout,
                ))?;
                unframe(&self.topic, &answer)
            }
        }
    }

    /// Steps every env with its row of `actions` (B, 2).
    pub fn step(&mut self, actions: &[f32]) -> hdmi_shared::transport::Result<StepBatch> {
        let mut request = vec![1u8];
        request.extend(encode_f32(&[self.batch as u64, ACT_DIM as u64], actions));
        let values = self.call(&request)?;
        let mut b = StepBatch {
            observations: Vec::with_capacity(self.batch * OBS_DIM),
            rewards: Vec::with_capacity(self.batch),
            dones: Vec::with_capacity(self.batch),
        };
        for row in values.chunks_exact(STEP_WIDTH) {
            b.observations.extend_from_slice(&row[..OBS_DIM]);
            b.rewards.push(row[OBS_DIM]);
            b.dones.push(row[OBS_DIM + 1] > 0.5);
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_session_opens_steps_and_names_bad_requests() {
        let (tx, rx) = mpsc::channel::<Job>();
        let mut session = Session { env: None, jobs: rx };
        let topic = Topic::new("t").unwrap();
        let e = unframe(&topic, &session.answer(&[1])).unwrap_err().to_string();
        assert!(e.contains("no session"), "{e}");
        let open = OpenRequest { env: "maze2d-umaze".into(), batch: 2, seed: 1, threads: 1 };
        let mut req = vec![0u8];
        req.extend(serde_json::to_vec(&open).unwrap());
        let obs = unframe(&topic, &session.answer(&req)).unwrap();
        assert_eq!(obs.len(), 2 * OBS_DIM);
        let mut step = vec![1u8];
        step.extend(encode_f32(&[2, 2], &[0.5, 0.0, 0.0, -0.5]));
        let out = unframe(&topic, &session.answer(&step)).unwrap();
        assert_eq!(out.len(), 2 * STEP_WIDTH);
        let mut bad = vec![1u8];
        bad.extend(encode_f32(&[3, 2], &[0.0; 6]));
        let e = unframe(&topic, &session.answer(&bad)).unwrap_err().to_string();
        assert!(e.contains("the session needs [2, 2]"), "{e}");
        // Zenoh-side requests are answered when the server thread is idle.
        let (rtx, rrx) = mpsc::channel();
        tx.send((vec![9], rtx)).unwrap();
        assert!(session.drain());
        assert!(
            unframe(&topic, &rrx.recv().unwrap()).unwrap_err().to_string().contains("unknown op")
        );
        drop(tx);
        assert!(!session.drain());
    }
}
