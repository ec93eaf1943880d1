//! The trainer: exact resume, checkpoint verification, config errors, metrics.

#![allow(clippy::unwrap_used)] // test helpers: a failed unwrap is a failed test

use std::path::Path;

use hdmi_shared::{D4rlDataset, Rows, Segmentation};
use hdmi_workers::normalizer::NormalizerKind;
use hdmi_workers::planner::{ActionRule, FlatPlanner, FlatPlannerConfig, LevelSampling, Policy};
use hdmi_workers::train::checkpoint::{self, MANIFEST_FILE, MODEL_FILE};
use hdmi_workers::train::{Flat, Place, StepLosses, TrainConfig, Trainer, WindowDataset, load_ema};
use tch::{Kind, Tensor};

/// libtorch's random generator is global to the process, and a trainer reseeds it every update:
/// tests that train hold this lock so that parallel tests do not interleave their draws.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

/// A small synthetic dataset: a damped random walk with actions as its increments, episodes of 40.
fn synthetic(n: usize) -> D4rlDataset {
    let mut d = D4rlDataset {
        observations: Rows::new(4),
        actions: Rows::new(2),
        timeouts: Some(Vec::new()),
        ..Default::default()
    };
    let (mut x, mut y) = (0.0f32, 0.0f32);
    for t in 0..n {
        let a = [((t * 7919) % 13) as f32 / 6.5 - 1.0, ((t * 104_729) % 11) as f32 / 5.5 - 1.0];
        d.observations.push(&[x, y, a[0], a[1]]);
        d.actions.push(&a);
        d.rewards.push(0.0);
        d.terminals.push(false);
        d.timeouts.as_mut().unwrap().push(t % 40 == 39);
        x = 0.9 * x + 0.1 * a[0];
        y = 0.9 * y + 0.1 * a[1];
    }
    d
}

fn config(out: &Path, steps: u64) -> (TrainConfig, Place) {
    let text = format!(
        r#"
[run]
out = "{}"
seed = 3
threads = 1

[data]
path = "synthetic"
horizon = 8

[model]
preset = "laptop"
width = 32
depth = 1
mlp_dim = 64
inverse_dynamics_hidden = 32

[diffusion]
steps = 20

[train]
steps = {steps}
batch_size = 8
grad_accum = 2
ema_start = 4
ema_every = 2
log_every = 3
checkpoint_every = 6
"#,
        out.display()
    );
    TrainConfig::from_toml(&text, "test.toml").unwrap()
}

fn data() -> WindowDataset {
    WindowDataset::new(
        &synthetic(2000),
        8,
        Segmentation::Flags,
        NormalizerKind::Limits,
        "sha-of-synthetic".into(),
    )
    .unwrap()
}

fn trainer(
    (cfg, place): (TrainConfig, Place),
    data: WindowDataset,
) -> hdmi_workers::Result<Trainer<Flat>> {
    Trainer::new(Flat::new(cfg, data)?, &place)
}

fn resume(
    (cfg, place): (TrainConfig, Place),
    data: WindowDataset,
    ckpt: &Path,
) -> hdmi_workers::Result<Trainer<Flat>> {
    Trainer::resume(Flat::new(cfg, data)?, &place, ckpt)
}

fn warm_start(
    (cfg, place): (TrainConfig, Place),
    data: WindowDataset,
    ckpt: &Path,
) -> hdmi_workers::Result<Trainer<Flat>> {
    Trainer::warm_start(Flat::new(cfg, data)?, &place, ckpt)
}

fn losses(t: &mut Trainer<Flat>, until: u64) -> Vec<StepLosses> {
    (t.step()..until).map(|_| t.train_step()).collect()
}

