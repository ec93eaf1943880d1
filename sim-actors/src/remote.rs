//! The sim actor's batched-step server on `hdmi/sim/<agent>` (the protocol and the client are
//! in [`hdmi_shared::sim`], re-exported here).
//!
//! MuJoCo envs are not `Send`, so the iceoryx2 server's thread owns the sessions: shared-memory
//! requests are answered right there (actions decoded from the request in place, the answer
//! copied once into the loaned response: 1.5 KiB for 64 envs), and zenoh requests reach the same
//! thread through a channel it drains between shared-memory requests.

use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use hdmi_shared::auth::{AgentSession, Secret, TicketScope};
use hdmi_shared::transport::bulk::{decode_f32, encode_f32};
use hdmi_shared::transport::shm::{Reply, ShmHandler, ShmServer};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Service, Topic};

pub use hdmi_shared::sim::*;

use crate::locomotion::{Body, CompiledBody, LocomotionEnv};
use crate::vec_env::Steppable;
use crate::{CompiledMaze, Maze2dEnv, VecEnv};

type Job = (Vec<u8>, mpsc::Sender<Vec<u8>>);

/// The most envs one session may hold (each is a MuJoCo model's data: about 30 KB).
pub const MAX_BATCH: usize = 4096;

/// How long a session goes unused before another client's open may replace it (an evaluation
/// steps its session every few milliseconds while it lives).
const ABANDONED_AFTER: Duration = Duration::from_secs(30);

/// A session's envs: a Maze2D map's or a locomotion body's.
enum Batch {
    Maze(VecEnv<Maze2dEnv>),
    Body(VecEnv<LocomotionEnv>),
}

impl Batch {
    /// Opens `open`'s envs; the answer is each env's first observation and target.
    fn open(open: &OpenRequest) -> Result<(Self, Vec<f32>), String> {
        let threads = open.threads.max(1);
        if let Some(body) = Body::by_name(&open.env) {
            if open.random_targets {
                return Err(format!("random_targets is for Maze2D maps; {body} has no target"));
            }
            let compiled = CompiledBody::load(body).map_err(|e| e.to_string())?;
            let env = VecEnv::locomotion(&compiled, open.batch, open.seed, threads);
            let first = env.observations.clone();
            return Ok((Batch::Body(env), first));
        }
        let compiled = CompiledMaze::by_name(&open.env).map_err(|e| e.to_string())?;
        let mut env = VecEnv::with_threads(&compiled, open.batch, open.seed, threads);
        let mut out = Vec::with_capacity(open.batch * (OBS_DIM + 2));
        let first = env.observations.clone();
        for (e, obs) in env.envs_mut().iter_mut().zip(first.chunks_exact(OBS_DIM)) {
            if open.random_targets {
                e.set_target(None);
            }
            let t = e.target();
            out.extend_from_slice(obs);
            out.extend_from_slice(&[t[0] as f32, t[1] as f32]);
        }
        Ok((Batch::Maze(env), out))
    }

    /// Steps with `actions` of `shape`; the answer's rows are [`EnvDims::step_width`] wide.
    fn step(&mut self, shape: &[u64], actions: &[f32]) -> Result<Vec<f32>, String> {
        match self {
            Batch::Maze(env) => step_answer(env, shape, actions),
            Batch::Body(env) => step_answer(env, shape, actions),
        }
    }

    /// The locomotion envs, or the error a Maze2D session answers `op` with.
    fn bodies(&mut self, op: &str) -> Result<&mut VecEnv<LocomotionEnv>, String> {
        match self {
            Batch::Body(env) => Ok(env),
            Batch::Maze(_) => {
                Err(format!("the {op} op is for locomotion sessions; Maze2D has none"))
            }
        }
    }

