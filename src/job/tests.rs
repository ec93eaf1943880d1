//! The job planner's tests: validation errors, DAG shapes, content keys.

use std::collections::BTreeMap;

use hdmi_coordinator::ConfigError;
use hdmi_workers::evaluate::{EvalSpec, PlannerSpec, Protocol};
use hdmi_workers::planner::{ActionRule, FlatPlannerConfig};
use serde_json::json;

use super::plan::{JobPlanner, plan};
use super::validate::parse;

fn err(text: &str) -> ConfigError {
    parse(text, "test.toml").unwrap_err()
}

#[test]
fn errors_name_the_field_path() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n";
    assert_eq!(err(&format!("{base}bogus = 1\n")).field, "dataset.bogus");
    assert_eq!(err(&format!("{base}[runtime]\nworkers = 0\n")).field, "runtime.workers");
    assert_eq!(
        err("name = \"j\"\n[dataset]\nenv = \"maze2d-nowhere\"\nsteps = 1\n").field,
        "dataset.env"
    );
    assert_eq!(
        err("name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 0\n").field,
        "dataset.steps"
    );
    assert_eq!(err(&format!("{base}[train.train]\nsteps = \"many\"\n")).field, "train.train.steps");
    assert_eq!(err(&format!("{base}[train.train]\nsteps = 0\n")).field, "train.train.steps");
    let e = err(&format!("{base}[subgoals]\n[subgoals.data]\ngoal_dims = 2\npath = \"x\"\n"));
    assert_eq!(e.field, "subgoals.data.path");
    let e = err(&format!(
        "{base}[subgoals]\n[subgoals.data]\ngoal_dims = 2\n[subgoals.search]\nmax_dist = 99.0\n"
    ));
    assert_eq!(e.field, "subgoals.search.max_dist", "{e}");
    assert_eq!(err("name = \"a b\"\n[sleep]\ntasks = 1\n").field, "name");
    assert!(err("name = \n").message.contains("test.toml"));
}

#[test]
fn d4rl_datasets_follow_their_sac_run_and_medium_expert_follows_its_parts() {
    let sac = "name = \"j\"\n[sac]\nenv = \"hopper\"\ntransitions = 2000\n";
    let p = plan(&parse(&format!("{sac}[d4rl]\ntransitions = 100\n"), "t").unwrap()).unwrap();
    let deps: Vec<(&str, Vec<&str>)> = p
        .tasks
        .iter()
        .map(|t| (t.name.as_str(), t.deps.iter().map(String::as_str).collect()))
        .collect();
    assert_eq!(
        deps,
        [
            ("sac", vec![]),
            ("d4rl-random", vec!["sac"]),
            ("d4rl-medium", vec!["sac"]),
            ("d4rl-medium-replay", vec!["sac"]),
            ("d4rl-expert", vec!["sac"]),
            ("d4rl-medium-expert", vec!["d4rl-medium", "d4rl-expert"]),
        ]
    );
    hdmi_coordinator::dag::Dag::new(&p).unwrap();
    let medium = p.tasks.iter().find(|t| t.name == "d4rl-medium").unwrap();
    assert_eq!(medium.spec["env"], "hopper");
    assert_eq!(medium.spec["transitions"], 100);
    // Refused, naming the field: no SAC run, medium-expert without its parts, a buffer that
    // would lose the start of the run medium-replay is made of.
    let e = err("name = \"j\"\n[d4rl]\n");
    assert!(e.field == "d4rl" && e.message.contains("add [sac]"), "{e}");
    let e = err(&format!("{sac}[d4rl]\nrecipes = [\"medium-expert\", \"expert\"]\n"));
    assert!(e.field == "d4rl.recipes" && e.message.contains("list medium and expert"), "{e}");
    let e = err(&format!(
        "{sac}[sac.sac]\nbuffer_size = 1000\n[d4rl]\nrecipes = [\"medium-replay\"]\n"
    ));
    assert!(e.field == "d4rl.recipes" && e.message.contains("buffer_size 1000"), "{e}");
    let e = err(&format!("{sac}[d4rl]\nrecipes = [\"mediocre\"]\n"));
    assert!(e.field.starts_with("d4rl.recipes"), "{e}");
    let e = err(&format!("{sac}[d4rl]\nmedium_fraction = 1.5\n"));
    assert!(e.message.contains("d4rl.medium_fraction"), "{e}");
}

