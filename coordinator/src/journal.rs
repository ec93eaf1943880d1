//! The coordinator's journal: jobs, tasks, attempts, agents, metrics, checkpoints, artifacts and
//! events in SQLite (WAL). Every state change is written here before it is acknowledged to anyone;
//! a restarted coordinator rebuilds its state from these tables alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{Connection, OptionalExtension, params};

use hdmi_shared::api::{JobState, SweepState, TaskState, TrialState};

use crate::error::{Error, Result};

pub mod specs;

pub use specs::{MigrationOutcome, SpecMigration};

/// Seconds since the epoch.
pub fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Reads column `idx` as a state enum (stored as its proto number), refusing numbers it does not
/// know.
fn state_column<S: TryFrom<i32>>(r: &rusqlite::Row<'_>, idx: usize) -> rusqlite::Result<S> {
    let n: i32 = r.get(idx)?;
    S::try_from(n).map_err(|_| {
        let why = format!("column {idx} holds state {n}, which this coordinator does not know");
        rusqlite::Error::FromSqlConversionFailure(idx, rusqlite::types::Type::Integer, why.into())
    })
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY, name TEXT NOT NULL, config TEXT NOT NULL, plan TEXT NOT NULL,
    out TEXT NOT NULL, state INTEGER NOT NULL, error TEXT NOT NULL DEFAULT '',
    created REAL NOT NULL, finished REAL NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS tasks (
    id INTEGER PRIMARY KEY, job_id INTEGER NOT NULL REFERENCES jobs(id), name TEXT NOT NULL,
    kind TEXT NOT NULL, spec TEXT NOT NULL, deps TEXT NOT NULL, key TEXT NOT NULL,
    out TEXT NOT NULL, state INTEGER NOT NULL, attempts INTEGER NOT NULL DEFAULT 0,
    worker TEXT NOT NULL DEFAULT '', cached INTEGER NOT NULL DEFAULT 0,
    error TEXT NOT NULL DEFAULT '', not_before REAL NOT NULL DEFAULT 0,
    summary TEXT NOT NULL DEFAULT 'null', follows TEXT NOT NULL DEFAULT '[]',
    UNIQUE (job_id, name));
CREATE TABLE IF NOT EXISTS attempts (
    task_id INTEGER NOT NULL REFERENCES tasks(id), attempt INTEGER NOT NULL,
    worker TEXT NOT NULL, started REAL NOT NULL, ended REAL NOT NULL DEFAULT 0,
    outcome TEXT NOT NULL DEFAULT 'running', error TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (task_id, attempt));
CREATE TABLE IF NOT EXISTS agents (
    id TEXT PRIMARY KEY, info TEXT NOT NULL, registered REAL NOT NULL, last_seen REAL NOT NULL);
CREATE TABLE IF NOT EXISTS metrics (
    task_id INTEGER NOT NULL, step INTEGER NOT NULL, name TEXT NOT NULL, value REAL NOT NULL,
    unix REAL NOT NULL);
CREATE TABLE IF NOT EXISTS checkpoints (
    task_id INTEGER NOT NULL, attempt INTEGER NOT NULL, step INTEGER NOT NULL,
    path TEXT NOT NULL, sha256 TEXT NOT NULL, unix REAL NOT NULL);
CREATE TABLE IF NOT EXISTS artifacts (
    key TEXT PRIMARY KEY, task_id INTEGER NOT NULL, out TEXT NOT NULL, summary TEXT NOT NULL,
    created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, job_id INTEGER NOT NULL, unix REAL NOT NULL,
    task TEXT NOT NULL, body TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sweeps (
    id INTEGER PRIMARY KEY, name TEXT NOT NULL, sweep TEXT NOT NULL, state INTEGER NOT NULL,
    error TEXT NOT NULL DEFAULT '', created REAL NOT NULL, finished REAL NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS trials (
    sweep_id INTEGER NOT NULL REFERENCES sweeps(id), idx INTEGER NOT NULL, point TEXT NOT NULL,
    jobs TEXT NOT NULL, state INTEGER NOT NULL, value REAL, error TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (sweep_id, idx));
CREATE TABLE IF NOT EXISTS exploits (
    sweep_id INTEGER NOT NULL REFERENCES sweeps(id), trial INTEGER NOT NULL,
    step INTEGER NOT NULL, source INTEGER NOT NULL, source_task INTEGER NOT NULL,
    source_step INTEGER NOT NULL, point TEXT NOT NULL, job INTEGER NOT NULL, unix REAL NOT NULL);
CREATE INDEX IF NOT EXISTS events_by_job ON events (job_id, seq);
CREATE INDEX IF NOT EXISTS metrics_by_task ON metrics (task_id, step);
";

/// A task row as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskRecord {
    /// Id.
    pub id: u64,
    /// Its job.
    pub job_id: u64,
    /// Name in the job.
    pub name: String,
    /// Kind.
    pub kind: String,
    /// Spec (JSON).
    pub spec: serde_json::Value,
    /// Names of the tasks it depends on.
    pub deps: Vec<String>,
    /// The deps it follows while they run ([`crate::dag::TaskSpec::follows`]).
    pub follows: Vec<String>,
    /// Content address.
    pub key: String,
    /// Output folder.
    pub out: PathBuf,
    /// Its state.
    pub state: TaskState,
    /// Attempts started.
    pub attempts: u32,
    /// The agent of the current attempt.
    pub worker: String,
    /// Done from the cache.
    pub cached: bool,
    /// Last error.
    pub error: String,
    /// Earliest time of the next attempt (unix seconds; retry backoff).
    pub not_before: f64,
    /// Result summary once done.
    pub summary: serde_json::Value,
}

/// A job row as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRecord {
    /// Id.
    pub id: u64,
    /// Name.
    pub name: String,
    /// The submitted config text.
    pub config: String,
    /// The resolved plan (JSON).
    pub plan: serde_json::Value,
    /// Run folder.
    pub out: PathBuf,
    /// Its state.
    pub state: JobState,
    /// Why it failed.
    pub error: String,
    /// Unix seconds.
    pub created: f64,
    /// Unix seconds (0 while running).
    pub finished: f64,
}

/// A sweep row as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepRecord {
    /// Id.
    pub id: u64,
    /// Name.
    pub name: String,
    /// The submitted sweep file, self-contained (its base inline).
    pub sweep: String,
    /// Its state.
    pub state: SweepState,
    /// Why it failed.
    pub error: String,
    /// Unix seconds.
    pub created: f64,
    /// Unix seconds (0 while running).
    pub finished: f64,
}