    /// Each env's snapshot, as JSON.
    fn snapshot(&mut self) -> Result<Vec<u8>, String> {
        let env = self.bodies("snapshot")?;
        let snapshots: Vec<EnvSnapshot> = env.envs().iter().map(LocomotionEnv::snapshot).collect();
        serde_json::to_vec(&snapshots).map_err(|e| e.to_string())
    }

    /// Restores each env from the JSON `snapshots`; the answer is their observations.
    fn restore(&mut self, snapshots: &[u8]) -> Result<Vec<u8>, String> {
        let env = self.bodies("restore")?;
        let snapshots: Vec<EnvSnapshot> =
            serde_json::from_slice(snapshots).map_err(|e| format!("malformed snapshots: {e}"))?;
        if snapshots.len() != env.len() {
            return Err(format!(
                "{} snapshots for a session of {} envs",
                snapshots.len(),
                env.len()
            ));
        }
        for (e, s) in env.envs_mut().iter_mut().zip(&snapshots) {
            e.restore(s).map_err(|e| e.to_string())?;
        }
        env.refresh_observations();
        Ok(encode_f32(&[env.len() as u64, env.obs_dim() as u64], &env.observations))
    }

    /// Each env's qpos then qvel, as f32 (D4RL's `infos/qpos`, `infos/qvel`).
    fn states(&mut self) -> Result<Vec<u8>, String> {
        let env = self.bodies("state")?;
        let mut out = Vec::new();
        for e in env.envs() {
            out.extend(e.qpos().iter().chain(e.qvel()).map(|&v| v as f32));
        }
        let n = env.len();
        Ok(encode_f32(&[n as u64, (out.len() / n.max(1)) as u64], &out))
    }
}

/// Steps `env` with `actions` (checked against its shape) and lays out the answer: per env the
/// observation, reward, done, terminal and final observation.
fn step_answer<E: Steppable>(
    env: &mut VecEnv<E>,
    shape: &[u64],
    actions: &[f32],
) -> Result<Vec<f32>, String> {
    let (n, obs, act) = (env.len(), env.obs_dim(), env.act_dim());
    if shape != [n as u64, act as u64] {
        return Err(format!("actions of shape {shape:?}, the session needs [{n}, {act}]"));
    }
    env.actions.copy_from_slice(actions);
    env.step();
    let mut out = Vec::with_capacity(n * (2 * obs + 3));
    for i in 0..n {
        out.extend_from_slice(&env.observations[i * obs..(i + 1) * obs]);
        out.extend_from_slice(&[env.rewards[i], env.dones[i].into(), env.terminals[i].into()]);
        if env.dones[i] == 1 {
            out.extend_from_slice(&env.final_observations[i * obs..(i + 1) * obs]);
        } else {
            out.extend(std::iter::repeat_n(0.0, obs));
        }
    }
    Ok(out)
}

/// A session's client, the key of its requests and answers, its last request, when it was last
/// used, and its envs.
struct Held {
    client: String,
    key: Option<Secret>,
    seq: u64,
    used: Instant,
    batch: Batch,
}

/// The sessions and the requests they answer.
struct Sessions {
    envs: std::collections::BTreeMap<u64, Held>,
    /// How long a session must go unused before another client may replace it (its client is
    /// presumed gone: a retried evaluation reopens its task's session).
    abandoned_after: Duration,
    /// Requests from the zenoh side.
    jobs: mpsc::Receiver<Job>,
    /// This sim actor's session with the coordinator, which makes the clients' tickets.
    agent: Arc<AgentSession>,
    /// The step service's topic (in every tag).
    topic: Topic,
}

impl Sessions {
    fn answer(&mut self, request: &[u8]) -> Vec<u8> {
        let Some(req) = Request::parse(request) else {
            return answer(None, &self.topic, 0, 0, answer_error("unknown op or short request"));
        };
        match req.op {
            Op::Open => self.open(&req),
            _ => self.on_session(&req),
        }
    }