/// Every job config shipped in `configs/` (all but the `flat-*` and `subgoals-*` stage
/// configs) parses and plans.
#[test]
fn shipped_job_configs_plan() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".toml")
            && !name.starts_with("flat-")
            && !name.starts_with("subgoals-")
            && !name.starts_with("sweep-")
        {
            let text = std::fs::read_to_string(&path).unwrap();
            plan(&parse(&text, &name).unwrap_or_else(|e| panic!("{name}: {e}"))).unwrap();
            checked += 1;
        }
    }
    assert!(checked >= 1, "no job config in {}", dir.display());
}

/// The shipped job configs, as (file name, text).
fn shipped_job_configs() -> Vec<(String, String)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut configs: Vec<(String, String)> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter_map(|path| {
            let name = path.file_name()?.to_string_lossy().into_owned();
            let job = name.ends_with(".toml")
                && !["flat-", "subgoals-", "sweep-"].iter().any(|p| name.starts_with(p));
            job.then(|| (name, std::fs::read_to_string(&path).unwrap()))
        })
        .collect();
    configs.sort();
    configs
}

/// The content address of every task of every shipped job config, as recorded in
/// `tests/data/content_keys.json`: a change to how specs are built or serialized must not change
/// what a task computes, or every user's cache would silently miss. The keys were first recorded
/// by the code before task specs were typed (commit ccee25c); they change on purpose only when a
/// kind's `VERSION` is bumped, a spec gains content, or a spec's format changes together with a
/// journal migration that moves stored tasks to their new keys (`super::migrate`, tested on a
/// journal of the old format); they are then recorded again with
/// `HDMI_RECORD_CONTENT_KEYS=1 cargo test -p hdmi shipped_job_configs_keep` (review the diff:
/// only the changed kinds' tasks and their dependents may change).
#[test]
fn shipped_job_configs_keep_their_content_keys() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/content_keys.json");
    let recorded: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let configs = shipped_job_configs();
    let mut now = serde_json::Map::new();
    for (name, text) in &configs {
        let dag =
            hdmi_coordinator::dag::Dag::new(&plan(&parse(text, name).unwrap()).unwrap()).unwrap();
        let keys: BTreeMap<String, String> =
            dag.tasks.iter().map(|t| t.name.clone()).zip(dag.keys).collect();
        now.insert(name.clone(), serde_json::to_value(keys).unwrap());
    }
    if std::env::var_os("HDMI_RECORD_CONTENT_KEYS").is_some() {
        let mut record = recorded.clone();
        record["configs"] = serde_json::Value::Object(now);
        let text = serde_json::to_string_pretty(&record).unwrap() + "\n";
        std::fs::write(&path, text).unwrap();
        return;
    }
    assert_eq!(configs.len(), recorded["configs"].as_object().unwrap().len());
    for (name, keys) in now {
        let want = &recorded["configs"][&name];
        assert!(!want.is_null(), "{name} is not recorded");
        assert_eq!(&keys, want, "{name}");
    }
}

/// Every sweep file shipped in `configs/` loads, and its parameters are fields of its base.
#[test]
fn shipped_sweep_files_check_against_their_base() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("sweep-") && name.ends_with(".toml") {
            let text = hdmi_coordinator::sweep::Sweep::inline_file(&path).unwrap();
            let sweep = hdmi_coordinator::sweep::Sweep::from_text(&text, &name).unwrap();
            sweep.check(&JobPlanner, &name).unwrap_or_else(|e| panic!("{name}: {e}"));
            checked += 1;
        }
    }
    assert!(checked >= 1, "no sweep file in {}", dir.display());
}

#[test]
fn the_dag_has_one_subgoal_task_per_shard() {
    let text = "name = \"j\"\n[runtime]\nsubgoal_shards = 3\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n\
                [subgoals]\n[subgoals.data]\ngoal_dims = 2\n[train]\n";
    let p = plan(&parse(text, "t").unwrap()).unwrap();
    let names: Vec<&str> = p.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "dataset",
            "cluster",
            "critic",
            "subgoals-0",
            "subgoals-1",
            "subgoals-2",
            "assemble",
            "train"
        ]
    );
    let assemble = p.tasks.iter().find(|t| t.name == "assemble").unwrap();
    assert_eq!(assemble.deps, ["dataset", "subgoals-0", "subgoals-1", "subgoals-2"]);
    assert_eq!(p.tasks[3].deps, ["dataset", "cluster", "critic"]);
    hdmi_coordinator::dag::Dag::new(&p).unwrap();
}