/// A trial row as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialRecord {
    /// Its sweep.
    pub sweep_id: u64,
    /// Its number in the sweep (0-based, the order of proposal).
    pub index: u64,
    /// Its parameters (JSON object: path → value).
    pub point: serde_json::Value,
    /// Its jobs, one per seed; under PBT, one per exploit step, the current one last.
    pub jobs: Vec<u64>,
    /// Its state.
    pub state: TrialState,
    /// Its objective (mean over its jobs), once known.
    pub value: Option<f64>,
    /// Why it failed.
    pub error: String,
}

/// A PBT exploit step: a trial continued from another trial's checkpoint with new parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct ExploitRecord {
    /// Its sweep.
    pub sweep_id: u64,
    /// The trial that exploited.
    pub trial: u64,
    /// Its training step when it did.
    pub step: u64,
    /// The trial whose checkpoint it took.
    pub source: u64,
    /// The source's task, and the step of the checkpoint taken.
    pub source_task: u64,
    /// The checkpoint's step.
    pub source_step: u64,
    /// The explored parameters.
    pub point: serde_json::Value,
    /// The job that continues the trial.
    pub job: u64,
}

/// One attempt of a task.
#[derive(Clone, Debug, PartialEq)]
pub struct AttemptRecord {
    /// Task.
    pub task_id: u64,
    /// Attempt number.
    pub attempt: u32,
    /// Agent.
    pub worker: String,
    /// Unix seconds.
    pub started: f64,
    /// Unix seconds (0 while running).
    pub ended: f64,
    /// `running`, `done`, `failed`, `lost`, `cancelled`.
    pub outcome: String,
    /// Error, if any.
    pub error: String,
}

/// A journaled checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointRecord {
    /// The attempt that wrote it.
    pub attempt: u32,
    /// Its step.
    pub step: u64,
    /// Its folder, relative to the task's output folder.
    pub path: String,
    /// sha256 of its manifest.
    pub sha256: String,
    /// The agent of that attempt.
    pub agent: String,
}

/// The SQLite journal.
pub struct Journal {
    conn: Connection,
    path: PathBuf,
}

fn sql(path: &Path) -> impl Fn(rusqlite::Error) -> Error + '_ {
    move |e| Error::Journal { path: path.to_owned(), reason: e.to_string() }
}

fn json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "null".into())
}

/// Brings a journal written by an older coordinator up to [`SCHEMA`]: columns added since are
/// added with their defaults (which mean what an older coordinator did).
fn migrate(conn: &Connection) -> rusqlite::Result<()> {
    let columns: Vec<String> = conn
        .prepare("SELECT name FROM pragma_table_info('tasks')")?
        .query_map([], |r| r.get(0))?
        .collect::<rusqlite::Result<_>>()?;
    if !columns.iter().any(|c| c == "follows") {
        conn.execute_batch("ALTER TABLE tasks ADD COLUMN follows TEXT NOT NULL DEFAULT '[]'")?;
    }
    Ok(())
}

/// A task's checkpoints with the agent that wrote each, read by [`checkpoint_row`].
const CHECKPOINTS: &str = "SELECT c.attempt, c.step, c.path, c.sha256, a.worker FROM checkpoints c
     JOIN attempts a ON a.task_id = c.task_id AND a.attempt = c.attempt WHERE c.task_id = ?1";

fn checkpoint_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<CheckpointRecord> {
    Ok(CheckpointRecord {
        attempt: r.get(0)?,
        step: r.get::<_, i64>(1)? as u64,
        path: r.get(2)?,
        sha256: r.get(3)?,
        agent: r.get(4)?,
    })
}

