//! One-time rewrites of the task specs a journal holds ([`SpecMigration`]), for a change of a
//! spec's format that would otherwise change the content keys of every task made before it and
//! lose their cached outputs.
//!
//! A migration runs when a coordinator opens the journal ([`crate::serve`], through
//! [`crate::Planner::spec_migrations`]), in one transaction, and is recorded by name so that it
//! never runs twice. Per job, in dependency order, a task is migrated only if its stored key is
//! the content key of its stored spec and inputs under the kind version its job's plan records:
//! that proves the key was made by the format the migration reads. Its spec is rewritten, its
//! key recomputed over the new spec and its inputs' new keys, and the artifact stored under the
//! old key moves to the new one (its output folder keeps the name it was made under). An
//! unfinished task's folder (no artifact names it: partial checkpoints a later job resumes from)
//! is renamed after its new key, as the scheduler names the folder of a task it plans, once the
//! transaction has committed. A task whose key does not check (made by an older kind version:
//! stale already) is left as it is.

use std::collections::BTreeMap;
use std::path::PathBuf;

use rusqlite::params;
use serde_json::Value;

use super::{Journal, now, parse, sql};
use crate::dag::content_key;
use crate::error::{Error, Result};

/// A one-time rewrite of stored task specs.
#[derive(Clone, Copy, Debug)]
pub struct SpecMigration {
    /// Its name in the journal's `migrations` table.
    pub name: &'static str,
    /// The new spec of a task of `kind` whose spec is `spec`; `None` keeps it.
    pub rewrite: fn(kind: &str, spec: &Value) -> Option<Value>,
}

/// What a migration changed.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MigrationOutcome {
    /// Tasks whose spec or key changed.
    pub tasks: usize,
    /// Artifacts moved to their task's new key.
    pub artifacts: usize,
    /// Tasks left alone because their stored key does not check.
    pub stale: usize,
    /// Output folders of unfinished tasks renamed after their task's new key.
    pub folders: usize,
}

/// A task row, as the migration reads it.
struct Row {
    id: i64,
    name: String,
    kind: String,
    spec: Value,
    deps: Vec<String>,
    key: String,
    out: PathBuf,
}

/// An unfinished task's output folder, to be renamed after its task's new key.
struct FolderMove {
    from: PathBuf,
    to: PathBuf,
}

