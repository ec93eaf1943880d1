//! The distributed runtime's costs, measured between real `hdmi` processes on this host
//! (`ops/bench/runtime.sh`; results in BENCHMARKS.md):
//!
//! 1. a 64 MiB file (checkpoint-sized) from a worker to this process over iceoryx2 and zenoh (the
//!    checkpoint exchange), and from the coordinator over gRPC (GetArtifact), beside an in-process
//!    memcpy of the same bytes;
//! 2. batched env steps (64 envs) from a sim actor over iceoryx2 and zenoh, beside stepping the
//!    same envs in this process;
//! 3. 1000 trivial tasks through the coordinator and 2 workers (scheduler overhead);
//! 4. sweeps of 1000 trivial (0 ms) and 100 short (100 ms) trials, each trial its own job
//!    (per-trial overhead, beside Ray Tune's published figures).
//!
//! Each figure is the median of several repetitions.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed run

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hdmi_shared::api::coordinator_client::CoordinatorClient;
use hdmi_shared::api::{self, JobState};
use hdmi_shared::exchange::{FileSource, fetch_file_via};
use hdmi_shared::transport::{Bus, BusOptions, Endpoint, LinkSecurity, Route};
use hdmi_sim::remote::{OpenRequest, SimClient};

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn spawn(args: &[&str], log: &std::path::Path) -> Proc {
    let f = std::fs::File::create(log).unwrap();
    Proc(
        Command::new(env!("CARGO_BIN_EXE_hdmi"))
            .args(args)
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .stdin(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

async fn submit(url: &str, toml: &str) -> (CoordinatorClient<tonic::transport::Channel>, u64) {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut client = loop {
        match CoordinatorClient::connect(url.to_owned()).await {
            Ok(c) => break c.max_decoding_message_size(128 << 20),
            Err(e) => {
                assert!(Instant::now() < deadline, "coordinator: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    let job = client
        .submit_job(api::SubmitJobRequest { config_toml: toml.to_owned(), origin: "bench".into() })
        .await
        .unwrap()
        .into_inner();
    (client, job.id)
}

async fn wait_done(client: &mut CoordinatorClient<tonic::transport::Channel>, id: u64) -> api::Job {
    loop {
        let job = client.get_job(api::GetJobRequest { job_id: id }).await.unwrap().into_inner();
        if job.state != JobState::Running as i32 {
            assert_eq!(job.state, JobState::Done as i32, "{}", job.error);
            return job;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Where the blob server serves: under `hdmi/files/`, one of the prefixes the coordinator's
/// router lets a remote session serve (it refuses a queryable anywhere else).
fn blob_topic() -> hdmi_shared::transport::Topic {
    let name = format!("{}/bench-blob", hdmi_shared::exchange::FILES);
    hdmi_shared::transport::Topic::new(&name).unwrap()
}

/// The other process of the raw-transport figures: serves a 64 MiB in-memory payload on
/// [`blob_topic`] over iceoryx2 (written into the loaned slice) and zenoh, until killed.
fn serve_blob(zenoh: &str) {
    use hdmi_shared::transport::shm::{Reply, ShmServer};
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // In the scope of the benchmark's coordinator, as the benchmark process is.
    hdmi_shared::transport::shm::scope_to(&Endpoint::parse(zenoh).unwrap());
    let topic = blob_topic();
    let blob: std::sync::Arc<Vec<u8>> = std::sync::Arc::new(pattern(BLOB));
    let b = blob.clone();
    let _shm = ShmServer::create(&topic, BLOB, move |_| {
        let b = b.clone();
        let write = move |out: &mut [u8]| {
            out.copy_from_slice(&b);
            Ok(())
        };
        Ok(Reply { len: BLOB, write: Box::new(write) })
    })
    .unwrap();
    rt.block_on(async {
        let bus = Bus::open(&BusOptions::client(
            Endpoint::parse(zenoh).unwrap(),
            LinkSecurity::default(),
            Some(Duration::from_secs(30)),
        ))
        .await
        .unwrap();
        let b = blob.clone();
        let _z = bus
            .create_bytes_service(&topic, move |_| {
                let b = b.clone();
                async move { Ok(b.to_vec()) }
            })
            .await
            .unwrap();
        std::future::pending::<()>().await;
    });
}

const BLOB: usize = 64 << 20;

fn pattern(size: usize) -> Vec<u8> {
    (0..size).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect()
}

/// Touches every byte (a sum of 8-byte words), as a consumer reading in place would.
fn checksum(bytes: &[u8]) -> u64 {
    bytes
        .chunks_exact(8)
        .fold(0u64, |a, c| a.wrapping_add(u64::from_le_bytes(c.try_into().unwrap_or([0; 8]))))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--serve-blob") {
        serve_blob(&args[i + 1]);
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("runs");
    std::fs::create_dir_all(&root).unwrap();
    let grpc = format!("127.0.0.1:{}", free_port());
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let url = format!("http://{grpc}");
    // This process talks to this coordinator's agents over iceoryx2 as they do (their services
    // are scoped to their coordinator).
    hdmi_shared::transport::shm::scope_to(&Endpoint::parse(&zenoh).unwrap());
    let _coordinator = spawn(
        // The file-transfer figures below fetch from a worker without a coordinator's ticket.
        &[
            "coordinator",
            "--root",
            root.to_str().unwrap(),
            "--grpc",
            &grpc,
            "--zenoh",
            &zenoh,
            "--insecure",
        ],
        &root.join("coordinator.log"),
    );
    let _w1 = spawn(&["worker", "--coordinator", &zenoh, "--id", "bench-w1"], &root.join("w1.log"));
    let _w2 = spawn(&["worker", "--coordinator", &zenoh, "--id", "bench-w2"], &root.join("w2.log"));
    let _sim =
        spawn(&["sim-actor", "--coordinator", &zenoh, "--id", "bench-sim"], &root.join("sim.log"));
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let bus = rt
        .block_on(Bus::open(&BusOptions::client(
            Endpoint::parse(&zenoh).unwrap(),
            LinkSecurity::default(),
            Some(Duration::from_secs(30)),
        )))
        .unwrap();

    // 3 first (it also gives us a finished task whose folder a worker serves).
    let tasks = 1000;
    let (mut client, id, seconds) = rt.block_on(async {
        // Warm up: both workers registered and polling.
        let (mut c, warm) = submit(&url, "name = \"warm\"\n[sleep]\ntasks = 4\n").await;
        wait_done(&mut c, warm).await;
        let start = Instant::now();
        let (mut c, id) =
            submit(&url, &format!("name = \"trivial\"\n[sleep]\ntasks = {tasks}\n")).await;
        wait_done(&mut c, id).await;
        (c, id, start.elapsed().as_secs_f64())
    });
    println!(
        "scheduler: {tasks} trivial tasks, 2 workers: {seconds:.2} s, {:.0} tasks/s, {:.2} ms per task (Ray Tune anchor: ~200 ms per trivial trial)",
        tasks as f64 / seconds,
        1000.0 * seconds / tasks as f64
    );

    // 4. Sweeps of trivial trials: every trial its own job (a sleep task), proposed, submitted,
    // run and settled by the coordinator, with 4 trials in flight on the 2 workers.
    for (trials, ms) in [(1000u32, 0u64), (100, 100)] {
        let sweep = format!(
            "[sweep]\nname = \"bench-{ms}ms\"\nnum_trials = {trials}\nmax_concurrent = 4\n\
             [sweep.objective]\ntask = \"sleep-0\"\nmetric = \"value\"\n[sweep.search]\nalgorithm = \"random\"\n\
             [params]\n\"sleep.value\" = {{ uniform = [0.0, 1.0] }}\n\
             [base]\nname = \"t\"\n[base.sleep]\ntasks = 1\nms = {ms}\n"
        );
        let seconds = rt.block_on(async {
            let start = Instant::now();
            let s = client
                .submit_sweep(api::SubmitSweepRequest { sweep_toml: sweep, origin: "bench".into() })
                .await
                .unwrap()
                .into_inner();
            loop {
                let s = client
                    .get_sweep(api::GetSweepRequest { sweep_id: s.id })
                    .await
                    .unwrap()
                    .into_inner();
                if s.state != api::SweepState::Running as i32 {
                    assert_eq!(s.state, api::SweepState::Done as i32, "{}", s.error);
                    assert_eq!(s.trials.len(), trials as usize);
                    break;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            start.elapsed().as_secs_f64()
        });
        let ideal = trials as f64 * ms as f64 / 1000.0 / 2.0;
        println!(
            "sweep: {trials} trials of {ms} ms, 2 workers: {seconds:.2} s, {:.2} ms per trial, ideal {ideal:.1} s, bookkeeping {:.0}% (Ray Tune anchor: 10,000 one-second trials in 715 s against 625 s ideal; ~200 ms per trivial trial)",
            1000.0 * seconds / trials as f64,
            100.0 * (seconds - ideal) / seconds
        );
    }

    // 1. A 64 MiB file in a folder a worker served (the first sleep task's output folder).
    let job = rt.block_on(client.get_job(api::GetJobRequest { job_id: id })).unwrap().into_inner();
    let task = &job.tasks[0];
    let agent = task.worker.clone();
    let folder = PathBuf::from(&task.out);
    let host = hdmi_shared::transport::HostId::current();
    std::fs::create_dir_all(&folder).unwrap();
    let size = BLOB;
    let blob: Vec<u8> = pattern(size);
    let path = folder.join("blob.bin");
    std::fs::write(&path, &blob).unwrap();
    let mb = size as f64 / 1e6;
    let reps = 7;
    let mut copy = vec![0u8; size];
    let memcpy = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                copy.copy_from_slice(std::hint::black_box(&blob));
                std::hint::black_box(&copy);
                mb / t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let mut rates = Vec::new();
    for route in [Route::SharedMemory, Route::Network] {
        let r = median(
            (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    let got = rt
                        .block_on(fetch_file_via(
                            &bus,
                            route,
                            FileSource { agent: &agent, host: &host, ticket: "" },
                            &path,
                            Duration::from_secs(60),
                        ))
                        .unwrap();
                    let rate = mb / t.elapsed().as_secs_f64();
                    assert!(got == blob, "{route:?}: the bytes differ");
                    rate
                })
                .collect(),
        );
        rates.push(r);
    }
    let grpc_rate = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                let got = rt.block_on(async {
                    let mut s = client
                        .get_artifact(api::GetArtifactRequest {
                            task_id: task.id,
                            path: "blob.bin".into(),
                        })
                        .await
                        .unwrap()
                        .into_inner();
                    let mut v = Vec::with_capacity(size);
                    while let Some(c) = s.message().await.unwrap() {
                        v.extend_from_slice(&c.data);
                    }
                    v
                });
                let rate = mb / t.elapsed().as_secs_f64();
                assert!(got == blob, "gRPC: the bytes differ");
                rate
            })
            .collect(),
    );
    println!(
        "64 MiB between processes: iceoryx2 {:.0} MB/s, zenoh {:.0} MB/s, gRPC {:.0} MB/s; in-process memcpy {:.0} MB/s \
         (iceoryx2/memcpy {:.2}, iceoryx2/zenoh {:.1}x, iceoryx2/gRPC {:.1}x)",
        rates[0],
        rates[1],
        grpc_rate,
        memcpy,
        rates[0] / memcpy,
        rates[0] / rates[1],
        rates[0] / grpc_rate
    );

    // 1b. The transports alone: a 64 MiB in-memory payload from another process, read in place
    // (iceoryx2, persistent client) or received into a buffer (zenoh), against reading the same
    // bytes in this process.
    let _blob_server = Proc(
        Command::new(std::env::current_exe().unwrap())
            .args(["--serve-blob", &zenoh])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let topic = blob_topic();
    let want = checksum(&blob);
    // The same work in one process: the producer writes the payload into a buffer (the server
    // writes it into the loaned slice), the consumer reads it.
    let mut buffer = vec![0u8; size];
    let local_read = median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                buffer.copy_from_slice(std::hint::black_box(&blob));
                assert_eq!(checksum(std::hint::black_box(&buffer)), want);
                mb / t.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    let shm = loop {
        match hdmi_shared::transport::shm::ShmClient::open(&topic, 8) {
            Ok(c) => break c,
            Err(e) => {
                assert!(Instant::now() < deadline, "{e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    };
    let raw_shm = median(
        (0..reps + 1)
            .map(|_| {
                let t = Instant::now();
                let r = shm.request(1, |b| b[0] = 0, Duration::from_secs(30)).unwrap();
                assert_eq!(checksum(&r), want);
                mb / t.elapsed().as_secs_f64()
            })
            .skip(1)
            .collect(),
    );
    let raw_zenoh = median(
        (0..reps + 1)
            .map(|_| {
                let t = Instant::now();
                let r = rt
                    .block_on(bus.request_bytes(&topic, vec![0], Duration::from_secs(30)))
                    .unwrap();
                assert_eq!(checksum(&r), want);
                mb / t.elapsed().as_secs_f64()
            })
            .skip(1)
            .collect(),
    );
    println!(
        "64 MiB payload, transport only: iceoryx2 {raw_shm:.0} MB/s, zenoh {raw_zenoh:.0} MB/s; writing then reading it in one process {local_read:.0} MB/s \
         (iceoryx2/in-process {:.2}, iceoryx2/zenoh {:.1}x)",
        raw_shm / local_read,
        raw_shm / raw_zenoh
    );

    // 2. Batched env steps.
    let batch = 64;
    let steps = 2000;
    // The coordinator runs `--insecure`: no tickets, nothing checked.
    let open = OpenRequest {
        session: 1,
        client: "bench-client".into(),
        env: "maze2d-umaze".into(),
        batch,
        seed: 0,
        threads: 1,
        random_targets: false,
    };
    let actions: Vec<f32> = (0..batch * 2).map(|i| ((i as f32) * 0.61).sin()).collect();
    let compiled = hdmi_sim::CompiledMaze::by_name("maze2d-umaze").unwrap();
    let mut local = hdmi_sim::VecEnv::with_threads(&compiled, batch, 0, 1);
    let t = Instant::now();
    for _ in 0..steps {
        local.actions.copy_from_slice(&actions);
        local.step();
    }
    let in_process = (steps * batch) as f64 / t.elapsed().as_secs_f64();
    let mut lines = Vec::new();
    for route in [Route::SharedMemory, Route::Network] {
        let deadline = Instant::now() + Duration::from_secs(20);
        let (mut sim, _) = loop {
            match SimClient::open(
                route,
                "bench-sim",
                Some((bus.clone(), rt.handle().clone())),
                &open,
                "",
            ) {
                Ok(x) => break x,
                Err(e) => {
                    assert!(Instant::now() < deadline, "{route:?}: {e}");
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        };
        let mut rtts = Vec::with_capacity(steps);
        let t = Instant::now();
        for _ in 0..steps {
            let s = Instant::now();
            sim.step(&actions).unwrap();
            rtts.push(s.elapsed().as_secs_f64() * 1e6);
        }
        let rate = (steps * batch) as f64 / t.elapsed().as_secs_f64();
        lines.push((route, median(rtts), rate));
    }
    for (route, rtt, rate) in &lines {
        println!(
            "sim step, 64 envs, {route:?}: median round trip {rtt:.0} µs, {rate:.0} env steps/s remote vs {in_process:.0} in process ({:.2})",
            rate / in_process
        );
    }
    // This coordinator issues no tickets, so its sessions carry zero tags. What a ticketed
    // session adds to each step: its request and its answer each tagged by one side and checked
    // by the other (four HMAC-SHA256s over the step's bytes), against the round trip above.
    let key = hdmi_shared::auth::Secret::random().unwrap();
    let topic = hdmi_shared::sim::sim_topic("bench-sim").unwrap();
    let body = hdmi_shared::transport::bulk::encode_f32(&[batch as u64, 2], &actions);
    let reply = hdmi_shared::sim::answer_ok(vec![0u8; batch * 11 * 4 + 24]);
    let mut tags = Vec::with_capacity(steps);
    for seq in 0..steps as u64 {
        use hdmi_shared::sim::{Op, Request, answer, checked_answer};
        let t = Instant::now();
        let request = Op::Step.request(Some(&key), &topic, 1, seq, &body);
        assert!(Request::parse(&request).unwrap().signed_with(Some(&key), &topic));
        let answered = answer(Some(&key), &topic, 1, seq, reply.clone());
        assert!(checked_answer(Some(&key), &topic, 1, seq, &answered).is_ok());
        tags.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let tags = median(tags);
    println!(
        "sim step tags, 64 envs: {tags:.1} µs per step, {:.3} of the iceoryx2 round trip",
        tags / lines[0].1
    );
    rt.block_on(bus.close()).ok();
}
