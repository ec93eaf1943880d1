//! The journal migrations of this planner's spec formats ([`SPEC_MIGRATIONS`]), which a
//! coordinator runs once on each journal it opens
//! ([`hdmi_coordinator::journal::SpecMigration`]).

use hdmi_coordinator::journal::SpecMigration;
use hdmi_shared::task::TaskKind;
use hdmi_workers::kinds::{Assemble, Cluster, Critic, Subgoals, Train, TrainBc, TrainLevel};
use hdmi_workers::train::config::PLACE_FIELDS;
use serde_json::Value;

/// Oldest first.
pub const SPEC_MIGRATIONS: [SpecMigration; 1] =
    [SpecMigration { name: "stage-configs-without-their-place", rewrite: without_place }];

/// Until the run's place left the stage configs (checkpoint manifest format 3), the planner wrote
/// `run.out` and `data.path` as `""` and `run.threads` into the config of each extraction and
/// training task, and the worker filled them in. The same spec without them.
fn without_place(kind: &str, spec: &Value) -> Option<Value> {
    let section = match kind {
        Cluster::KIND | Critic::KIND | Subgoals::KIND | Assemble::KIND => "extract",
        Train::KIND => "train",
        TrainBc::KIND => "bc",
        TrainLevel::KIND => "level",
        _ => return None,
    };
    let mut spec = spec.clone();
    let config = spec.get_mut(section)?.as_object_mut()?;
    for (sub, key) in PLACE_FIELDS {
        if let Some(Value::Object(t)) = config.get_mut(sub) {
            t.remove(key);
        }
    }
    Some(spec)
}

#[cfg(test)]
mod tests {
    use std::collections::{BTreeMap, BTreeSet};
    use std::path::Path;

    use hdmi_coordinator::dag::Dag;
    use hdmi_coordinator::journal::{Journal, MigrationOutcome};
    use hdmi_coordinator::{Durability, Planner};

    use super::super::JobPlanner;
    use super::*;

    /// A journal of a `configs/smoke-umaze.toml` run by e391714's code (the last before the
    /// place left the stage configs), its metrics, events, attempts and summaries dropped.
    const FIXTURE: &str = "tests/data/journal-smoke-umaze-e391714.sqlite";

    /// Its tasks that read no stage config, directly or through an input.
    const KEPT: [&str; 6] = [
        "reference",
        "dataset",
        "evaluate-hdmi-oracle_waypoint-single-0",
        "evaluate-hdmi-oracle_waypoint-single-1",
        "evaluate-hdmi-oracle_waypoint-multi2d-0",
        "evaluate-hdmi-oracle_waypoint-multi2d-1",
    ];