impl Journal {
    /// Runs `migration` unless this journal has run it; returns what it changed (`None`: it had
    /// run before). A folder that cannot be renamed (its new name taken, say) stays where it is
    /// and its task starts afresh under the new name: nothing is deleted.
    pub fn migrate_specs(&mut self, migration: &SpecMigration) -> Result<Option<MigrationOutcome>> {
        self.conn
            .execute_batch(
                "CREATE TABLE IF NOT EXISTS migrations (
                    name TEXT PRIMARY KEY, unix REAL NOT NULL, outcome TEXT NOT NULL)",
            )
            .map_err(sql(&self.path))?;
        let migrated = self.transaction(|j| {
            let done: bool = j
                .conn
                .query_row(
                    "SELECT COUNT(*) > 0 FROM migrations WHERE name = ?1",
                    [migration.name],
                    |r| r.get(0),
                )
                .map_err(sql(&j.path))?;
            if done {
                return Ok(None);
            }
            let mut outcome = MigrationOutcome::default();
            let mut moves = Vec::new();
            for job in j.job_ids()? {
                j.migrate_job(job, migration, &mut outcome, &mut moves)?;
            }
            let text = serde_json::to_string(&outcome).unwrap_or_default();
            j.conn
                .execute(
                    "INSERT INTO migrations (name, unix, outcome) VALUES (?1, ?2, ?3)",
                    params![migration.name, now(), text],
                )
                .map_err(sql(&j.path))?;
            Ok(Some((outcome, moves)))
        })?;
        let Some((mut outcome, moves)) = migrated else {
            return Ok(None);
        };
        outcome.folders = moves.iter().filter(|m| rename_folder(m)).count();
        if outcome.folders > 0 {
            let text = serde_json::to_string(&outcome).unwrap_or_default();
            let recorded = self.conn.execute(
                "UPDATE migrations SET outcome = ?1 WHERE name = ?2",
                params![text, migration.name],
            );
            if let Err(e) = recorded {
                tracing::warn!("journal migration `{}`: outcome not recorded: {e}", migration.name);
            }
        }
        Ok(Some(outcome))
    }

    fn job_ids(&self) -> Result<Vec<i64>> {
        let mut q =
            self.conn.prepare("SELECT id FROM jobs ORDER BY id").map_err(sql(&self.path))?;
        let ids = q.query_map([], |r| r.get(0)).map_err(sql(&self.path))?;
        ids.collect::<rusqlite::Result<_>>().map_err(sql(&self.path))
    }

    fn migrate_job(
        &self,
        job: i64,
        migration: &SpecMigration,
        outcome: &mut MigrationOutcome,
        moves: &mut Vec<FolderMove>,
    ) -> Result<()> {
        let path = &self.path;
        let plan_text: String = self
            .conn
            .query_row("SELECT plan FROM jobs WHERE id = ?1", [job], |r| r.get(0))
            .map_err(sql(path))?;
        let mut plan = parse(&plan_text);
        let versions: BTreeMap<String, u32> = plan["tasks"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|t| {
                let name = t["name"].as_str()?.to_owned();
                let version = t.get("version").and_then(Value::as_u64).unwrap_or(0);
                Some((name, u32::try_from(version).ok()?))
            })
            .collect();
        let mut q = self
            .conn
            .prepare("SELECT id, name, kind, spec, deps, key, out FROM tasks WHERE job_id = ?1")
            .map_err(sql(path))?;
        let rows: Vec<Row> = q
            .query_map([job], |r| {
                Ok(Row {
                    id: r.get(0)?,
                    name: r.get(1)?,
                    kind: r.get(2)?,
                    spec: parse(&r.get::<_, String>(3)?),
                    deps: serde_json::from_str(&r.get::<_, String>(4)?).unwrap_or_default(),
                    key: r.get(5)?,
                    out: PathBuf::from(r.get::<_, String>(6)?),
                })
            })
            .map_err(sql(path))?
            .collect::<rusqlite::Result<_>>()
            .map_err(sql(path))?;
        // (old key, new key) by task name, filled in dependency order.
        let mut keys: BTreeMap<String, (String, String)> = BTreeMap::new();
        let mut new_specs: BTreeMap<String, Value> = BTreeMap::new();
        let mut left: Vec<&Row> = rows.iter().collect();
        while !left.is_empty() {
            let (ready, waiting): (Vec<&Row>, Vec<&Row>) =
                left.into_iter().partition(|t| t.deps.iter().all(|d| keys.contains_key(d)));
            if ready.is_empty() {
                return Err(Error::Journal {
                    path: path.clone(),
                    reason: format!(
                        "job {job}: task `{}` depends on tasks the job does not have",
                        waiting[0].name
                    ),
                });
            }
            for t in ready {
                let version = versions.get(&t.name).copied().unwrap_or(0);
                let inputs = |new: bool| {
                    let mut v: Vec<(&str, &str)> = t
                        .deps
                        .iter()
                        .map(|d| {
                            let (old, fresh) = &keys[d];
                            (d.as_str(), if new { fresh.as_str() } else { old.as_str() })
                        })
                        .collect();
                    v.sort();
                    v
                };
                let checks = content_key(&t.kind, version, &t.spec, &inputs(false)) == t.key;
                let new_key = if checks {
                    let spec = (migration.rewrite)(&t.kind, &t.spec).unwrap_or(t.spec.clone());
                    let key = content_key(&t.kind, version, &spec, &inputs(true));
                    if spec != t.spec {
                        new_specs.insert(t.name.clone(), spec);
                    }
                    key
                } else {
                    outcome.stale += 1;
                    t.key.clone()
                };
                keys.insert(t.name.clone(), (t.key.clone(), new_key));
            }
            left = waiting;
        }
        let mut changed = false;
        for t in &rows {
            let (old, new) = &keys[&t.name];
            let spec = new_specs.get(&t.name);
            if old == new && spec.is_none() {
                continue;
            }
            changed = true;
            let spec = serde_json::to_string(spec.unwrap_or(&t.spec)).unwrap_or_default();
            let out = match self.unfinished_folder(t, old, new)? {
                Some(to) => {
                    if !moves.iter().any(|m| m.from == t.out) {
                        moves.push(FolderMove { from: t.out.clone(), to: to.clone() });
                    }
                    to
                }
                None => t.out.clone(),
            };
            self.conn
                .execute(
                    "UPDATE tasks SET spec = ?1, key = ?2, out = ?3 WHERE id = ?4",
                    params![spec, new, out.to_string_lossy(), t.id],
                )
                .map_err(sql(path))?;
            if old != new {
                outcome.artifacts += self
                    .conn
                    .execute(
                        "UPDATE OR IGNORE artifacts SET key = ?1 WHERE key = ?2",
                        params![new, old],
                    )
                    .map_err(sql(path))?;
            }
            outcome.tasks += 1;
        }
        if let Some(tasks) = plan["tasks"].as_array_mut() {
            for t in tasks {
                if let Some(spec) = t["name"].as_str().and_then(|n| new_specs.get(n)) {
                    t["spec"] = spec.clone();
                }
            }
        }
        if changed {
            self.conn
                .execute("UPDATE jobs SET plan = ?1 WHERE id = ?2", params![plan.to_string(), job])
                .map_err(sql(path))?;
        }
        Ok(())
    }

    /// The new name of `t`'s output folder if it is an unfinished task's, named as the scheduler
    /// names a planned task's (`KIND-` and its key's first 16 digits) under its old key, and no
    /// artifact names it.
    fn unfinished_folder(&self, t: &Row, old: &str, new: &str) -> Result<Option<PathBuf>> {
        let short = |key: &str| format!("{}-{}", t.kind, key.get(..16).unwrap_or(key));
        if old == new || t.out.file_name() != Some(short(old).as_ref()) {
            return Ok(None);
        }
        let made: bool = self
            .conn
            .query_row(
                "SELECT COUNT(*) > 0 FROM artifacts WHERE out = ?1",
                [t.out.to_string_lossy()],
                |r| r.get(0),
            )
            .map_err(sql(&self.path))?;
        Ok((!made).then(|| t.out.with_file_name(short(new))))
    }
}

/// Renames an unfinished task's folder to its new name unless that name is taken; whether it
/// did. A folder never made (the task had not started) needs no move.
fn rename_folder(m: &FolderMove) -> bool {
    if !m.from.exists() || m.to.exists() {
        return false;
    }
    match std::fs::rename(&m.from, &m.to) {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!(
                "journal migration: {} stays where it is ({e}); its task starts afresh in {}",
                m.from.display(),
                m.to.display()
            );
            false
        }
    }
}