    /// Answers a request of an open session, if its client made it, and only once.
    fn on_session(&mut self, req: &Request) -> Vec<u8> {
        let (id, topic) = (req.session, &self.topic);
        let unknown = || {
            let why = format!("no session {id} with this key: open it first");
            answer(None, topic, id, req.seq, answer_error(&why))
        };
        // The same answer for an unknown session and a wrong key: a guesser learns nothing of
        // which ids are open.
        let Some(held) = self.envs.get_mut(&id) else { return unknown() };
        if !req.signed_with(held.key.as_ref(), topic) {
            return unknown();
        }
        let reply = |status| answer(held.key.as_ref(), topic, id, req.seq, status);
        if req.seq <= held.seq {
            return reply(answer_error("this request was seen before (a replay)"));
        }
        held.seq = req.seq;
        held.used = Instant::now();
        let status = match req.op {
            Op::Step => step(&mut held.batch, req.body),
            Op::State => ok_or_error(held.batch.states()),
            Op::Snapshot => ok_or_error(held.batch.snapshot()),
            Op::Restore => ok_or_error(held.batch.restore(req.body)),
            Op::Close | Op::Open => answer_ok(Vec::new()),
        };
        let answered = answer(held.key.as_ref(), topic, id, req.seq, status);
        if req.op == Op::Close {
            self.envs.remove(&id);
        }
        answered
    }

    fn open(&mut self, req: &Request) -> Vec<u8> {
        let topic = &self.topic;
        let open = match serde_json::from_slice::<OpenRequest>(req.body) {
            Ok(open) if open.session == req.session => open,
            Ok(_) => {
                let why = "the open request names another session than its frame";
                return answer(None, topic, req.session, req.seq, answer_error(why));
            }
            Err(e) => {
                let why = format!("malformed open request: {e}");
                return answer(None, topic, req.session, req.seq, answer_error(&why));
            }
        };
        let key = self.agent.ticket_key(TicketScope::SimSessions(&open.client));
        if !req.signed_with(key.as_ref(), topic) {
            let why = format!(
                "no valid ticket for the sim sessions of {} (ask the coordinator for the sim \
                 actors)",
                open.client
            );
            return answer(None, topic, req.session, req.seq, answer_error(&why));
        }
        let status = self.create(&open, req.seq, key.clone());
        answer(key.as_ref(), &self.topic, req.session, req.seq, status)
    }