    fn fixture_copy(dir: &Path) -> std::path::PathBuf {
        let path = dir.join("journal.sqlite");
        std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join(FIXTURE), &path).unwrap();
        path
    }

    #[test]
    fn a_journal_from_before_the_place_left_the_stage_configs_keeps_its_cached_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let mut journal = Journal::open(&fixture_copy(dir.path()), Durability::Full).unwrap();
        let jobs = journal.jobs().unwrap();
        let plan = JobPlanner.plan(&jobs[0].config, "fixture").unwrap();
        let dag = Dag::new(&plan).unwrap();
        let today: BTreeMap<&str, (&str, &Value)> = dag
            .tasks
            .iter()
            .zip(&dag.keys)
            .map(|(t, k)| (t.name.as_str(), (k.as_str(), &t.spec)))
            .collect();
        let before = journal.tasks().unwrap();
        assert_eq!(before.len(), today.len());
        // Only the tasks that read no stage config, directly or through an input, kept their keys:
        // the dataset's and the oracle's.
        let kept: BTreeSet<&str> =
            before.iter().filter(|t| today[t.name.as_str()].0 == t.key).map(|t| &*t.name).collect();
        assert_eq!(kept, BTreeSet::from_iter(KEPT));

        let outcome = journal.migrate_specs(&SPEC_MIGRATIONS[0]).unwrap();
        let changed = before.len() - kept.len();
        assert_eq!(
            outcome,
            Some(MigrationOutcome { tasks: changed, artifacts: changed, stale: 0, folders: 0 })
        );
        for t in journal.tasks().unwrap() {
            let (key, spec) = today[t.name.as_str()];
            assert_eq!((t.key.as_str(), &t.spec), (key, spec), "{}", t.name);
            let (task_id, out, _) = journal.artifact(key).unwrap().expect("its cached output");
            assert_eq!((task_id, out), (t.id, t.out.clone()), "{}", t.name);
        }
        let stored = &journal.jobs().unwrap()[0].plan;
        assert!(stored["tasks"] == serde_json::to_value(&plan.tasks).unwrap(), "the stored plan");
        // It runs once.
        assert_eq!(journal.migrate_specs(&SPEC_MIGRATIONS[0]).unwrap(), None);
    }

    /// An unfinished task's folder (partial checkpoints, no artifact) takes its new key's name, so
    /// that a new job of the same config resumes from it; a finished task's folder keeps its name.
    #[test]
    fn an_unfinished_tasks_folder_is_renamed_after_its_new_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = fixture_copy(dir.path());
        let artifacts = dir.path().join("artifacts");
        let conn = rusqlite::Connection::open(&path).unwrap();
        let row = |name: &str| -> (String, String) {
            conn.query_row("SELECT kind, key FROM tasks WHERE name = ?1", [name], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .unwrap()
        };
        let folder =
            |(kind, key): &(String, String)| artifacts.join(format!("{kind}-{}", &key[..16]));
        // train-goal was cancelled part way, train-trajectory finished; both folders as the
        // scheduler names them.
        let (unfinished, finished) = (row("train-goal"), row("train-trajectory"));
        let (partial, made) = (folder(&unfinished), folder(&finished));
        for (dir, file) in [(&partial, "checkpoints/step-2/weights"), (&made, "done")] {
            std::fs::create_dir_all(dir.join(file).parent().unwrap()).unwrap();
            std::fs::write(dir.join(file), file).unwrap();
        }
        let cancelled = hdmi_shared::api::TaskState::Cancelled as i32;
        conn.execute(
            "UPDATE tasks SET out = ?1, state = ?2 WHERE name = 'train-goal'",
            rusqlite::params![partial.to_string_lossy(), cancelled],
        )
        .unwrap();
        conn.execute("DELETE FROM artifacts WHERE key = ?1", [&unfinished.1]).unwrap();
        let made_at = made.to_string_lossy();
        conn.execute("UPDATE tasks SET out = ?1 WHERE name = 'train-trajectory'", [&made_at])
            .unwrap();
        conn.execute(
            "UPDATE artifacts SET out = ?1 WHERE key = ?2",
            rusqlite::params![made_at, finished.1],
        )
        .unwrap();
        drop(conn);

        let mut journal = Journal::open(&path, Durability::Full).unwrap();
        let outcome = journal.migrate_specs(&SPEC_MIGRATIONS[0]).unwrap().unwrap();
        assert_eq!(outcome.folders, 1);
        let tasks = journal.tasks().unwrap();
        let task = |name: &str| tasks.iter().find(|t| t.name == name).unwrap();
        let goal = task("train-goal");
        assert_ne!(goal.key, unfinished.1);
        let renamed = folder(&(unfinished.0.clone(), goal.key.clone()));
        assert_eq!(goal.out, renamed);
        assert!(!partial.exists());
        assert_eq!(
            std::fs::read_to_string(renamed.join("checkpoints/step-2/weights")).unwrap(),
            "checkpoints/step-2/weights"
        );
        let trajectory = task("train-trajectory");
        assert_ne!(trajectory.key, finished.1);
        assert_eq!(trajectory.out, made);
        assert!(made.join("done").exists());
        let (_, out, _) = journal.artifact(&trajectory.key).unwrap().unwrap();
        assert_eq!(out, made);
    }

    /// A task whose stored key is not the key of its stored spec (made by another version of its
    /// kind's code) is left as it is, and so are the tasks that read it.
    #[test]
    fn tasks_whose_keys_do_not_check_are_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let path = fixture_copy(dir.path());
        let conn = rusqlite::Connection::open(&path).unwrap();
        conn.execute("UPDATE tasks SET key = 'made-by-older-code' WHERE name = 'train-goal'", [])
            .unwrap();
        drop(conn);
        let mut journal = Journal::open(&path, Durability::Full).unwrap();
        let before: BTreeMap<String, String> =
            journal.tasks().unwrap().into_iter().map(|t| (t.name, t.key)).collect();
        let outcome = journal.migrate_specs(&SPEC_MIGRATIONS[0]).unwrap().unwrap();
        let after: BTreeMap<String, String> =
            journal.tasks().unwrap().into_iter().map(|t| (t.name, t.key)).collect();
        let unchanged: BTreeSet<&str> =
            after.iter().filter(|(n, k)| before[*n] == **k).map(|(n, _)| n.as_str()).collect();
        // train-goal, the HDMI evaluations that read it (trained and untrained, two protocols,
        // two seeds) and the report that reads those.
        let stale: BTreeSet<&str> = after
            .keys()
            .map(String::as_str)
            .filter(|n| {
                *n == "train-goal"
                    || *n == "report"
                    || (n.starts_with("evaluate-hdmi-") && !n.contains("oracle"))
            })
            .collect();
        assert_eq!(stale.len(), 10);
        assert_eq!(outcome.stale, stale.len());
        assert_eq!(unchanged, &stale | &BTreeSet::from_iter(KEPT));
    }
}