#[test]
fn a_resumed_run_computes_the_uninterrupted_losses_bit_for_bit() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let mut straight = trainer(config(&dir.path().join("a"), 12), data()).unwrap();
    let all = losses(&mut straight, 12);

    let mut first = trainer(config(&dir.path().join("b"), 6), data()).unwrap();
    let ckpt = first.run(|_| {}).unwrap();
    assert_eq!(first.step(), 6);
    assert!(ckpt.ends_with("step-000000006"), "{}", ckpt.display());
    let mut resumed = resume(config(&dir.path().join("b"), 12), data(), &ckpt).unwrap();
    assert_eq!(resumed.step(), 6);
    // A reading without an update (what a warm start reports) changes none of what follows.
    assert!(resumed.current_loss().is_finite());
    let rest = losses(&mut resumed, 12);
    assert_eq!(&all[6..], &rest[..], "losses after resume differ");
    // And the weights and their EMA end equal too.
    for (a, b) in [(straight.live(), resumed.live()), (straight.ema(), resumed.ema())] {
        let (va, vb) = (a.vs.variables(), b.vs.variables());
        for (name, t) in &va {
            assert!(t.equal(&vb[name]), "{name} differs");
        }
    }
    // The EMA is not the live model once the blend has started.
    let (live, ema) = (straight.live().vs.variables(), straight.ema().vs.variables());
    assert!(live.iter().any(|(n, t)| !t.equal(&ema[n])));
}

#[test]
fn training_writes_metrics_and_checkpoints_and_the_loss_falls() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (mut cfg, place) = config(&out, 60);
    cfg.train.adam.lr = 2e-3;
    cfg.train.checkpoint_every = 30;
    let mut t = trainer((cfg, place), data()).unwrap();
    let mut seen = Vec::new();
    let last = t.run(|l| seen.push(l.loss)).unwrap();
    assert_eq!(seen.len(), 60);
    let head: f64 = seen[..10].iter().sum::<f64>() / 10.0;
    let tail: f64 = seen[50..].iter().sum::<f64>() / 10.0;
    assert!(tail < head, "loss {head} -> {tail}");
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> =
        metrics.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 20);
    assert_eq!(lines[0]["step"], 3);
    assert!(
        lines[0]["steps_per_s"].as_f64().unwrap() > 0.0
            && lines[0]["diffusion_mse"].as_f64().is_some()
    );
    assert_eq!(checkpoint::latest(&out).unwrap(), last);
    assert!(out.join("checkpoints/step-000000030").is_dir());
    let manifest = checkpoint::read_manifest(&last).unwrap();
    assert_eq!((manifest.step, manifest.dataset_sha256.as_str()), (60, "sha-of-synthetic"));
    assert_eq!(manifest.files.len(), 3);
}