#[test]
fn progress_tasks_follow_their_rows_trainers() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [evaluate]\nepisodes = 2\n";
    let p =
        plan(&parse(&format!("{base}[evaluate.progress]\nevery = 50\n"), "t").unwrap()).unwrap();
    let progress = p.tasks.iter().find(|t| t.name == "progress-flat").unwrap();
    assert_eq!(
        (progress.deps.as_slice(), progress.follows.as_slice()),
        (&["train".to_owned()][..], &["train".to_owned()][..])
    );
    let spec: EvalSpec = serde_json::from_value(progress.spec.clone()).unwrap();
    assert_eq!((spec.every, spec.episodes, spec.protocol), (Some(50), 10, Protocol::SingleTask));
    let report = p.tasks.iter().find(|t| t.name == "report").unwrap();
    assert!(report.deps.contains(&progress.name));
    // The final evaluation tasks do not follow: they start when training is done.
    let last = p.tasks.iter().find(|t| t.name == "evaluate-flat-single-0").unwrap();
    assert!(last.follows.is_empty() && last.spec.get("every").is_none());
    // Both carry the map's episode length, their progress total (D4RL registers umaze
    // with max_episode_steps = 300).
    let last: EvalSpec = serde_json::from_value(last.spec.clone()).unwrap();
    assert_eq!((spec.time_limit, last.time_limit), (Some(300), Some(300)));
    hdmi_coordinator::dag::Dag::new(&p).unwrap();
    let e = err(&format!("{base}[evaluate.progress]\nevery = 0\n"));
    assert_eq!(e.field, "evaluate.progress.every");
    let e = err(&format!("{base}[evaluate.progress]\nevery = 5\nepisodes = 0\n"));
    assert_eq!(e.field, "evaluate.progress.episodes");
    let e = err(&format!("{base}[evaluate.progress]\nevery = 5\nsteps = 1\n"));
    assert_eq!(e.field, "evaluate.progress.steps", "{e}");
}

#[test]
fn a_lookahead_without_the_waypoint_rule_is_refused_naming_its_planner() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [evaluate]\nepisodes = 2\n";
    let ok = format!("{base}[evaluate.flat_planner]\naction = \"waypoint\"\nlookahead = 0.6\n");
    plan(&parse(&ok, "t").unwrap()).unwrap();
    for section in ["planner", "flat_planner"] {
        let e = err(&format!("{base}[evaluate.{section}]\naction = \"track\"\nlookahead = 0.6\n"));
        assert_eq!(e.field, format!("evaluate.{section}.lookahead"), "{e}");
    }
}

#[test]
fn variants_add_rows_over_the_same_trained_models() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [evaluate]\nepisodes = 3\nshards = 2\n";
    let variant = "[evaluate.variants.flat.track]\naction = \"track\"\n";
    let p = plan(&parse(&format!("{base}{variant}"), "t").unwrap()).unwrap();
    let names: Vec<&str> = p.tasks.iter().map(|t| t.name.as_str()).collect();
    for shard in ["0", "1"] {
        let name = format!("evaluate-flat-track-single-{shard}");
        let t = p.tasks.iter().find(|t| t.name == name).unwrap_or_else(|| panic!("{names:?}"));
        assert_eq!(t.deps, ["train"]);
        let spec: EvalSpec = serde_json::from_value(t.spec.clone()).unwrap();
        assert_eq!(spec.label, "Flat diffuser (track)");
        let PlannerSpec::Flat(f) = spec.planner else { panic!("{:?}", spec.planner) };
        assert_eq!(f.action, ActionRule::Track);
        assert!(p.tasks.iter().any(|t| t.name == format!("evaluate-flat-single-{shard}")));
    }
    let report = p.tasks.iter().find(|t| t.name == "report").unwrap();
    assert!(report.deps.iter().any(|d| d == "evaluate-flat-track-single-1"));
    hdmi_coordinator::dag::Dag::new(&p).unwrap();
    // A bad name, a kind whose models the job does not train, and a bad knob are refused.
    let e = err(&format!("{base}[evaluate.variants.flat.\"a b\"]\n"));
    assert_eq!(e.field, "evaluate.variants.flat.a b", "{e}");
    let e = err(&format!("{base}[evaluate.variants.hdmi.paper]\n"));
    assert_eq!(e.field, "evaluate.variants.hdmi.paper", "{e}");
    assert!(e.message.contains("[hdmi]"), "{e}");
    let e = err(&format!("{base}{variant}lookahead = 0.5\n"));
    assert_eq!(e.field, "evaluate.variants.flat.track.lookahead", "{e}");
}

