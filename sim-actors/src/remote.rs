//! The sim actor's batched-step server on `hdmi/sim/<agent>` (the protocol and the client are
//! in [`hdmi_shared::sim`], re-exported here).
//!
//! MuJoCo envs are not `Send`, so the iceoryx2 server's thread owns the sessions: shared-memory
//! requests are answered right there (actions decoded from the request in place, the answer
//! copied once into the loaned response: 1.5 KiB for 64 envs), and zenoh requests reach the same
//! thread through a channel it drains between shared-memory requests.

use std::sync::mpsc;

use hdmi_shared::transport::bulk::{decode_f32, encode_f32};
use hdmi_shared::transport::shm::{Reply, ShmHandler, ShmServer};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Service};

pub use hdmi_shared::sim::*;

use crate::{CompiledMaze, VecEnv};

type Job = (Vec<u8>, mpsc::Sender<Vec<u8>>);

/// The most envs one session may hold (each is a MuJoCo model's data: about 30 KB).
pub const MAX_BATCH: usize = 4096;

/// The sessions and the requests they answer.
struct Sessions {
    envs: std::collections::BTreeMap<u64, VecEnv>,
    /// Requests from the zenoh side.
    jobs: mpsc::Receiver<Job>,
}

impl Sessions {
    fn answer(&mut self, request: &[u8]) -> Vec<u8> {
        match Op::parse(request) {
            Some((Op::Open, json)) => match serde_json::from_slice::<OpenRequest>(json) {
                Ok(open) => self.open(&open),
                Err(e) => answer_error(&format!("malformed open request: {e}")),
            },
            Some((Op::Step, rest)) => match session_id(rest) {
                Some((id, bulk)) => self.step(id, bulk),
                None => answer_error("a step request needs a session id"),
            },
            Some((Op::Close, rest)) => match session_id(rest) {
                Some((id, _)) => {
                    self.envs.remove(&id);
                    answer_ok(Vec::new())
                }
                None => answer_error("a close request needs a session id"),
            },
            _ => answer_error("unknown op"),
        }
    }

    fn open(&mut self, open: &OpenRequest) -> Vec<u8> {
        if open.batch == 0 || open.batch > MAX_BATCH {
            return answer_error(&format!("batch {} is not in 1..={MAX_BATCH}", open.batch));
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if open.threads > cores {
            let why = format!("threads {} is more than this host's {cores} cores", open.threads);
            return answer_error(&why);
        }
        if self.envs.len() >= MAX_SESSIONS && !self.envs.contains_key(&open.session) {
            return answer_error(&format!("this sim actor already holds {MAX_SESSIONS} sessions"));
        }
        let compiled = match CompiledMaze::by_name(&open.env) {
            Ok(c) => c,
            Err(e) => return answer_error(&e.to_string()),
        };
        let mut env = VecEnv::with_threads(&compiled, open.batch, open.seed, open.threads.max(1));
        let mut out = Vec::with_capacity(open.batch * STEP_WIDTH);
        let first = env.observations.clone();
        for (e, obs) in env.envs_mut().iter_mut().zip(first.chunks_exact(OBS_DIM)) {
            if open.random_targets {
                e.set_target(None);
            }
            let t = e.target();
            out.extend_from_slice(obs);
            out.extend_from_slice(&[t[0] as f32, t[1] as f32]);
        }
        self.envs.insert(open.session, env);
        answer_ok(encode_f32(&[open.batch as u64, STEP_WIDTH as u64], &out))
    }

    fn step(&mut self, id: u64, bulk: &[u8]) -> Vec<u8> {
        let Some(env) = self.envs.get_mut(&id) else {
            return answer_error(&format!("no session {id}: open it first"));
        };
        let (shape, actions) = match decode_f32(bulk) {
            Ok(v) => v,
            Err(e) => return answer_error(&e.to_string()),
        };
        if shape != [env.len() as u64, ACT_DIM as u64] {
            return answer_error(&format!(
                "actions of shape {shape:?}, the session needs [{}, {ACT_DIM}]",
                env.len()
            ));
        }
        env.actions.copy_from_slice(&actions);
        env.step();
        let mut out = Vec::with_capacity(env.len() * STEP_WIDTH);
        for i in 0..env.len() {
            out.extend_from_slice(&env.observations[i * OBS_DIM..(i + 1) * OBS_DIM]);
            out.push(env.rewards[i]);
            out.push(f32::from(env.dones[i]));
        }
        answer_ok(encode_f32(&[env.len() as u64, STEP_WIDTH as u64], &out))
    }

    /// Answers the zenoh requests waiting (until the channel is empty or closed); returns how
    /// many.
    fn drain(&mut self) -> usize {
        let mut answered = 0;
        while let Ok((request, reply)) = self.jobs.try_recv() {
            let answer = self.answer(&request);
            let _ = reply.send(answer);
            answered += 1;
        }
        answered
    }
}

impl ShmHandler for Sessions {
    fn handle(&mut self, request: &[u8]) -> std::result::Result<Reply, String> {
        Ok(Reply::bytes(self.answer(request)))
    }

