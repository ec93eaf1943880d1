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
//! old key moves to the new one (its output folder keeps the name it was made under). A task
//! whose key does not check (made by an older kind version: stale already) is left as it is.

use std::collections::BTreeMap;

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
}

/// A task row, as the migration reads it.
struct Row {
    id: i64,
    name: String,
    kind: String,
    spec: Value,
    deps: Vec<String>,
    key: String,
}

impl Journal {
    /// Runs `migration` unless this journal has run it; returns what it changed (`None`: it had
    /// run before).
    pub fn migrate_specs(&mut self, migration: &SpecMigration) -> Result<Option<MigrationOutcome>> {
        self.conn
            .execute_batch(
                "CREATE TABLE IF NOT EXISTS migrations (
                    name TEXT PRIMARY KEY, unix REAL NOT NULL, outcome TEXT NOT NULL)",
            )
            .map_err(sql(&self.path))?;
        self.transaction(|j| {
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
            for job in j.job_ids()? {
                j.migrate_job(job, migration, &mut outcome)?;
            }
            let text = serde_json::to_string(&outcome).unwrap_or_default();
            j.conn
                .execute(
                    "INSERT INTO migrations (name, unix, outcome) VALUES (?1, ?2, ?3)",
                    params![migration.name, now(), text],
                )
                .map_err(sql(&j.path))?;
            Ok(Some(outcome))
        })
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
            .prepare("SELECT id, name, kind, spec, deps, key FROM tasks WHERE job_id = ?1")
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
            self.conn
                .execute(
                    "UPDATE tasks SET spec = ?1, key = ?2 WHERE id = ?3",
                    params![spec, new, t.id],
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
}