#[test]
fn planning_seeds_give_each_seed_its_own_episodes_and_keep_one_seed_jobs_as_they_were() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [evaluate]\nepisodes = 5\nshards = 2\nprotocols = [\"single_task\"]\n";
    let specs = |text: &str| -> Vec<(String, EvalSpec, serde_json::Value)> {
        let p = plan(&parse(text, "t").unwrap()).unwrap();
        p.tasks
            .iter()
            .filter(|t| t.name.starts_with("evaluate-"))
            .map(|t| {
                (t.name.clone(), serde_json::from_value(t.spec.clone()).unwrap(), t.spec.clone())
            })
            .collect()
    };
    let seeded = specs(&format!("{base}planning_seeds = 3\n"));
    let got: Vec<(&str, usize, usize, usize)> = seeded
        .iter()
        .map(|(n, s, _)| (n.as_str(), s.planning_seed, s.first_episode, s.episodes))
        .collect();
    assert_eq!(
        got,
        [
            ("evaluate-flat-single-0", 0, 0, 3),
            ("evaluate-flat-single-1", 0, 3, 2),
            ("evaluate-flat-single-2", 1, 5, 3),
            ("evaluate-flat-single-3", 1, 8, 2),
            ("evaluate-flat-single-4", 2, 10, 3),
            ("evaluate-flat-single-5", 2, 13, 2),
        ]
    );
    // Planning seed 0's tasks are the one-seed job's, to the JSON: the same cache keys, so
    // giving a job more seeds reuses its evaluations. A one-seed spec has no
    // `planning_seed`: it is the JSON jobs wrote before planning seeds existed.
    let one = specs(base);
    assert_eq!(one.len(), 2);
    for (name, spec, json) in &one {
        let (_, seeded_spec, seeded_json) = seeded.iter().find(|(n, _, _)| n == name).unwrap();
        assert_eq!((spec, json), (seeded_spec, seeded_json));
        assert!(json.get("planning_seed").is_none(), "{json}");
    }
    let e = err(&format!("{base}planning_seeds = 0\n"));
    assert_eq!(e.field, "evaluate.planning_seeds", "{e}");
}

#[test]
fn the_critic_keeps_its_spec_when_the_clustering_or_the_segments_change() {
    let job = |extra: &str| {
        let text = format!(
            "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n\
             [subgoals]\n[subgoals.data]\nstride = 5\ngoal_dims = 2\n{extra}"
        );
        let p = plan(&parse(&text, "t").unwrap()).unwrap();
        let spec = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap().spec.clone();
        (spec("critic"), spec("cluster"))
    };
    let (critic, cluster) = job("");
    let (spliced_critic, spliced_cluster) =
        job("[subgoals.cluster]\ntarget_size = 250\nsplice = 2\n[subgoals.segments]\nstates = 8\n");
    assert_eq!(spliced_critic, critic);
    assert_ne!(spliced_cluster, cluster);
    let (trained_longer, _) = job("[subgoals.critic_train]\nsteps = 7\n");
    assert_ne!(trained_longer, critic);
}

#[test]
fn a_variant_changes_only_the_knobs_it_names() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [evaluate]\nepisodes = 2\nshards = 1\nprotocols = [\"single_task\"]\n\
                [evaluate.flat_planner]\naction = \"waypoint\"\nlookahead = 0.6\n\
                [evaluate.flat_planner.plan]\nreplan_every = 1\n\
                [evaluate.flat_planner.plan.sampler]\n\
                method = { kind = \"ddim\", steps = 10, eta = 0.0 }\n";
    let variant = "[evaluate.variants.flat.far]\nlookahead = 1.0\nplan = { replan_every = 4 }\n";
    let cfg = parse(&format!("{base}{variant}"), "t").unwrap().config;
    let main = &cfg.evaluate.as_ref().unwrap().flat_planner;
    let far = &cfg.evaluate.as_ref().unwrap().variants.flat["far"];
    assert_eq!(far.action, ActionRule::Waypoint);
    assert_eq!(far.lookahead, 1.0);
    assert_eq!(far.plan.replan_every, 4);
    assert_eq!(far.plan.sampler, main.plan.sampler, "the nested sampler is kept");
    assert_ne!(far.plan.sampler, FlatPlannerConfig::default().plan.sampler);
    // Another action rule inherits the lookahead, which only the waypoint rule reads.
    let e = err(&format!("{base}[evaluate.variants.flat.track]\naction = \"track\"\n"));
    assert_eq!(e.field, "evaluate.variants.flat.track.lookahead", "{e}");
    let track = "[evaluate.variants.flat.track]\naction = \"track\"\nlookahead = 0.0\n";
    parse(&format!("{base}{track}"), "t").unwrap();
}