#[test]
fn a_warm_start_takes_another_runs_state_under_its_own_loop_settings() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let mut source = trainer(config(&dir.path().join("source"), 6), data()).unwrap();
    let ckpt = source.run(|_| {}).unwrap();

    // PBT's explore step changes the loop: a resume refuses that, a warm start takes it.
    let explored = {
        let (mut cfg, place) = config(&dir.path().join("explored"), 12);
        cfg.train.adam.lr *= 0.5;
        cfg.train.batch_size = 4;
        (cfg, place)
    };
    let e = match resume(explored.clone(), data(), &ckpt) {
        Ok(_) => panic!("a resume accepted another learning rate"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("train.adam.lr") || e.contains("train.batch_size"), "{e}");
    let mut warm = warm_start(explored, data(), &ckpt).unwrap();
    assert_eq!(warm.step(), 6);
    // Its reading before any update is a real loss, and it leaves training's draws alone.
    let before = warm.current_loss();
    assert!(before.is_finite() && before > 0.0, "{before}");
    assert_eq!(warm.current_loss(), before);
    for (a, b) in [(source.live(), warm.live()), (source.ema(), warm.ema())] {
        let (va, vb) = (a.vs.variables(), b.vs.variables());
        for (name, t) in &va {
            assert!(t.equal(&vb[name]), "{name} was not taken from the source");
        }
    }
    let last = warm.run(|_| {}).unwrap();
    assert_eq!(warm.step(), 12);
    assert!(last.starts_with(dir.path().join("explored")), "{}", last.display());

    // The networks, the diffusion and the data must still be the source's.
    let mut wide = config(&dir.path().join("wide"), 12);
    wide.0.model.width = Some(48);
    assert!(warm_start(wide, data(), &ckpt).is_err());
    let mut longer = config(&dir.path().join("longer"), 12);
    longer.0.diffusion.steps = 40;
    let e = match warm_start(longer, data(), &ckpt) {
        Ok(_) => panic!("a warm start accepted other diffusion steps"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("diffusion.steps"), "{e}");
}

/// Makes a 6-step checkpoint and returns its folder.
fn checkpoint_in(dir: &Path) -> std::path::PathBuf {
    trainer(config(dir, 6), data()).unwrap().run(|_| {}).unwrap()
}

fn resume_error(run: (TrainConfig, Place), data: WindowDataset, ckpt: &Path) -> String {
    match resume(run, data, ckpt) {
        Ok(_) => panic!("resuming from {} should fail", ckpt.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn corrupt_or_mismatched_checkpoints_say_what_is_wrong() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = checkpoint_in(&dir.path().join("run"));
    let cfg = || config(&dir.path().join("run"), 12);

    // A flipped byte in the weights: sha256 mismatch naming the file.
    let copy = dir.path().join("flipped");
    copy_dir(&ckpt, &copy);
    let mut bytes = std::fs::read(copy.join(MODEL_FILE)).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(copy.join(MODEL_FILE), bytes).unwrap();
    let err = resume_error(cfg(), data(), &copy);
    assert!(err.contains("model.safetensors has sha256"), "{err}");

    // Another model size.
    let mut wide = cfg();
    wide.0.model.width = Some(48);
    let err = resume_error(wide, data(), &ckpt);
    assert!(err.contains("different model"), "{err}");

    // Another dataset.
    let other = WindowDataset::new(
        &synthetic(2000),
        8,
        Segmentation::Flags,
        NormalizerKind::Limits,
        "another".into(),
    )
    .unwrap();
    assert!(resume_error(cfg(), other, &ckpt).contains("dataset sha256"));

    // A tensor of the wrong shape with a manifest that vouches for it.
    let copy = dir.path().join("reshaped");
    copy_dir(&ckpt, &copy);
    let mut tensors = tch::Tensor::read_safetensors(copy.join(MODEL_FILE)).unwrap();
    let i = tensors.iter().position(|(n, _)| n == "diffuser.x_embed.weight").unwrap();
    tensors[i].1 = tch::Tensor::zeros([32, 5], (tch::Kind::Float, tch::Device::Cpu));
    tch::Tensor::write_safetensors(&tensors, copy.join(MODEL_FILE)).unwrap();
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(copy.join(MANIFEST_FILE)).unwrap()).unwrap();
    manifest["files"][MODEL_FILE] = serde_json::Value::String(
        hdmi_workers::train::data::file_sha256(&copy.join(MODEL_FILE)).unwrap(),
    );
    std::fs::write(copy.join(MANIFEST_FILE), manifest.to_string()).unwrap();
    let err = resume_error(cfg(), data(), &copy);
    assert!(err.contains("`diffuser.x_embed.weight` has shape [32, 5]"), "{err}");

    // No manifest, or not JSON.
    let copy = dir.path().join("no-manifest");
    copy_dir(&ckpt, &copy);
    std::fs::remove_file(copy.join(MANIFEST_FILE)).unwrap();
    assert!(resume_error(cfg(), data(), &copy).contains("cannot read manifest.json"));
    std::fs::write(copy.join(MANIFEST_FILE), "{ not json").unwrap();
    assert!(resume_error(cfg(), data(), &copy).contains("manifest.json:"));
}

/// Checkpoints written before the place left the config (manifest format 2: `run.out`,
/// `run.threads` and `data.path` in its config) still resume and load, their place ignored.
#[test]
fn a_format_2_checkpoint_with_its_place_in_the_config_still_resumes() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = checkpoint_in(&dir.path().join("run"));
    let path = ckpt.join(MANIFEST_FILE);
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(manifest["format"], 3);
    assert!(manifest["config"]["run"].get("out").is_none(), "{manifest}");
    manifest["format"] = 2.into();
    manifest["config"]["run"]["out"] = "/elsewhere/run".into();
    manifest["config"]["run"]["threads"] = 7.into();
    manifest["config"]["data"]["path"] = "/elsewhere/data.hdf5".into();
    std::fs::write(&path, manifest.to_string()).unwrap();

    let read = checkpoint::read_manifest(&ckpt).unwrap();
    assert_eq!(read.format, 3);
    assert!(read.config["run"].get("out").is_none() && read.config["data"].get("path").is_none());
    let resumed = resume(config(&dir.path().join("run"), 12), data(), &ckpt).unwrap();
    assert_eq!(resumed.step(), 6);
    hdmi_workers::train::load_ema::<Flat>(&ckpt, None).unwrap();

    manifest["format"] = 1.into();
    std::fs::write(&path, manifest.to_string()).unwrap();
    let err = checkpoint::read_manifest(&ckpt).err().unwrap().to_string();
    assert!(err.contains("manifest format 1 (this hdmi reads 2 to 3)"), "{err}");
}

#[test]
fn a_corrupt_newest_checkpoint_is_set_aside_and_the_one_before_resumes() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let newest = trainer(config(&run, 12), data()).unwrap().run(|_| {}).unwrap();
    assert!(newest.ends_with("step-000000012"), "{}", newest.display());
    // The newest checkpoint's weights cut short, as a full disk or a crash mid-copy leaves them.
    let model = newest.join(MODEL_FILE);
    let whole = std::fs::read(&model).unwrap();
    let cut = &whole[..whole.len() / 2];
    std::fs::write(&model, cut).unwrap();

    let good = checkpoint::latest_intact(&run).unwrap();
    assert!(good.ends_with("step-000000006"), "{}", good.display());
    assert_eq!(checkpoint::latest(&run).unwrap(), good, "the corrupt one is out of sight");
    // Set aside, not deleted.
    let aside = run.join("checkpoints").join("corrupt-step-000000012");
    assert_eq!(std::fs::read(aside.join(MODEL_FILE)).unwrap(), cut);
    let resumed = resume(config(&run, 12), data(), &good).unwrap();
    assert_eq!(resumed.step(), 6);

    // With no whole checkpoint left, there is nothing to resume from.
    std::fs::write(good.join(MANIFEST_FILE), "{ not json").unwrap();
    assert_eq!(checkpoint::latest_intact(&run), None);
    assert!(run.join("checkpoints").join("corrupt-step-000000006").join(MODEL_FILE).exists());
}