    /// Opens `open`'s envs (its request number `seq`, its key `key`); the answer's status.
    fn create(&mut self, open: &OpenRequest, seq: u64, key: Option<Secret>) -> Vec<u8> {
        if hdmi_shared::auth::now_ms().abs_diff(seq) > OPEN_WINDOW_MS {
            return answer_error(
                "the open is more than a minute old (or ahead): a replay, or is the clock right?",
            );
        }
        if let Some(held) = self.envs.get(&open.session) {
            if held.client != open.client && held.used.elapsed() < self.abandoned_after {
                return answer_error(&format!(
                    "session {} is held by another client",
                    open.session
                ));
            }
            if held.client == open.client && seq <= held.seq {
                return answer_error("this request was seen before (a replay)");
            }
        }
        if open.batch == 0 || open.batch > MAX_BATCH {
            return answer_error(&format!("batch {} is not in 1..={MAX_BATCH}", open.batch));
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if open.threads > cores {
            let why = format!("threads {} is more than this host's {cores} cores", open.threads);
            return answer_error(&why);
        }
        if self.envs.len() >= MAX_SESSIONS && !self.envs.contains_key(&open.session) {
            // Sessions their clients gave up on (a killed attempt's) make room first.
            let abandoned_after = self.abandoned_after;
            self.envs.retain(|_, held| held.used.elapsed() < abandoned_after);
        }
        if self.envs.len() >= MAX_SESSIONS && !self.envs.contains_key(&open.session) {
            return answer_error(&format!("this sim actor already holds {MAX_SESSIONS} sessions"));
        }
        let (batch, out) = match Batch::open(open) {
            Ok(opened) => opened,
            Err(e) => return answer_error(&e),
        };
        let width = out.len() / open.batch;
        let client = open.client.clone();
        self.envs.insert(open.session, Held { client, key, seq, used: Instant::now(), batch });
        answer_ok(encode_f32(&[open.batch as u64, width as u64], &out))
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

fn ok_or_error(payload: Result<Vec<u8>, String>) -> Vec<u8> {
    match payload {
        Ok(payload) => answer_ok(payload),
        Err(e) => answer_error(&e),
    }
}

/// Steps `batch` with the bulk actions `bulk`; the answer's status.
fn step(batch: &mut Batch, bulk: &[u8]) -> Vec<u8> {
    let (shape, actions) = match decode_f32(bulk) {
        Ok(v) => v,
        Err(e) => return answer_error(&e.to_string()),
    };
    match batch.step(&shape, &actions) {
        Ok(out) => {
            let n = shape[0];
            answer_ok(encode_f32(&[n, out.len() as u64 / n.max(1)], &out))
        }
        Err(e) => answer_error(&e),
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

/// Serves batched steps for the agent of `session`, connected to the coordinator at
/// `coordinator`: to the clients that hold tickets of that session.
pub async fn serve_steps(
    coordinator: &Endpoint,
    security: &LinkSecurity,
    session: Arc<AgentSession>,
) -> hdmi_shared::transport::Result<StepServer> {
    let topic = sim_topic(session.agent())?;
    let (tx, rx) = mpsc::channel::<Job>();
    let bus = Bus::open(&BusOptions::client(coordinator.clone(), security.clone(), None)).await?;
    let service = topic.clone();
    let shm = ShmServer::create_with(&topic, 4096, move || Sessions {
        envs: Default::default(),
        abandoned_after: ABANDONED_AFTER,
        jobs: rx,
        agent: session,
        topic: service,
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
    use hdmi_shared::auth::{Audience, Gate};

    /// One client's requests of one session, tagged with its ticket as [`SimClient`] tags them.
    struct Asker {
        key: Option<Secret>,
        client: String,
        session: u64,
        seq: u64,
    }

    impl Asker {
        fn new(gate: &Gate, client: &str, session: u64) -> Self {
            let ticket = gate.ticket("sim-t", TicketScope::SimSessions(client));
            let key = hdmi_shared::sim::ticket_key(&ticket).unwrap();
            Self { key, client: client.into(), session, seq: hdmi_shared::auth::now_ms() }
        }

        fn open_request(&self, env: &str, random_targets: bool) -> OpenRequest {
            OpenRequest {
                session: self.session,
                client: self.client.clone(),
                env: env.into(),
                batch: 2,
                seed: 1,
                threads: 1,
                random_targets,
            }
        }

        /// The next request of `op` with `body`.
        fn request(&mut self, op: Op, body: &[u8]) -> Vec<u8> {
            self.seq += 1;
            op.request(self.key.as_ref(), &topic(), self.session, self.seq, body)
        }

        /// Its answer's payload, checked to be made with our ticket, or the error it says.
        fn read(&self, answer: &[u8]) -> Result<Vec<u8>, String> {
            let status = hdmi_shared::sim::checked_answer(
                self.key.as_ref(),
                &topic(),
                self.session,
                self.seq,
                answer,
            )?;
            match status.split_first() {
                Some((0, payload)) => Ok(payload.to_vec()),
                Some((_, msg)) => Err(String::from_utf8_lossy(msg).into_owned()),
                None => Err("empty".into()),
            }
        }

        fn ask(&mut self, s: &mut Sessions, op: Op, body: &[u8]) -> Result<Vec<u8>, String> {
            let request = self.request(op, body);
            self.read(&s.answer(&request))
        }

        fn values(&mut self, s: &mut Sessions, op: Op, body: &[u8]) -> Result<Vec<f32>, String> {
            let payload = self.ask(s, op, body)?;
            Ok(if payload.is_empty() { Vec::new() } else { decode_f32(&payload).unwrap().1 })
        }

        fn open(&mut self, s: &mut Sessions, env: &str, random: bool) -> Result<Vec<f32>, String> {
            let o = serde_json::to_vec(&self.open_request(env, random)).unwrap();
            self.values(s, Op::Open, &o)
        }

        fn step(
            &mut self,
            s: &mut Sessions,
            shape: [u64; 2],
            a: &[f32],
        ) -> Result<Vec<f32>, String> {
            self.values(s, Op::Step, &encode_f32(&shape, a))
        }
    }

    fn topic() -> Topic {
        sim_topic("sim-t").unwrap()
    }

    fn sessions_of(agent: Arc<AgentSession>, jobs: mpsc::Receiver<Job>) -> Sessions {
        let abandoned_after = Duration::from_secs(3600);
        Sessions { envs: Default::default(), abandoned_after, jobs, agent, topic: topic() }
    }

    /// A sim actor's sessions, its agent session registered with `gate` as the coordinator does.
    fn sessions(gate: &Gate, key: Secret) -> (Sessions, mpsc::Sender<Job>) {
        let agent = AgentSession::new("sim-t", Some(key));
        let register = Topic::new("hdmi/coord/register").unwrap();
        let (sealed, pending) = agent.seal_registration(&register, &());
        gate.open::<()>(&register, Audience::Registering, &sealed).unwrap();
        agent.establish(pending, gate.register("sim-t", &sealed).as_deref());
        let (tx, rx) = mpsc::channel::<Job>();
        (sessions_of(agent, rx), tx)
    }

    #[test]
    fn sessions_open_step_close_and_name_bad_requests() {
        let key = Secret::random().unwrap();
        let gate = Gate::new(Some(key.clone()), None);
        let (mut sessions, tx) = sessions(&gate, key);
        let s = &mut sessions;
        let (mut c7, mut c8) = (Asker::new(&gate, "c1", 7), Asker::new(&gate, "c1", 8));
        let e = c7.step(s, [2, 2], &[0.0; 4]).unwrap_err();
        assert!(e.contains("no session 7"), "{e}");
        let maze = EnvDims::of("maze2d-umaze");
        let fixed = c7.open(s, "maze2d-umaze", false).unwrap();
        assert_eq!(fixed.len(), 2 * maze.open_width());
        // umaze's fixed goal is cell (1, 1); the first observation is where the env was reset.
        let goal = CompiledMaze::by_name("maze2d-umaze").unwrap().maze.goal_xy();
        assert_eq!(&fixed[4..6], &[goal[0] as f32, goal[1] as f32]);
        let first = VecEnv::new(&CompiledMaze::by_name("maze2d-umaze").unwrap(), 2, 1).observations;
        assert_eq!(&fixed[..4], &first[..4]);
        let random = c8.open(s, "maze2d-umaze", true).unwrap();
        assert_ne!(&random[4..6], &fixed[4..6], "a random target differs from the fixed goal");
        let out = c7.step(s, [2, 2], &[0.5, 0.0, 0.0, -0.5]).unwrap();
        assert_eq!(out.len(), 2 * maze.step_width());
        let e = c7.step(s, [3, 2], &[0.0; 6]).unwrap_err();
        assert!(e.contains("the session needs [2, 2]"), "{e}");
        // A locomotion body: its own sizes, no target, and terminations flagged.
        let mut c6 = Asker::new(&gate, "c1", 6);
        let dims = EnvDims::of("hopper");
        let first = c6.open(s, "hopper", false).unwrap();
        assert_eq!((first.len(), dims.target), (2 * 11, 0));
        // The state op: each env's qpos (x included) and qvel, those of a local env of the seed.
        let states = c6.values(s, Op::State, &[]).unwrap();
        assert_eq!(states.len(), 2 * dims.state);
        let local = VecEnv::locomotion(&CompiledBody::load(Body::Hopper).unwrap(), 2, 1, 1);
        let e0 = &local.envs()[0];
        let expected: Vec<f32> = e0.qpos().iter().chain(e0.qvel()).map(|&v| v as f32).collect();
        assert_eq!(&states[..dims.state], &expected[..]);
        assert_eq!(&states[1..6], &first[..5], "qpos without x is the observation's head");
        let e = c7.values(s, Op::State, &[]).unwrap_err();
        assert!(e.contains("the state op is for locomotion sessions"), "{e}");
        let mut ended = false;
        for _ in 0..200 {
            let out = c6.step(s, [2, 3], &[1.0, -1.0, 1.0, 1.0, -1.0, 1.0]).unwrap();
            assert_eq!(out.len(), 2 * dims.step_width());
            let row = &out[..dims.step_width()];
            if row[12] == 1.0 {
                assert_eq!(row[13], 1.0, "a falling hopper ends in a terminal state");
                assert!(row[14..].iter().any(|&v| v != 0.0), "the last observation is sent");
                ended = true;
                break;
            }
        }
        assert!(ended, "the hopper falls within 200 steps of bang-bang actions");
        // Snapshot and restore: the restored envs step on exactly as from the snapshot, resets
        // (their noise) included.
        let snap = c6.ask(s, Op::Snapshot, &[]).unwrap();
        let snapshots: Vec<EnvSnapshot> = serde_json::from_slice(&snap).unwrap();
        assert_eq!(snapshots.len(), 2);
        let play = |c6: &mut Asker, s: &mut Sessions| {
            (0..120)
                .map(|t| {
                    let a: Vec<f32> =
                        (0..6).map(|k| (((t * 7 + k) % 5) as f32) / 2.0 - 1.0).collect();
                    c6.step(s, [2, 3], &a).unwrap()
                })
                .collect::<Vec<_>>()
        };
        let first = play(&mut c6, s);
        assert!(
            first.iter().any(|row| row[12] == 1.0),
            "an episode ends (and resets) in the replay"
        );
        let restored = c6.values(s, Op::Restore, &snap).unwrap();
        assert_eq!(restored.len(), 2 * 11);
        assert_eq!(play(&mut c6, s), first, "the restored envs step as from the snapshot");
        let e = c6.values(s, Op::Restore, b"[]").unwrap_err();
        assert!(e.contains("0 snapshots for a session of 2 envs"), "{e}");
        let e = c6.values(s, Op::Restore, b"{").unwrap_err();
        assert!(e.contains("malformed snapshots"), "{e}");
        let e = c7.ask(s, Op::Snapshot, &[]).unwrap_err();
        assert!(e.contains("the snapshot op is for locomotion sessions"), "{e}");
        let e = c6.step(s, [2, 2], &[0.0; 4]).unwrap_err();
        assert!(e.contains("the session needs [2, 3]"), "{e}");
        let mut c5 = Asker::new(&gate, "c1", 5);
        let e = c5.open(s, "hopper", true).unwrap_err();
        assert!(e.contains("random_targets is for Maze2D maps"), "{e}");
        assert!(c6.ask(s, Op::Close, &[]).is_ok());
        // A batch or a thread count past what a host can hold is refused, naming the bound.
        let mut c9 = Asker::new(&gate, "c1", 9);
        let huge = OpenRequest { batch: MAX_BATCH + 1, ..c9.open_request("maze2d-umaze", false) };
        let e = c9.values(s, Op::Open, &serde_json::to_vec(&huge).unwrap()).unwrap_err();
        assert!(e.contains("is not in 1..=4096"), "{e}");
        let busy = OpenRequest { batch: 1, threads: 100_000, ..huge };
        let e = c9.values(s, Op::Open, &serde_json::to_vec(&busy).unwrap()).unwrap_err();
        assert!(e.contains("threads 100000 is more than"), "{e}");

        // Another client, with its own ticket or none: it cannot step, replace or close the
        // session, and learns nothing from the error that an unknown id would not tell it.
        let mut other = Asker::new(&gate, "c2", 7);
        let e = other.step(s, [2, 2], &[0.0; 4]).unwrap_err();
        assert!(e.contains("not made with this session's ticket"), "{e}");
        assert!(e.contains("no session 7 with this key"), "{e}");
        let e = other.open(s, "maze2d-umaze", false).unwrap_err();
        assert!(e.contains("session 7 is held by another client"), "{e}");
        let mut forger =
            Asker { key: Some(Secret::random().unwrap()), ..Asker::new(&gate, "c1", 7) };
        let e = forger.open(s, "maze2d-umaze", false).unwrap_err();
        assert!(e.contains("no valid ticket for the sim sessions of c1"), "{e}");
        let mut keyless = Asker { key: None, ..Asker::new(&gate, "c1", 7) };
        assert!(keyless.step(s, [2, 2], &[0.0; 4]).unwrap_err().contains("no session 7"));
        // A request taken once: its replay (by whoever saw it go by) is refused, and an answer
        // is taken only for the request it answers.
        let replayed = c7.request(Op::Step, &encode_f32(&[2, 2], &[0.0; 4]));
        assert!(c7.read(&s.answer(&replayed)).is_ok());
        let e = c7.read(&s.answer(&replayed)).unwrap_err();
        assert!(e.contains("seen before (a replay)"), "{e}");
        let stale_answer = s.answer(&c7.request(Op::Step, &encode_f32(&[2, 2], &[0.0; 4])));
        c7.seq += 1;
        let e = c7.read(&stale_answer).unwrap_err();
        assert!(e.contains("not made with this session's ticket"), "{e}");
        // An open made long ago (or far ahead) is refused.
        let mut late = Asker::new(&gate, "c1", 11);
        late.seq -= 2 * OPEN_WINDOW_MS;
        assert!(late.open(s, "maze2d-umaze", false).unwrap_err().contains("a minute old"));
        // Once unused for long enough, its client is presumed gone: another may take it over.
        s.abandoned_after = Duration::ZERO;
        assert!(other.open(s, "maze2d-umaze", false).is_ok());
        s.abandoned_after = Duration::from_secs(3600);
        assert!(c7.ask(s, Op::Close, &[]).is_err(), "the session is the other client's now");
        assert_eq!(s.envs.len(), 2);
        assert!(other.ask(s, Op::Close, &[]).unwrap().is_empty());
        assert_eq!(s.envs.keys().copied().collect::<Vec<_>>(), [8]);
        // Zenoh-side requests are answered when the server thread is idle.
        let (rtx, rrx) = mpsc::channel();
        tx.send((vec![9], rtx)).unwrap();
        assert_eq!(s.drain(), 1);
        let e = c8.read(&rrx.recv().unwrap()).unwrap_err();
        assert!(e.contains("unknown op"), "{e}");
        assert_eq!(s.drain(), 0);
        drop(tx);
        assert_eq!(s.drain(), 0);
    }

    /// Without tickets (an insecure coordinator), every client's requests are taken.
    #[test]
    fn an_agent_without_a_session_key_serves_keyless_clients() {
        let (tx, rx) = mpsc::channel::<Job>();
        drop(tx);
        let mut s = sessions_of(AgentSession::new("sim-t", None), rx);
        let seq = hdmi_shared::auth::now_ms();
        let mut c = Asker { key: None, client: "bench".into(), session: 1, seq };
        assert_eq!(c.open(&mut s, "maze2d-umaze", false).unwrap().len(), 2 * 6);
        assert_eq!(c.step(&mut s, [2, 2], &[0.0; 4]).unwrap().len(), 2 * 11);
    }
}