#[test]
fn the_diffuser_style_baseline_trains_its_own_flat_model_and_plans_once() {
    let base = "name = \"j\"\n[dataset]\nenv = \"maze2d-umaze\"\nsteps = 100\n[train]\n\
                [train.data]\nhorizon = 20\n[diffuser]\n[diffuser.data]\nhorizon = 128\n\
                [evaluate]\nepisodes = 2\nshards = 1\nprotocols = [\"single_task\"]\n";
    let variant = "[evaluate.variants.diffuser.inverse]\naction = \"inverse_dynamics\"\n";
    let p = plan(&parse(&format!("{base}{variant}"), "t").unwrap()).unwrap();
    hdmi_coordinator::dag::Dag::new(&p).unwrap();
    let task = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap();
    let horizon = |name: &str| task(name).spec["train"]["data"]["horizon"].clone();
    assert_eq!((horizon("train"), horizon("train-diffuser")), (json!(20), json!(128)));
    assert_eq!(
        (task("train-diffuser").kind.as_str(), &task("train-diffuser").deps[..]),
        ("train", &["dataset".to_owned()][..])
    );
    for (name, action) in [
        ("evaluate-diffuser-single-0", ActionRule::Track),
        ("evaluate-diffuser-inverse-single-0", ActionRule::InverseDynamics),
    ] {
        let t = task(name);
        assert_eq!(t.deps, ["train-diffuser"], "{name}");
        let spec: EvalSpec = serde_json::from_value(t.spec.clone()).unwrap();
        let PlannerSpec::Diffuser(d) = spec.planner else { panic!("{:?}", spec.planner) };
        // Diffuser's protocol unless told otherwise: plan once, DDPM over all K steps.
        assert_eq!((d.action, d.plan.replan_every), (action, 0), "{name}");
        assert_eq!(d.plan.sampler.method, hdmi_workers::diffusion::Method::Ddpm);
        assert!(spec.label.starts_with("Diffuser-style"), "{}", spec.label);
    }
    assert!(task("report").deps.iter().any(|d| d == "evaluate-diffuser-inverse-single-0"));
    // The short-horizon flat row keeps its own planner and model.
    assert_eq!(task("evaluate-flat-single-0").deps, ["train"]);
    // Errors name the diffuser's own sections.
    let e = err(&format!("{base}[diffuser.train]\nsteps = 0\n"));
    assert_eq!(e.field, "diffuser.train.steps", "{e}");
    let e = err(&format!("{base}[diffuser.run]\nout = \"x\"\n"));
    assert_eq!(e.field, "diffuser.run.out", "{e}");
    let e = err(&format!("{base}[diffuser.run]\nthreads = 4\n"));
    assert_eq!(e.field, "diffuser.run.threads", "{e}");
    assert!(e.message.contains("runtime.threads"), "{e}");
    let cut = |goal: &str| {
        format!("{base}[diffuser.data.segmentation]\nkind = \"diffuser\"\ngoal = {goal}\n")
    };
    let e = err(&cut("[3.0, 1.0]"));
    assert_eq!(e.field, "diffuser.data.segmentation.goal", "{e}");
    let fixed = hdmi_sim::Maze::by_name("maze2d-umaze").unwrap().goal_xy();
    plan(&parse(&cut(&format!("[{:?}, {:?}]", fixed[0], fixed[1])), "t").unwrap()).unwrap();
    let e = err(&format!("{base}[evaluate.diffuser_planner]\nlookahead = 0.5\n"));
    assert_eq!(e.field, "evaluate.diffuser_planner.lookahead", "{e}");
    let no_diffuser = base.replace("[diffuser]\n[diffuser.data]\nhorizon = 128\n", "");
    let e = err(&format!("{no_diffuser}{variant}"));
    assert_eq!(e.field, "evaluate.variants.diffuser.inverse", "{e}");
}