#[test]
fn a_checkpoint_that_cannot_be_written_fails_and_leaves_no_temporary() {
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // A plain file where the step-6 checkpoint folder goes: the write cannot put it in place.
    let checkpoints = run.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    std::fs::write(checkpoints.join("step-000000006"), b"not a checkpoint").unwrap();
    assert!(trainer(config(&run, 6), data()).unwrap().run(|_| {}).is_err());
    let names: Vec<_> =
        std::fs::read_dir(&checkpoints).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, ["step-000000006"], "no temporary folder left");
    assert_eq!(std::fs::read(checkpoints.join("step-000000006")).unwrap(), b"not a checkpoint");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn an_unusable_device_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut run = config(dir.path(), 1);
    run.0.run.device = if tch::Cuda::is_available() { "cuda:99".into() } else { "cuda".into() };
    let err = match trainer(run, data()) {
        Ok(_) => panic!("a missing CUDA device must not train"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("is not available") && err.contains("CUDA device"), "{err}");
    let (mut cfg, _) = config(dir.path(), 1);
    cfg.run.device = "tpu".into();
    assert!(cfg.validate().unwrap_err().to_string().contains("run.device"));
}

#[test]
fn config_errors_name_the_field() {
    let base = "[run]\nout = \"x\"\n[data]\npath = \"d.hdf5\"\n";
    let err = TrainConfig::from_toml(&format!("{base}[train]\nstpes = 3\n"), "f.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("stpes") && err.contains("f.toml"), "{err}");
    let err = TrainConfig::from_toml(&format!("{base}[train]\nbatch_size = 0\n"), "f.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("train.batch_size"), "{err}");
    let err = TrainConfig::from_toml(&format!("{base}[model]\npreset = \"huge\"\n"), "f.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("model.preset"), "{err}");
    // The inverse dynamics reaches at most the last state of a window.
    for gap in [0, 8] {
        let text = format!("{base}horizon = 8\ninverse_gap = {gap}\n");
        let err = TrainConfig::from_toml(&text, "f.toml").unwrap_err().to_string();
        assert!(err.contains("data.inverse_gap") && err.contains(&format!("{gap} is")), "{err}");
    }
    let text = format!("{base}horizon = 8\ninverse_gap = 7\n");
    assert_eq!(TrainConfig::from_toml(&text, "f.toml").unwrap().0.data.inverse_gap, 7);
    let err = TrainConfig::from_toml("[run]\nout = \"x\"\n", "f.toml").unwrap_err().to_string();
    assert!(err.contains("data"), "{err}");
    let err =
        TrainConfig::from_toml(&format!("{base}[run.x]\n"), "f.toml").unwrap_err().to_string();
    assert!(err.contains("f.toml"), "{err}");
}

/// Every training config shipped in `configs/` parses and validates.
#[test]
fn shipped_configs_are_valid() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("flat-") && name.ends_with(".toml") {
            let text = std::fs::read_to_string(&path).unwrap();
            TrainConfig::from_toml(&text, &name).unwrap_or_else(|e| panic!("{name}: {e}"));
            checked += 1;
        }
    }
    assert!(checked >= 2, "found {checked} training configs in {}", dir.display());
}

/// Windows lie inside the episodes of `data.segmentation`. Under the stored flags (episodes of
/// 40 rows) there is no window of 64; Diffuser's cut, where the agent leaves the goal disc, gives
/// every window of its longer episodes.
#[test]
fn diffuser_segmentation_gives_windows_longer_than_the_flagged_episodes() {
    let mut d = synthetic(2000);
    // The walk stays near the origin; rows 500..=505 and 1500..=1502 are put at the goal (5, 5).
    for t in (500..=505).chain(1500..=1502) {
        d.observations.data[t * 4..t * 4 + 2].copy_from_slice(&[5.0, 5.0]);
    }
    let flags = WindowDataset::new(&d, 64, Segmentation::Flags, NormalizerKind::Limits, "s".into());
    let message = flags.err().unwrap().to_string();
    assert!(message.contains("data.horizon") && message.contains("data.segmentation"), "{message}");
    let cut = Segmentation::Diffuser { goal: [5.0, 5.0], threshold: 0.5 };
    let windows = WindowDataset::new(&d, 64, cut, NormalizerKind::Limits, "s".into()).unwrap();
    // It leaves the disc after rows 505 and 1502, and each episode drops its last row:
    // episodes [0, 505), [506, 1502) and [1503, 1999) of 505, 996 and 496 rows.
    let expected = [505, 996, 496].iter().map(|len| len - 64 + 1).sum::<usize>();
    assert_eq!(windows.windows(), expected);
}

#[test]
fn the_segmentation_is_configured_by_kind_and_left_out_of_configs_that_keep_the_flags() {
    let dir = tempfile::tempdir().unwrap();
    let (base, _) = config(dir.path(), 1);
    let json = serde_json::to_value(&base).unwrap();
    assert!(json["data"].get("segmentation").is_none(), "{json}");
    let text = |extra: &str| {
        format!("[run]\nout = \"x\"\n[data]\npath = \"d.hdf5\"\n{extra}\n[train]\nsteps = 1\n")
    };
    let (cfg, _) = TrainConfig::from_toml(
        &text("segmentation = { kind = \"diffuser\", goal = [1.0, 1.0] }"),
        "t.toml",
    )
    .unwrap();
    assert_eq!(
        cfg.data.segmentation.to_shared(),
        Segmentation::Diffuser { goal: [1.0, 1.0], threshold: 0.5 }
    );
    let bad = "segmentation = { kind = \"diffuser\", goal = [1.0, 1.0], threshold = 0.0 }";
    let e = TrainConfig::from_toml(&text(bad), "t.toml").unwrap_err().to_string();
    assert!(e.contains("data.segmentation.threshold"), "{e}");
    let e = TrainConfig::from_toml(&text("segmentation = { kind = \"goals\" }"), "t.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("segmentation") && e.contains("unknown variant `goals`"), "{e}");
}

#[test]
fn the_initial_weights_of_a_checkpoint_are_its_trainers_step_zero() {
    use hdmi_workers::train::{load_ema, load_initial};
    let _rng = exclusive();
    let dir = tempfile::tempdir().unwrap();
    // A run's step-0 checkpoint, and another run of the same config trained 6 steps.
    let fresh = trainer(config(&dir.path().join("fresh"), 6), data()).unwrap();
    let step0 = fresh.save_checkpoint().unwrap();
    let mut trained = trainer(config(&dir.path().join("trained"), 6), data()).unwrap();
    let last = trained.run(|_| {}).unwrap();
    let initial = load_initial::<Flat>(&last, None).unwrap();
    let (at0, at6) =
        (load_ema::<Flat>(&step0, None).unwrap(), load_ema::<Flat>(&last, None).unwrap());
    let (initial, at0, at6) =
        (initial.model.vs.variables(), at0.model.vs.variables(), at6.model.vs.variables());
    for (name, t) in &initial {
        assert!(t.equal(&at0[name]), "{name}: not the trainer's step-0 weights");
    }
    assert!(initial.iter().any(|(n, t)| !t.equal(&at6[n])), "the trained weights moved");
}

/// The flat planner acts by its inverse dynamics toward its plan's state `data.inverse_gap` env
/// steps on, F(s_t, ŝ_{t+gap}); the action is recomputed here from the planner's own plan.
#[test]
fn the_flat_planners_inverse_dynamics_aims_as_far_along_its_plan_as_it_was_trained_to_reach() {
    let _g = exclusive();
    for gap in [1, 3] {
        let dir = tempfile::tempdir().unwrap();
        let (mut cfg, place) = config(dir.path(), 4);
        cfg.data.inverse_gap = gap;
        let ckpt = trainer((cfg, place), data()).unwrap().run(|_| {}).unwrap();
        let load = || load_ema::<Flat>(&ckpt, None).unwrap();
        let planner_cfg = FlatPlannerConfig {
            action: ActionRule::InverseDynamics,
            plan: LevelSampling { replan_every: 1, ..LevelSampling::default() },
            ..FlatPlannerConfig::default()
        };
        let mut planner = FlatPlanner::new(planner_cfg, load(), 5).unwrap();
        let now = [0.1f32, -0.2, 0.3, 0.0];
        planner.reset(&now, &[0.5, 0.5]).unwrap();
        let action = planner.act(&now).unwrap();
        let plan = planner.plan(0).to_vec();
        assert_eq!(plan.len(), 8 * 4, "one plan of H = 8 states");

        let model = load();
        let (meta, inverse) = (&model.meta, &model.model.nets.inverse_dynamics);
        let act_toward = |k: usize| {
            let (mut s, mut aim) = (now.to_vec(), plan[k * 4..(k + 1) * 4].to_vec());
            meta.state_normalizer.normalize(&mut s);
            meta.state_normalizer.normalize(&mut aim);
            let row = |v: &[f32]| Tensor::from_slice(v).view([1, 4]);
            let a = inverse.act(&row(&s), &row(&aim)).to_kind(Kind::Float).contiguous().view([-1]);
            let mut a = Vec::<f32>::try_from(a).unwrap();
            meta.action_normalizer.unnormalize(&mut a);
            a
        };
        assert_eq!(action, act_toward(gap), "gap {gap}");
        if gap > 1 {
            assert_ne!(action, act_toward(1), "aiming one step on acts otherwise");
        }
    }
}