    fn idle(&mut self) -> bool {
        self.drain() > 0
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
    security: &LinkSecurity,
    agent: &str,
) -> hdmi_shared::transport::Result<StepServer> {
    let topic = sim_topic(agent)?;
    let (tx, rx) = mpsc::channel::<Job>();
    let bus = Bus::open(&BusOptions::client(coordinator.clone(), security.clone(), None)).await?;
    let shm = ShmServer::create_with(&topic, 4096, move || Sessions {
        envs: Default::default(),
        jobs: rx,
    })?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_open_step_close_and_name_bad_requests() {
        let (tx, rx) = mpsc::channel::<Job>();
        let mut sessions = Sessions { envs: Default::default(), jobs: rx };
        let topic = hdmi_shared::transport::Topic::new("t").unwrap();
        let step = |id: u64, shape: [u64; 2], actions: &[f32]| {
            let mut r = vec![1u8];
            r.extend(id.to_le_bytes());
            r.extend(encode_f32(&shape, actions));
            r
        };
        let e = unframe(&topic, &sessions.answer(&step(7, [2, 2], &[0.0; 4]))).unwrap_err();
        assert!(e.to_string().contains("no session 7"), "{e}");
        let open = |session: u64, random_targets: bool| {
            let o = OpenRequest {
                session,
                env: "maze2d-umaze".into(),
                batch: 2,
                seed: 1,
                threads: 1,
                random_targets,
            };
            let mut req = vec![0u8];
            req.extend(serde_json::to_vec(&o).unwrap());
            req
        };
        let fixed = unframe(&topic, &sessions.answer(&open(7, false))).unwrap();
        assert_eq!(fixed.len(), 2 * STEP_WIDTH);
        // umaze's fixed goal is cell (1, 1); the first observation is where the env was reset.
        let goal = CompiledMaze::by_name("maze2d-umaze").unwrap().maze.goal_xy();
        assert_eq!(&fixed[4..6], &[goal[0] as f32, goal[1] as f32]);
        let first = VecEnv::new(&CompiledMaze::by_name("maze2d-umaze").unwrap(), 2, 1).observations;
        assert_eq!(&fixed[..4], &first[..4]);
        let random = unframe(&topic, &sessions.answer(&open(8, true))).unwrap();
        assert_ne!(&random[4..6], &fixed[4..6], "a random target differs from the fixed goal");
        let out = unframe(&topic, &sessions.answer(&step(7, [2, 2], &[0.5, 0.0, 0.0, -0.5])));
        assert_eq!(out.unwrap().len(), 2 * STEP_WIDTH);
        let e = unframe(&topic, &sessions.answer(&step(7, [3, 2], &[0.0; 6]))).unwrap_err();
        assert!(e.to_string().contains("the session needs [2, 2]"), "{e}");
        // A batch or a thread count past what a host can hold is refused, naming the bound.
        let huge = OpenRequest {
            batch: MAX_BATCH + 1,
            ..serde_json::from_slice(&open(9, false)[1..]).unwrap()
        };
        let e = unframe(
            &topic,
            &sessions.answer(&Op::Open.request(serde_json::to_vec(&huge).unwrap())),
        );
        assert!(e.unwrap_err().to_string().contains("is not in 1..=4096"));
        let busy = OpenRequest { batch: 1, threads: 100_000, ..huge };
        let e = unframe(
            &topic,
            &sessions.answer(&Op::Open.request(serde_json::to_vec(&busy).unwrap())),
        );
        assert!(e.unwrap_err().to_string().contains("threads 100000 is more than"));
        let mut close = vec![2u8];
        close.extend(7u64.to_le_bytes());
        assert!(unframe(&topic, &sessions.answer(&close)).unwrap().is_empty());
        assert_eq!(sessions.envs.keys().copied().collect::<Vec<_>>(), [8]);
        // Zenoh-side requests are answered when the server thread is idle.
        let (rtx, rrx) = mpsc::channel();
        tx.send((vec![9], rtx)).unwrap();
        assert_eq!(sessions.drain(), 1);
        assert!(
            unframe(&topic, &rrx.recv().unwrap()).unwrap_err().to_string().contains("unknown op")
        );
        assert_eq!(sessions.drain(), 0);
        drop(tx);
        assert_eq!(sessions.drain(), 0);
    }
}