/// The laptop umaze config with both splits.
fn umaze_laptop() -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/umaze-laptop.toml");
    std::fs::read_to_string(path).unwrap()
}

#[test]
fn test_and_validation_episodes_never_share_a_seed() {
    use hdmi_workers::evaluate::{EvalSpec, Split};
    let p = plan(&parse(&umaze_laptop(), "umaze-laptop.toml").unwrap()).unwrap();
    let mut seeds: BTreeMap<Split, Vec<std::ops::Range<u64>>> = BTreeMap::new();
    for t in p.tasks.iter().filter(|t| t.kind == "evaluate") {
        let spec: EvalSpec = serde_json::from_value(t.spec.clone()).unwrap();
        let prefix = if spec.split == Split::Test { "evaluate-" } else { "validate-" };
        assert!(t.name.starts_with(prefix), "{} is a {:?} evaluation", t.name, spec.split);
        // A task's envs draw from its episode seed, one stream per env (episode).
        let first = spec.split.episode_seed(spec.seed, spec.first_episode);
        seeds.entry(spec.split).or_default().push(first..first + spec.episodes as u64);
    }
    let (test, validation) = (&seeds[&Split::Test], &seeds[&Split::Validation]);
    assert!(!test.is_empty() && !validation.is_empty());
    for t in test {
        for v in validation {
            assert!(t.end <= v.start || v.end <= t.start, "test {t:?} meets validation {v:?}");
        }
    }
    // A seed so large that validation episodes would run into the test split's is refused.
    let text = umaze_laptop().replacen("[evaluate]\n", "[evaluate]\nseed = 4294967290\n", 1);
    assert_eq!(parse(&text, "t").unwrap_err().field, "evaluate.seed");
}

#[test]
fn a_sweep_that_would_tune_on_the_test_split_is_refused() {
    use hdmi_coordinator::sweep::Sweep;
    // A sweep file beside a copy of its base, as in configs/.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("umaze-laptop.toml"), umaze_laptop()).unwrap();
    let sweep = |objective: &str| {
        let text = format!(
            "[sweep]\nname = \"s\"\nbase = \"umaze-laptop.toml\"\nnum_trials = 1\n\
             [sweep.objective]\n{objective}\nmode = \"max\"\n\
             [params]\n\"hdmi.goal.train.adam.lr\" = {{ choice = [2e-4] }}\n"
        );
        let path = dir.path().join("sweep-s.toml");
        std::fs::write(&path, &text).unwrap();
        let inlined = Sweep::inline_file(&path).unwrap();
        Sweep::from_text(&inlined, "s.toml").unwrap().check(&JobPlanner, "s.toml")
    };
    let e = sweep("task = \"evaluate-hdmi-single-0\"\nmetric = \"score\"").unwrap_err();
    assert_eq!(e.field, "sweep.objective.task", "{e}");
    assert!(e.message.contains("test split"), "{e}");
    let e = sweep("task = \"report\"\nmetric = \"test/HDMI/single_task\"").unwrap_err();
    assert_eq!(e.field, "sweep.objective.metric", "{e}");
    assert!(e.message.contains("`HDMI/single_task`"), "{e}");
    // The validation split is what sweeps read.
    sweep("task = \"report\"\nmetric = \"HDMI/single_task\"").unwrap();
    sweep("task = \"validate-hdmi-single-0\"\nmetric = \"score\"").unwrap();
}