fn parse(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or(serde_json::Value::Null)
}

/// How a journal write reaches the disk.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    /// SQLite `synchronous = FULL`: a transaction is on disk when its write returns, so a
    /// power loss loses no acknowledged state transition (the default).
    #[default]
    Full,
    /// `synchronous = NORMAL`: in WAL mode a power loss may undo the last transactions (never
    /// corrupt the file); fewer fsyncs, for run roots on slow disks.
    Normal,
}

impl std::str::FromStr for Durability {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "full" => Ok(Self::Full),
            "normal" => Ok(Self::Normal),
            other => Err(format!("`{other}` is not full or normal")),
        }
    }
}

/// Runs `read` on a reader of its own ([`Journal::reader`]) of the journal at `path`, on a
/// blocking thread: what the API and the dashboard read at length, outside the scheduler's lock.
pub async fn read<T: Send + 'static>(
    path: PathBuf,
    read: impl FnOnce(&Journal) -> Result<T> + Send + 'static,
) -> Result<T> {
    let at = path.clone();
    tokio::task::spawn_blocking(move || read(&Journal::reader(&path)?))
        .await
        .map_err(|e| Error::Journal { path: at, reason: format!("the reading thread: {e}") })?
}

impl Journal {
    /// Opens (creating if needed) the journal at `path`, in WAL mode, writing as `durability`
    /// says.
    pub fn open(path: &Path, durability: Durability) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)
                .map_err(|e| Error::Journal { path: path.to_owned(), reason: e.to_string() })?;
        }
        let conn = Connection::open(path).map_err(sql(path))?;
        conn.pragma_update(None, "journal_mode", "WAL").map_err(sql(path))?;
        let synchronous = match durability {
            Durability::Full => "FULL",
            Durability::Normal => "NORMAL",
        };
        conn.pragma_update(None, "synchronous", synchronous).map_err(sql(path))?;
        conn.pragma_update(None, "foreign_keys", "ON").map_err(sql(path))?;
        conn.busy_timeout(std::time::Duration::from_secs(5)).map_err(sql(path))?;
        conn.execute_batch(SCHEMA).map_err(sql(path))?;
        migrate(&conn).map_err(sql(path))?;
        Ok(Self { conn, path: path.to_owned() })
    }

    /// Opens an existing journal to read only: a second connection beside the scheduler's, so
    /// that long reads (event backlogs, metric series) take neither its lock nor its writes'
    /// time (WAL readers see the last commit and block no writer).
    pub fn reader(path: &Path) -> Result<Self> {
        let flags =
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = Connection::open_with_flags(path, flags).map_err(sql(path))?;
        conn.busy_timeout(std::time::Duration::from_secs(5)).map_err(sql(path))?;
        Ok(Self { conn, path: path.to_owned() })
    }

    /// Removes the progress events of finished jobs (done, failed or cancelled) that ended more
    /// than `older_than` seconds before `now`, keeping each task's last one; returns how many
    /// went. States, logs, metrics and checkpoints stay.
    pub fn compact_progress(&mut self, older_than: f64, now: f64) -> Result<u64> {
        let finished = [JobState::Done as i32, JobState::Failed as i32, JobState::Cancelled as i32];
        self.transaction(|j| {
            let removed = j
                .conn
                .execute(
                    "DELETE FROM events WHERE json_extract(body, '$.progress') IS NOT NULL
                       AND job_id IN (SELECT id FROM jobs WHERE state IN (?1, ?2, ?3)
                                      AND finished > 0 AND finished < ?4)
                       AND seq NOT IN (SELECT MAX(seq) FROM events
                                       WHERE json_extract(body, '$.progress') IS NOT NULL
                                       GROUP BY job_id, task)",
                    params![finished[0], finished[1], finished[2], now - older_than],
                )
                .map_err(sql(&j.path))?;
            Ok(removed as u64)
        })
    }

    /// The journal's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs `f` in one transaction.
    pub fn transaction<T>(&mut self, f: impl FnOnce(&Self) -> Result<T>) -> Result<T> {
        self.conn.execute_batch("BEGIN IMMEDIATE").map_err(sql(&self.path))?;
        match f(self) {
            Ok(v) => {
                self.conn.execute_batch("COMMIT").map_err(sql(&self.path))?;
                Ok(v)
            }
            Err(e) => {
                let _ = self.conn.execute_batch("ROLLBACK");
                Err(e)
            }
        }
    }

    /// The rows of `query` with `params`, each read by `row`.
    fn select<T, P: rusqlite::Params>(
        &self,
        query: &str,
        params: P,
        row: impl FnMut(&rusqlite::Row<'_>) -> rusqlite::Result<T>,
    ) -> Result<Vec<T>> {
        let mut stmt = self.conn.prepare(query).map_err(sql(&self.path))?;
        let rows = stmt.query_map(params, row).map_err(sql(&self.path))?;
        rows.collect::<rusqlite::Result<_>>().map_err(sql(&self.path))
    }

    /// Runs one statement.
    fn exec<P: rusqlite::Params>(&self, statement: &str, params: P) -> Result<()> {
        self.conn.execute(statement, params).map_err(sql(&self.path))?;
        Ok(())
    }

    /// Runs one INSERT and returns the new row's id.
    fn insert<P: rusqlite::Params>(&self, statement: &str, params: P) -> Result<u64> {
        self.exec(statement, params)?;
        Ok(self.conn.last_insert_rowid() as u64)
    }

    /// Inserts a job and returns its id.
    pub fn insert_job(&self, job: &JobRecord) -> Result<u64> {
        self.insert(
            "INSERT INTO jobs (name, config, plan, out, state, error, created, finished)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![
                job.name,
                job.config,
                json(&job.plan),
                job.out.to_string_lossy(),
                job.state as i32,
                job.error,
                job.created,
                job.finished
            ],
        )
    }

    /// Updates a job's out folder, state, error and end time.
    pub fn update_job(&self, job: &JobRecord) -> Result<()> {
        self.exec(
            "UPDATE jobs SET out = ?2, state = ?3, error = ?4, finished = ?5 WHERE id = ?1",
            params![
                job.id as i64,
                job.out.to_string_lossy(),
                job.state as i32,
                job.error,
                job.finished
            ],
        )
    }

    /// Inserts a task and returns its id.
    pub fn insert_task(&self, t: &TaskRecord) -> Result<u64> {
        self.insert(
            "INSERT INTO tasks (job_id, name, kind, spec, deps, key, out, state, attempts,
                worker, cached, error, not_before, summary, follows)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15)",
            params![
                t.job_id as i64,
                t.name,
                t.kind,
                json(&t.spec),
                json(&t.deps),
                t.key,
                t.out.to_string_lossy(),
                t.state as i32,
                t.attempts,
                t.worker,
                t.cached,
                t.error,
                t.not_before,
                json(&t.summary),
                json(&t.follows)
            ],
        )
    }

    /// Updates a task's mutable fields.
    pub fn update_task(&self, t: &TaskRecord) -> Result<()> {
        self.exec(
            "UPDATE tasks SET state = ?2, attempts = ?3, worker = ?4, cached = ?5, error = ?6,
                not_before = ?7, summary = ?8 WHERE id = ?1",
            params![
                t.id as i64,
                t.state as i32,
                t.attempts,
                t.worker,
                t.cached,
                t.error,
                t.not_before,
                json(&t.summary)
            ],
        )
    }

    /// Records the start of an attempt.
    pub fn start_attempt(&self, task_id: u64, attempt: u32, worker: &str, now: f64) -> Result<()> {
        self.exec(
            "INSERT OR REPLACE INTO attempts (task_id, attempt, worker, started)
             VALUES (?1, ?2, ?3, ?4)",
            params![task_id as i64, attempt, worker, now],
        )
    }

    /// Records the end of an attempt.
    pub fn end_attempt(
        &self,
        task_id: u64,
        attempt: u32,
        outcome: &str,
        error: &str,
        now: f64,
    ) -> Result<()> {
        self.exec(
            "UPDATE attempts SET ended = ?3, outcome = ?4, error = ?5
             WHERE task_id = ?1 AND attempt = ?2",
            params![task_id as i64, attempt, now, outcome, error],
        )
    }

    /// Records (or refreshes) an agent.
    pub fn upsert_agent(&self, id: &str, info: &serde_json::Value, now: f64) -> Result<()> {
        self.exec(
            "INSERT INTO agents (id, info, registered, last_seen) VALUES (?1, ?2, ?3, ?3)
             ON CONFLICT(id) DO UPDATE SET info = ?2, last_seen = ?3",
            params![id, json(info), now],
        )
    }

    /// Records a metric.
    pub fn insert_metric(
        &self,
        task_id: u64,
        step: u64,
        name: &str,
        value: f64,
        now: f64,
    ) -> Result<()> {
        self.exec(
            "INSERT INTO metrics (task_id, step, name, value, unix) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![task_id as i64, step as i64, name, value, now],
        )
    }

    /// Records a checkpoint.
    pub fn insert_checkpoint(
        &self,
        task_id: u64,
        attempt: u32,
        step: u64,
        path: &str,
        sha256: &str,
        now: f64,
    ) -> Result<()> {
        self.exec(
            "INSERT INTO checkpoints (task_id, attempt, step, path, sha256, unix)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![task_id as i64, attempt, step as i64, path, sha256, now],
        )
    }

    /// A task's best checkpoint for a score reported at `step`: the latest at or before it, else
    /// its first (a score reported before any checkpoint).
    pub fn checkpoint_for_step(&self, task_id: u64, step: u64) -> Result<Option<CheckpointRecord>> {
        let all = self.select(
            &format!("{CHECKPOINTS} ORDER BY c.step, c.rowid"),
            params![task_id as i64],
            checkpoint_row,
        )?;
        let first = all.first().cloned();
        Ok(all.into_iter().rev().find(|c| c.step <= step).or(first))
    }

    /// The latest checkpoint of a task.
    pub fn latest_checkpoint(&self, task_id: u64) -> Result<Option<CheckpointRecord>> {
        self.conn
            .query_row(
                &format!("{CHECKPOINTS} ORDER BY c.step DESC, c.rowid DESC LIMIT 1"),
                params![task_id as i64],
                checkpoint_row,
            )
            .optional()
            .map_err(sql(&self.path))
    }

    /// Records an artifact (a done task's output, by content address). An artifact already
    /// recorded under `key` is replaced only when its folder is gone (the cache could not serve
    /// it, so the task ran again); one whose folder still holds it stays, and the new output is
    /// not recorded: a key never names two different outputs. Returns whether it was recorded.
    pub fn insert_artifact(
        &self,
        key: &str,
        task_id: u64,
        out: &Path,
        summary: &serde_json::Value,
        now: f64,
    ) -> Result<bool> {
        if let Some((_, existing, _)) = self.artifact(key)?
            && existing != out
            && existing.exists()
        {
            return Ok(false);
        }
        self.exec(
            "INSERT INTO artifacts (key, task_id, out, summary, created)
             VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT (key) DO UPDATE SET task_id = ?2, out = ?3, summary = ?4, created = ?5",
            params![key, task_id as i64, out.to_string_lossy(), json(summary), now],
        )?;
        Ok(true)
    }

    /// Drops artifact `key` from the cache (its folder failed its check).
    pub fn delete_artifact(&self, key: &str) -> Result<()> {
        self.exec("DELETE FROM artifacts WHERE key = ?1", params![key])
    }

    /// How many attempts of each task ended `requeued` (an input went back to the queue).
    pub fn requeued_attempts(&self) -> Result<BTreeMap<u64, u32>> {
        let rows = self.select(
            "SELECT task_id, COUNT(*) FROM attempts WHERE outcome = 'requeued' GROUP BY task_id",
            [],
            |r| Ok((r.get::<_, i64>(0)? as u64, r.get::<_, i64>(1)? as u32)),
        )?;
        Ok(rows.into_iter().collect())
    }

    /// The artifact with content address `key`: (producing task, out folder, summary).
    pub fn artifact(&self, key: &str) -> Result<Option<(u64, PathBuf, serde_json::Value)>> {
        self.conn
            .query_row(
                "SELECT task_id, out, summary FROM artifacts WHERE key = ?1",
                params![key],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)? as u64,
                        PathBuf::from(r.get::<_, String>(1)?),
                        parse(&r.get::<_, String>(2)?),
                    ))
                },
            )
            .optional()
            .map_err(sql(&self.path))
    }

    /// Appends an event; returns its sequence number.
    pub fn insert_event(
        &self,
        job_id: u64,
        task: &str,
        body: &serde_json::Value,
        now: f64,
    ) -> Result<u64> {
        self.insert(
            "INSERT INTO events (job_id, unix, task, body) VALUES (?1, ?2, ?3, ?4)",
            params![job_id as i64, now, task, json(body)],
        )
    }

    /// A job's events after `after_seq`, at most `limit` of them: (seq, unix, task, body).
    pub fn events(
        &self,
        job_id: u64,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<(u64, f64, String, serde_json::Value)>> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        self.select(
            "SELECT seq, unix, task, body FROM events WHERE job_id = ?1 AND seq > ?2
             ORDER BY seq LIMIT ?3",
            params![job_id as i64, after_seq as i64, limit],
            |r| {
                Ok((
                    r.get::<_, i64>(0)? as u64,
                    r.get::<_, f64>(1)?,
                    r.get::<_, String>(2)?,
                    parse(&r.get::<_, String>(3)?),
                ))
            },
        )
    }

    /// Every job.
    pub fn jobs(&self) -> Result<Vec<JobRecord>> {
        self.select(
            "SELECT id, name, config, plan, out, state, error, created, finished FROM jobs
             ORDER BY id",
            [],
            |r| {
                Ok(JobRecord {
                    id: r.get::<_, i64>(0)? as u64,
                    name: r.get(1)?,
                    config: r.get(2)?,
                    plan: parse(&r.get::<_, String>(3)?),
                    out: PathBuf::from(r.get::<_, String>(4)?),
                    state: state_column(r, 5)?,
                    error: r.get(6)?,
                    created: r.get(7)?,
                    finished: r.get(8)?,
                })
            },
        )
    }

    /// Every task.
    pub fn tasks(&self) -> Result<Vec<TaskRecord>> {
        self.select(
            "SELECT id, job_id, name, kind, spec, deps, key, out, state, attempts, worker,
                cached, error, not_before, summary, follows FROM tasks ORDER BY id",
            [],
            |r| {
                Ok(TaskRecord {
                    id: r.get::<_, i64>(0)? as u64,
                    job_id: r.get::<_, i64>(1)? as u64,
                    name: r.get(2)?,
                    kind: r.get(3)?,
                    spec: parse(&r.get::<_, String>(4)?),
                    deps: serde_json::from_str(&r.get::<_, String>(5)?).unwrap_or_default(),
                    key: r.get(6)?,
                    out: PathBuf::from(r.get::<_, String>(7)?),
                    state: state_column(r, 8)?,
                    attempts: r.get(9)?,
                    worker: r.get(10)?,
                    cached: r.get(11)?,
                    error: r.get(12)?,
                    not_before: r.get(13)?,
                    summary: parse(&r.get::<_, String>(14)?),
                    follows: serde_json::from_str(&r.get::<_, String>(15)?).unwrap_or_default(),
                })
            },
        )
    }

    /// Every attempt of a task, in order.
    pub fn attempts(&self, task_id: u64) -> Result<Vec<AttemptRecord>> {
        self.select(
            "SELECT task_id, attempt, worker, started, ended, outcome, error FROM attempts
             WHERE task_id = ?1 ORDER BY attempt",
            params![task_id as i64],
            |r| {
                Ok(AttemptRecord {
                    task_id: r.get::<_, i64>(0)? as u64,
                    attempt: r.get(1)?,
                    worker: r.get(2)?,
                    started: r.get(3)?,
                    ended: r.get(4)?,
                    outcome: r.get(5)?,
                    error: r.get(6)?,
                })
            },
        )
    }

    /// Inserts a sweep and returns its id.
    pub fn insert_sweep(&self, r: &SweepRecord) -> Result<u64> {
        self.insert(
            "INSERT INTO sweeps (name, sweep, state, error, created, finished)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![r.name, r.sweep, r.state as i32, r.error, r.created, r.finished],
        )
    }

    /// Updates a sweep's state, error and end time.
    pub fn update_sweep(&self, r: &SweepRecord) -> Result<()> {
        self.exec(
            "UPDATE sweeps SET state = ?2, error = ?3, finished = ?4 WHERE id = ?1",
            params![r.id as i64, r.state as i32, r.error, r.finished],
        )
    }

    /// Every sweep.
    pub fn sweeps(&self) -> Result<Vec<SweepRecord>> {
        self.select(
            "SELECT id, name, sweep, state, error, created, finished FROM sweeps ORDER BY id",
            [],
            |r| {
                Ok(SweepRecord {
                    id: r.get::<_, i64>(0)? as u64,
                    name: r.get(1)?,
                    sweep: r.get(2)?,
                    state: state_column(r, 3)?,
                    error: r.get(4)?,
                    created: r.get(5)?,
                    finished: r.get(6)?,
                })
            },
        )
    }

    /// Inserts or replaces a trial.
    pub fn upsert_trial(&self, t: &TrialRecord) -> Result<()> {
        self.exec(
            "INSERT OR REPLACE INTO trials (sweep_id, idx, point, jobs, state, value, error)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                t.sweep_id as i64,
                t.index as i64,
                json(&t.point),
                json(&t.jobs),
                t.state as i32,
                t.value,
                t.error
            ],
        )
    }

    /// Records a PBT exploit step.
    pub fn insert_exploit(&self, e: &ExploitRecord) -> Result<()> {
        self.exec(
            "INSERT INTO exploits (sweep_id, trial, step, source, source_task, source_step,
             point, job, unix) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
            params![
                e.sweep_id as i64,
                e.trial as i64,
                e.step as i64,
                e.source as i64,
                e.source_task as i64,
                e.source_step as i64,
                json(&e.point),
                e.job as i64,
                now()
            ],
        )
    }

    /// A sweep's exploit steps, in order.
    pub fn exploits(&self, sweep_id: u64) -> Result<Vec<ExploitRecord>> {
        self.select(
            "SELECT trial, step, source, source_task, source_step, point, job FROM exploits
             WHERE sweep_id = ?1 ORDER BY rowid",
            params![sweep_id as i64],
            |r| {
                Ok(ExploitRecord {
                    sweep_id,
                    trial: r.get::<_, i64>(0)? as u64,
                    step: r.get::<_, i64>(1)? as u64,
                    source: r.get::<_, i64>(2)? as u64,
                    source_task: r.get::<_, i64>(3)? as u64,
                    source_step: r.get::<_, i64>(4)? as u64,
                    point: parse(&r.get::<_, String>(5)?),
                    job: r.get::<_, i64>(6)? as u64,
                })
            },
        )
    }

    /// Every trial of every sweep, by sweep and index.
    pub fn trials(&self) -> Result<Vec<TrialRecord>> {
        self.select(
            "SELECT sweep_id, idx, point, jobs, state, value, error FROM trials
             ORDER BY sweep_id, idx",
            [],
            |r| {
                Ok(TrialRecord {
                    sweep_id: r.get::<_, i64>(0)? as u64,
                    index: r.get::<_, i64>(1)? as u64,
                    point: parse(&r.get::<_, String>(2)?),
                    jobs: serde_json::from_str(&r.get::<_, String>(3)?).unwrap_or_default(),
                    state: state_column(r, 4)?,
                    value: r.get(5)?,
                    error: r.get(6)?,
                })
            },
        )
    }

    /// The metric `name` of the tasks `task_ids`, in the order they were journaled:
    /// (journal row, task id, step, value).
    pub fn metric_series(&self, task_ids: &[u64], name: &str) -> Result<Vec<(i64, u64, u64, f64)>> {
        self.metric_series_after(task_ids, name, 0)
    }

    /// [`Journal::metric_series`] from journal row `after` on (exclusive).
    pub fn metric_series_after(
        &self,
        task_ids: &[u64],
        name: &str,
        after: i64,
    ) -> Result<Vec<(i64, u64, u64, f64)>> {
        let mut stmt = self
            .conn
            .prepare(
                "SELECT rowid, task_id, step, value FROM metrics
                 WHERE task_id = ?1 AND name = ?2 AND rowid > ?3",
            )
            .map_err(sql(&self.path))?;
        let mut out = Vec::new();
        for &id in task_ids {
            let rows = stmt
                .query_map(params![id as i64, name, after], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)? as u64,
                        r.get::<_, i64>(2)? as u64,
                        r.get(3)?,
                    ))
                })
                .map_err(sql(&self.path))?;
            for row in rows {
                out.push(row.map_err(sql(&self.path))?);
            }
        }
        out.sort_by_key(|r| r.0);
        Ok(out)
    }

    /// A task's last value of metric `name`.
    pub fn last_metric(&self, task_id: u64, name: &str) -> Result<Option<f64>> {
        self.conn
            .query_row(
                "SELECT value FROM metrics WHERE task_id = ?1 AND name = ?2
                 ORDER BY step DESC, rowid DESC LIMIT 1",
                params![task_id as i64, name],
                |r| r.get(0),
            )
            .optional()
            .map_err(sql(&self.path))
    }

    /// A task's metrics: (step, name, value).
    pub fn metrics(&self, task_id: u64) -> Result<Vec<(u64, String, f64)>> {
        self.select(
            "SELECT step, name, value FROM metrics WHERE task_id = ?1 ORDER BY rowid",
            params![task_id as i64],
            |r| Ok((r.get::<_, i64>(0)? as u64, r.get(1)?, r.get(2)?)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_journal_from_before_following_tasks_opens_with_their_columns_added() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("journal.sqlite");
        let old = Connection::open(&path).unwrap_or_else(|e| panic!("{e}"));
        old.execute_batch(
            "CREATE TABLE jobs (id INTEGER PRIMARY KEY, name TEXT NOT NULL, config TEXT NOT NULL,
                plan TEXT NOT NULL, out TEXT NOT NULL, state INTEGER NOT NULL,
                error TEXT NOT NULL DEFAULT '', created REAL NOT NULL,
                finished REAL NOT NULL DEFAULT 0);
             CREATE TABLE tasks (id INTEGER PRIMARY KEY, job_id INTEGER NOT NULL REFERENCES jobs(id),
                name TEXT NOT NULL, kind TEXT NOT NULL, spec TEXT NOT NULL, deps TEXT NOT NULL,
                key TEXT NOT NULL, out TEXT NOT NULL, state INTEGER NOT NULL,
                attempts INTEGER NOT NULL DEFAULT 0, worker TEXT NOT NULL DEFAULT '',
                cached INTEGER NOT NULL DEFAULT 0, error TEXT NOT NULL DEFAULT '',
                not_before REAL NOT NULL DEFAULT 0, summary TEXT NOT NULL DEFAULT 'null',
                UNIQUE (job_id, name));
             INSERT INTO jobs (id, name, config, plan, out, state, created)
                VALUES (1, 'j', '', '{}', '/tmp/j', 1, 0);
             INSERT INTO tasks (job_id, name, kind, spec, deps, key, out, state)
                VALUES (1, 'a', 'sleep', '{}', '[]', 'k', '/tmp/a', 2);",
        )
        .unwrap_or_else(|e| panic!("{e}"));
        drop(old);
        let journal = Journal::open(&path, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        let tasks = journal.tasks().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(tasks.len(), 1);
        assert_eq!((tasks[0].name.as_str(), tasks[0].follows.len()), ("a", 0));
        let mut follower = tasks[0].clone();
        follower.name = "b".into();
        follower.deps = vec!["a".into()];
        follower.follows = vec!["a".into()];
        journal.insert_task(&follower).unwrap_or_else(|e| panic!("{e}"));
        drop(journal);
        // Opening again leaves the migrated table as it is.
        let tasks = Journal::open(&path, Durability::Full)
            .and_then(|j| j.tasks())
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(tasks[1].follows, ["a"]);
    }

    #[test]
    fn an_artifact_is_replaced_only_when_its_folder_is_gone() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let journal = Journal::open(&dir.path().join("journal.sqlite"), Durability::Full)
            .unwrap_or_else(|e| panic!("{e}"));
        let (first, second) = (dir.path().join("first"), dir.path().join("second"));
        std::fs::create_dir(&first).unwrap_or_else(|e| panic!("{e}"));
        let put = |out: &Path| {
            journal
                .insert_artifact("k", 1, out, &serde_json::json!({}), 0.0)
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let stored = || journal.artifact("k").unwrap_or_else(|e| panic!("{e}")).map(|a| a.1);
        assert!(put(&first));
        assert!(!put(&second), "a live artifact was replaced by another output");
        assert_eq!(stored(), Some(first.clone()));
        std::fs::remove_dir(&first).unwrap_or_else(|e| panic!("{e}"));
        assert!(put(&second));
        assert_eq!(stored(), Some(second));
    }

    #[test]
    fn journal_writes_reach_the_disk_as_their_durability_says() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("journal.sqlite");
        // SQLite's codes: 1 NORMAL, 2 FULL.
        for (durability, code) in [(Durability::Full, 2), (Durability::Normal, 1)] {
            let journal = Journal::open(&path, durability).unwrap_or_else(|e| panic!("{e}"));
            let synchronous: i64 = journal
                .conn
                .query_row("PRAGMA synchronous", [], |r| r.get(0))
                .unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(synchronous, code, "{durability:?}");
        }
        assert_eq!(Durability::default(), Durability::Full);
        assert_eq!("normal".parse::<Durability>(), Ok(Durability::Normal));
        assert!("fast".parse::<Durability>().unwrap_err().contains("`fast`"));
    }

    #[test]
    fn states_read_back_as_their_enums_and_an_unknown_state_is_refused_naming_its_column() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("journal.sqlite");
        let journal = Journal::open(&path, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        let job = JobRecord {
            id: 0,
            name: "j".into(),
            config: String::new(),
            plan: serde_json::json!({}),
            out: "/tmp/j".into(),
            state: JobState::Cancelled,
            error: String::new(),
            created: 0.0,
            finished: 0.0,
        };
        journal.insert_job(&job).unwrap_or_else(|e| panic!("{e}"));
        let jobs = journal.jobs().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(jobs[0].state, JobState::Cancelled);
        // A state number this build does not know (a newer coordinator's, or a corrupt row).
        journal.conn.execute("UPDATE jobs SET state = 99", []).unwrap_or_else(|e| panic!("{e}"));
        let e = journal.jobs().unwrap_err().to_string();
        assert!(e.contains("column 5 holds state 99, which this coordinator does not know"), "{e}");
    }

    #[test]
    fn compaction_drops_old_finished_jobs_progress_but_each_tasks_last_and_everything_else() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("journal.sqlite");
        let mut journal = Journal::open(&path, Durability::Full).unwrap_or_else(|e| panic!("{e}"));
        let job = |state, finished| JobRecord {
            id: 0,
            name: "j".into(),
            config: String::new(),
            plan: serde_json::json!({}),
            out: "/tmp/j".into(),
            state,
            error: String::new(),
            created: 0.0,
            finished,
        };
        let day = 86_400.0;
        let old =
            journal.insert_job(&job(JobState::Done, 1.0 * day)).unwrap_or_else(|e| panic!("{e}"));
        let recent =
            journal.insert_job(&job(JobState::Done, 9.5 * day)).unwrap_or_else(|e| panic!("{e}"));
        let running =
            journal.insert_job(&job(JobState::Running, 0.0)).unwrap_or_else(|e| panic!("{e}"));
        let progress =
            |n: u32| serde_json::json!({ "progress": { "done": n, "total": 9, "message": "" } });
        for id in [old, recent, running] {
            for task in ["a", "b"] {
                journal
                    .insert_event(id, task, &serde_json::json!({ "state": 3 }), 0.0)
                    .unwrap_or_else(|e| panic!("{e}"));
                for n in 0..5 {
                    journal
                        .insert_event(id, task, &progress(n), 0.0)
                        .unwrap_or_else(|e| panic!("{e}"));
                }
                journal
                    .insert_event(id, task, &serde_json::json!({ "log": "x" }), 0.0)
                    .unwrap_or_else(|e| panic!("{e}"));
            }
        }
        // At day 10, a week's retention: only the first job is old enough.
        let removed =
            journal.compact_progress(7.0 * day, 10.0 * day).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(removed, 8, "4 of each task's 5 progress events");
        let reader = Journal::reader(&path).unwrap_or_else(|e| panic!("{e}"));
        let events = |id| reader.events(id, 0, usize::MAX).unwrap_or_else(|e| panic!("{e}"));
        let kept: Vec<(String, serde_json::Value)> =
            events(old).into_iter().map(|(_, _, task, body)| (task, body)).collect();
        for task in ["a", "b"] {
            let of_task: Vec<&serde_json::Value> =
                kept.iter().filter(|(t, _)| t == task).map(|(_, b)| b).collect();
            assert_eq!(
                of_task,
                [
                    &serde_json::json!({ "state": 3 }),
                    &progress(4),
                    &serde_json::json!({ "log": "x" })
                ]
            );
        }
        assert_eq!(events(recent).len(), 14);
        assert_eq!(events(running).len(), 14);
        // Paging: the backlog in pages of 5 is the whole of it, in order.
        let (mut after, mut paged) = (0, Vec::new());
        loop {
            let page = reader.events(recent, after, 5).unwrap_or_else(|e| panic!("{e}"));
            let Some(last) = page.last() else { break };
            after = last.0;
            paged.extend(page.into_iter().map(|e| e.0));
        }
        let all: Vec<u64> = events(recent).into_iter().map(|e| e.0).collect();
        assert_eq!(paged, all);
        // The reader reads only.
        assert!(reader.insert_event(recent, "a", &progress(0), 0.0).is_err());
    }
}