#[test]
fn oracle_rows_carry_the_maze_and_load_only_what_their_rule_reads() {
    use hdmi_workers::planner::{Levels, Weights};
    let p = plan(&parse(&umaze_laptop(), "umaze-laptop.toml").unwrap()).unwrap();
    let task = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap();
    let spec =
        |name: &str| -> EvalSpec { serde_json::from_value(task(name).spec.clone()).unwrap() };
    // Under the inverse dynamics the oracle loads F alone; under a controller, nothing.
    assert_eq!(task("evaluate-hdmi-oracle-single-0").deps, ["train-inverse"]);
    assert!(task("evaluate-hdmi-oracle_track-single-0").deps.is_empty());
    let oracle = spec("evaluate-hdmi-oracle_waypoint-multi2d-3");
    let PlannerSpec::Hdmi(cfg) = &oracle.planner else { panic!("{:?}", oracle.planner) };
    assert_eq!((cfg.levels, cfg.action), (Levels::Oracle, ActionRule::Waypoint));
    // D4RL's U-maze, walls round it.
    assert_eq!(oracle.maze, ["#####", "#GOO#", "###O#", "#OOO#", "#####"]);
    // No other row carries it; the untrained rows load every level, with initial weights.
    assert!(spec("evaluate-hdmi-single-0").maze.is_empty());
    let untrained = spec("evaluate-hdmi-untrained_track-single-0");
    let PlannerSpec::Hdmi(cfg) = &untrained.planner else { panic!("{:?}", untrained.planner) };
    assert_eq!((cfg.weights, cfg.action), (Weights::Initial, ActionRule::Track));
    assert_eq!(task("evaluate-hdmi-untrained_track-single-0").deps.len(), 3);
}

#[test]
fn a_dataset_path_must_be_a_regular_file_and_is_hashed_once_per_version() {
    let job = |path: &str| format!("name = \"j\"\n[dataset]\npath = \"{path}\"\n[train]\n");
    // A device never ends: refused before a byte is read.
    let e = plan(&parse(&job("/dev/zero"), "t").unwrap()).unwrap_err();
    assert_eq!(e.field, "dataset.path", "{e}");
    assert!(e.message.contains("not a regular file"), "{e}");
    // A file: its hash, again from the cache, and a new one once the file changes.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("d.hdf5");
    std::fs::write(&file, b"first").unwrap();
    let sha = |text: &str| {
        let p = plan(&parse(text, "t").unwrap()).unwrap();
        let data = p.tasks.iter().find(|t| t.name == "dataset").unwrap();
        data.spec["load"]["sha256"].as_str().unwrap().to_owned()
    };
    let text = job(file.to_str().unwrap());
    let first = sha(&text);
    assert_eq!(first, hdmi_shared::fs::file_sha256(&file).unwrap());
    assert_eq!(sha(&text), first);
    std::fs::write(&file, b"second, longer").unwrap();
    assert_ne!(sha(&text), first, "a changed file kept its old hash");
}

/// A locomotion job: SAC, the D4RL dataset it makes, and the rows planned on it.
fn hopper_job(extra: &str) -> String {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke-hdmi-hopper.toml"),
    )
    .unwrap();
    format!("{text}{extra}")
}

#[test]
fn a_locomotion_job_trains_on_its_d4rl_dataset_and_plans_reward_episodes() {
    let p = plan(&parse(&hopper_job(""), "t").unwrap()).unwrap();
    let task = |name: &str| p.tasks.iter().find(|t| t.name == name).unwrap();
    // The dataset task forwards the d4rl task's file, which reuses the SAC run.
    assert_eq!(task("dataset").deps, ["d4rl-medium"]);
    assert_eq!(task("dataset").spec, json!({ "d4rl": { "recipe": "medium" } }));
    assert_eq!(task("d4rl-medium").deps, ["sac"]);
    assert_eq!(task("train-bc").deps, ["dataset"]);
    // One reward-protocol evaluation per row; no Maze2D reference policies.
    let evaluations: Vec<(&str, EvalSpec)> = p
        .tasks
        .iter()
        .filter(|t| t.name.starts_with("evaluate-"))
        .map(|t| (t.name.as_str(), serde_json::from_value(t.spec.clone()).unwrap()))
        .collect();
    let rows: Vec<(&str, &str)> = evaluations.iter().map(|(n, s)| (*n, s.label.as_str())).collect();
    assert_eq!(
        rows,
        [
            ("evaluate-hdmi-reward-0", "HDMI"),
            ("evaluate-flat-reward-0", "DD-style"),
            ("evaluate-bc-reward-0", "BC")
        ]
    );
    for (name, spec) in &evaluations {
        assert_eq!(spec.protocol, Protocol::Reward, "{name}");
        assert_eq!((spec.env.as_str(), spec.time_limit), ("hopper", Some(1000)), "{name}");
        // D4RL's hopper reference returns (d4rl/infos.py).
        assert_eq!((spec.ref_min, spec.ref_max), (-20.272305, 3234.3), "{name}");
    }
    assert!(p.tasks.iter().all(|t| t.name != "reference"));
    assert!(task("report").deps.iter().any(|d| d == "d4rl-medium"));
}

#[test]
fn the_data_goals_row_reads_the_hierarchical_dataset_and_only_on_a_body() {
    use hdmi_workers::planner::Levels;
    let variant = "\n[evaluate.variants.hdmi.data]\nlevels = \"data_goals\"\n";
    let p = plan(&parse(&hopper_job(variant), "t").unwrap()).unwrap();
    let task = p.tasks.iter().find(|t| t.name == "evaluate-hdmi-data-reward-0").unwrap();
    assert_eq!(task.deps, ["train-goal", "train-trajectory", "train-inverse", "assemble"]);
    let spec: EvalSpec = serde_json::from_value(task.spec.clone()).unwrap();
    let PlannerSpec::Hdmi(cfg) = &spec.planner else { panic!("{:?}", spec.planner) };
    assert_eq!(cfg.levels, Levels::DataGoals);
    // A goal-reaching job has no best return to take a sequence for.
    let maze = format!("{}{variant}", umaze_laptop());
    let e = plan(&parse(&maze, "t").unwrap()).unwrap_err();
    assert_eq!(e.field, "evaluate.variants.hdmi.data.levels", "{e}");
}

#[test]
fn a_locomotion_job_refuses_what_has_no_meaning_without_a_goal() {
    // The dataset must be one the job makes, named alone.
    let text = hopper_job("").replace("recipes = [\"medium\"]", "recipes = [\"expert\"]");
    let e = err(&text);
    assert_eq!(e.field, "dataset.d4rl", "{e}");
    assert!(e.message.contains("d4rl.recipes"), "{e}");
    let text = hopper_job("").replace("d4rl = \"medium\"", "d4rl = \"medium\"\nsteps = 10");
    assert_eq!(err(&text).field, "dataset.d4rl");
    let e = err("name = \"j\"\n[dataset]\nd4rl = \"medium\"\n");
    assert!(e.field == "dataset.d4rl" && e.message.contains("[sac]"), "{e}");
    // Goal protocols on a body, the reward protocol on a map.
    let text = hopper_job("").replace("protocols = [\"reward\"]", "protocols = [\"single_task\"]");
    let e = err(&text);
    assert!(e.field == "evaluate.protocols" && e.message.contains("reward"), "{e}");
    let maze = umaze_laptop()
        .replace("protocols = [\"single_task\", \"multi2d\"]", "protocols = [\"reward\"]");
    assert_eq!(err(&maze).field, "evaluate.protocols");
    // Models that learned to end at a goal.
    let text = hopper_job("").replace("goal = false", "goal = true");
    assert_eq!(err(&text).field, "hdmi.goal.condition.goal");
    let text = hopper_job("").replace("inpaint_last = false", "inpaint_last = true");
    assert_eq!(err(&text).field, "train.data.inpaint_last");
    // A bad BC field is named.
    let text = hopper_job("").replace("[bc]\nhidden = 64", "[bc]\nhidden = 0");
    assert_eq!(err(&text).field, "bc.hidden");
}

#[test]
fn each_locomotion_task_reuses_its_d4rl_configs_sac_run_and_datasets() {
    let keys = |name: &str| -> BTreeMap<String, String> {
        let text = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(name),
        )
        .unwrap();
        let dag =
            hdmi_coordinator::dag::Dag::new(&plan(&parse(&text, name).unwrap()).unwrap()).unwrap();
        dag.tasks.iter().map(|t| t.name.clone()).zip(dag.keys).collect()
    };
    for body in ["hopper", "walker2d", "halfcheetah"] {
        for (profile, source) in
            [("laptop", format!("d4rl-{body}-laptop.toml")), ("paper", format!("d4rl-{body}.toml"))]
        {
            let made = keys(&source);
            for recipe in ["medium", "medium-replay", "medium-expert"] {
                let job = format!("{body}-{recipe}-{profile}.toml");
                let used = keys(&job);
                let shared: Vec<&String> =
                    used.keys().filter(|t| *t == "sac" || t.starts_with("d4rl-")).collect();
                assert!(shared.iter().any(|t| **t == format!("d4rl-{recipe}")), "{job}");
                for t in shared {
                    assert_eq!(used[t], made[t], "{job}: {t} is not {source}'s");
                }
            }
        }
    }
}
