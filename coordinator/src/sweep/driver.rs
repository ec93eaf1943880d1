//! Running sweeps on the scheduler: trials are ordinary jobs (one per seed), proposed by the
//! searcher as slots free up, stopped early by the trial scheduler from the objective's
//! intermediate values, and settled when their jobs end.
//!
//! The journal holds the whole state: the sweep file, and one row per trial (its point, its jobs,
//! its state and objective). The searcher and the trial scheduler are pure functions of that
//! history (see [`super`]), so [`SweepDriver::open`] only reloads the rows and the next
//! [`SweepDriver::advance_sweeps`] carries on: finished trials are never rerun, and a trial whose
//! jobs were still running keeps them (the jobs themselves resume like any other).
//!
//! A trial row is written (with no jobs) before its jobs are submitted and updated after, so a
//! crash in between leaves a trial with fewer jobs than seeds, which the next pass completes.
//!
//! Trials share upstream work through the content-addressed cache: trials that differ only in
//! diffuser settings have identical dataset and extraction tasks, which run once.
//!
//! Under PBT a trial that exploits gets a new job: its point is the explored one, and its
//! objective task (a trainer) carries a `warm_start` naming the source trial's task and its
//! latest checkpoint at that moment (step and sha256), which it starts from. The old job is cancelled and stays in the trial's job list (the
//! current job is the last); each exploit step is journaled (`exploits`).

use std::collections::BTreeMap;

use hdmi_shared::api::{JobState, SweepState, TrialState};
use hdmi_shared::task::WarmStart;

use super::stopping::{Decision, Report, SchedulerConfig};
use super::{Point, Sweep, search, set_path};
use crate::dag::{ConfigError, Planner};
use crate::error::Result;
use crate::journal::now;
use crate::journal::{ExploitRecord, Journal, SweepRecord, TrialRecord};
use crate::scheduler::{Scheduler, SubmitError};

/// A sweep in memory.
#[derive(Clone, Debug)]
pub struct SweepRun {
    /// As journaled.
    pub record: SweepRecord,
    /// The parsed sweep.
    pub sweep: Sweep,
    /// Its trials, by index.
    pub trials: Vec<TrialRecord>,
    /// The objective's intermediate values read so far, in journal order, and the task each
    /// came from. Each pass reads only the journal rows after `last_row`.
    reports: Vec<Report>,
    report_tasks: Vec<u64>,
    last_row: i64,
    /// How many of them were put to the trial scheduler.
    decided: usize,
    /// The searcher ran out (a grid is exhausted).
    exhausted: bool,
}

impl SweepRun {
    fn new(record: SweepRecord, sweep: Sweep, trials: Vec<TrialRecord>) -> Self {
        Self {
            record,
            sweep,
            trials,
            reports: Vec::new(),
            report_tasks: Vec::new(),
            last_row: 0,
            decided: 0,
            exhausted: false,
        }
    }

    /// Trials whose jobs are still running.
    pub fn running(&self) -> usize {
        self.trials.iter().filter(|t| t.state == TrialState::Running).count()
    }

    /// The best finished trial (done or stopped early with a value).
    pub fn best(&self) -> Option<&TrialRecord> {
        let mode = self.sweep.settings.objective.mode;
        self.trials.iter().filter(|t| t.value.is_some_and(f64::is_finite)).min_by(|a, b| {
            mode.loss(a.value.unwrap_or(f64::NAN))
                .total_cmp(&mode.loss(b.value.unwrap_or(f64::NAN)))
        })
    }
}

/// The sweeps of a journal, for [`Scheduler::open`].
pub fn load(journal: &Journal) -> Result<BTreeMap<u64, SweepRun>> {
    let mut trials: BTreeMap<u64, Vec<TrialRecord>> = BTreeMap::new();
    for t in journal.trials()? {
        trials.entry(t.sweep_id).or_default().push(t);
    }
    let mut out = BTreeMap::new();
    for record in journal.sweeps()? {
        // It was validated when submitted; a file that no longer parses fails its sweep.
        let sweep = match Sweep::from_text(&record.sweep, "the journaled sweep") {
            Ok(s) => s,
            Err(e) => {
                tracing::error!("sweep {}: {e}", record.id);
                continue;
            }
        };
        let trials = trials.remove(&record.id).unwrap_or_default();
        out.insert(record.id, SweepRun::new(record, sweep, trials));
    }
    Ok(out)
}

/// The trial's current jobs: one per seed (under PBT, the last of its lineage).
fn current_jobs(t: &TrialRecord, seeds: usize) -> &[u64] {
    &t.jobs[t.jobs.len().saturating_sub(seeds)..]
}

fn point_of(t: &TrialRecord) -> Point {
    serde_json::from_value::<BTreeMap<String, toml::Value>>(t.point.clone()).unwrap_or_default()
}

/// A job name from a sweep name: letters, digits, `-` and `_` only.
fn job_name(sweep: &str, index: u64, seed: Option<i64>) -> String {
    let base: String = sweep
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' })
        .collect();
    match seed {
        Some(s) => format!("{base}-t{index:03}-s{s}"),
        None => format!("{base}-t{index:03}"),
    }
}

/// The sweeps of a coordinator, run on top of its scheduler, which the driver owns: trials are
/// the scheduler's jobs, and the driver tells it which jobs share a sweep (fair share, see
/// [`Scheduler::share_group`]).
pub struct SweepDriver {
    /// The scheduler the trials' jobs run on.
    pub scheduler: Scheduler,
    /// The sweeps, by id.
    pub sweeps: BTreeMap<u64, SweepRun>,
}

impl SweepDriver {
    /// The sweeps journaled in `scheduler`'s journal, resumed on it.
    pub fn open(scheduler: Scheduler) -> Result<Self> {
        let sweeps = load(scheduler.journal())?;
        let mut driver = Self { scheduler, sweeps };
        driver.share_groups();
        Ok(driver)
    }

    /// Tells the scheduler which jobs belong to which sweep.
    fn share_groups(&mut self) {
        for (&id, run) in &self.sweeps {
            for &job in run.trials.iter().flat_map(|t| &t.jobs) {
                self.scheduler.share_group(job, id);
            }
        }
    }

    /// Validates and journals a sweep (its base inline), then starts its first trials.
    pub fn submit_sweep(
        &mut self,
        text: &str,
        origin: &str,
        planner: &dyn Planner,
    ) -> std::result::Result<u64, SubmitError> {
        let sweep = Sweep::from_text(text, origin).map_err(SubmitError::Config)?;
        sweep.check(planner, origin).map_err(SubmitError::Config)?;
        let mut record = SweepRecord {
            id: 0,
            name: sweep.settings.name.clone(),
            sweep: text.to_owned(),
            state: SweepState::Running,
            error: String::new(),
            created: now(),
            finished: 0.0,
        };
        record.id =
            self.scheduler.journal().insert_sweep(&record).map_err(SubmitError::Internal)?;
        let id = record.id;
        self.sweeps.insert(id, SweepRun::new(record, sweep, Vec::new()));
        self.advance_sweeps(planner).map_err(SubmitError::Internal)?;
        Ok(id)
    }

    /// Cancels a sweep: its running trials' jobs are cancelled, no new trial starts.
    pub fn cancel_sweep(&mut self, id: u64) -> Result<()> {
        let Some(mut run) = self.sweeps.remove(&id) else {
            return Err(crate::Error::UnknownSweep(id));
        };
        let result = (|| {
            for t in run.trials.iter_mut().filter(|t| t.state == TrialState::Running) {
                for &job in &t.jobs {
                    self.scheduler.cancel_if_running(job)?;
                }
                t.state = TrialState::Cancelled;
                self.scheduler.journal().upsert_trial(t)?;
            }
            if run.record.state == SweepState::Running {
                run.record.state = SweepState::Cancelled;
                run.record.error = "cancelled by the user".into();
                run.record.finished = now();
                self.scheduler.journal().update_sweep(&run.record)?;
            }
            Ok(())
        })();
        self.sweeps.insert(id, run);
        result
    }

    /// Settles ended trials, applies the trial scheduler to new intermediate results, starts
    /// trials into free slots, and ends finished sweeps. Cheap when nothing changed.
    pub fn advance_sweeps(&mut self, planner: &dyn Planner) -> Result<()> {
        let running: Vec<u64> = self
            .sweeps
            .iter()
            .filter(|(_, r)| r.record.state == SweepState::Running)
            .map(|(id, _)| *id)
            .collect();
        for id in running {
            let Some(mut run) = self.sweeps.remove(&id) else { continue };
            let result = self.advance_one(&mut run, planner);
            self.sweeps.insert(id, run);
            self.share_groups();
            result?;
        }
        Ok(())
    }

    fn advance_one(&mut self, run: &mut SweepRun, planner: &dyn Planner) -> Result<()> {
        self.settle_trials(run)?;
        self.stop_early(run, planner)?;
        self.start_trials(run, planner)?;
        if run.running() == 0 && (run.exhausted || run.trials.len() >= run.sweep.num_trials) {
            let any_value = run.trials.iter().any(|t| t.value.is_some());
            run.record.state = if any_value { SweepState::Done } else { SweepState::Failed };
            if !any_value {
                run.record.error = "no trial produced the objective".into();
            }
            run.record.finished = now();
            self.scheduler.journal().update_sweep(&run.record)?;
        }
        Ok(())
    }

    /// The objective of a finished job: the objective task's `metrics` summary entry, else the
    /// last value it reported under that name.
    fn objective_of(&self, job: u64, sweep: &Sweep) -> Result<Option<f64>> {
        let o = &sweep.settings.objective;
        let Some(task) = self.scheduler.task_by_name(job, &o.task) else { return Ok(None) };
        if let Some(v) = task
            .record
            .summary
            .get("metrics")
            .and_then(|m| m.get(&o.metric))
            .and_then(|v| v.as_f64())
        {
            return Ok(Some(v));
        }
        Ok(self
            .scheduler
            .journal()
            .metric_series(&[task.record.id], &o.metric)?
            .last()
            .map(|r| r.3))
    }

    fn settle_trials(&mut self, run: &mut SweepRun) -> Result<()> {
        let seeds = run.sweep.settings.seeds as usize;
        for i in 0..run.trials.len() {
            let t = &run.trials[i];
            if t.state != TrialState::Running || t.jobs.len() < seeds {
                continue;
            }
            let jobs = current_jobs(t, seeds).to_vec();
            let states: Vec<JobState> = jobs
                .iter()
                .map(|j| self.scheduler.jobs.get(j).map_or(JobState::Failed, |x| x.record.state))
                .collect();
            if states.contains(&JobState::Running) {
                continue;
            }
            let mut t = t.clone();
            if let Some(pos) = states.iter().position(|&s| s != JobState::Done) {
                let job = jobs[pos];
                let why = self
                    .scheduler
                    .jobs
                    .get(&job)
                    .map(|j| j.record.error.clone())
                    .unwrap_or_default();
                t.state = if states[pos] == JobState::Cancelled {
                    TrialState::Cancelled
                } else {
                    TrialState::Failed
                };
                t.error = format!("job {job}: {why}");
            } else {
                let mut values = Vec::new();
                for &job in &jobs {
                    match self.objective_of(job, &run.sweep)? {
                        Some(v) => values.push(v),
                        None => {
                            t.error = format!(
                                "job {job} has no `{}` from task `{}`",
                                run.sweep.settings.objective.metric,
                                run.sweep.settings.objective.task
                            );
                        }
                    }
                }
                if values.len() == jobs.len() {
                    t.value = Some(values.iter().sum::<f64>() / values.len() as f64);
                    t.state = TrialState::Done;
                } else {
                    t.state = TrialState::Failed;
                }
            }
            self.scheduler.journal().upsert_trial(&t)?;
            run.trials[i] = t;
        }
        Ok(())
    }

    /// Puts the objective's intermediate values to the trial scheduler, in journal order: the
    /// first seed's job of each trial, or under PBT every job of its lineage (decisions are taken
    /// only on its current job's values).
    fn stop_early(&mut self, run: &mut SweepRun, planner: &dyn Planner) -> Result<()> {
        if run.sweep.settings.scheduler == SchedulerConfig::None {
            return Ok(());
        }
        let o = run.sweep.settings.objective.clone();
        let lineage = run.sweep.settings.scheduler.is_pbt();
        let mut task_trial = BTreeMap::new();
        let mut current_task = BTreeMap::new();
        for t in &run.trials {
            let jobs = if lineage { &t.jobs[..] } else { &t.jobs[..t.jobs.len().min(1)] };
            for &j in jobs {
                if let Some(task) = self.scheduler.task_by_name(j, &o.task) {
                    task_trial.insert(task.record.id, t.index as usize);
                    current_task.insert(t.index as usize, task.record.id);
                }
            }
        }
        // A task is tracked from its job's submission, before it can report: rows after the
        // last one read are all that is new.
        let ids: Vec<u64> = task_trial.keys().copied().collect();
        for (row, task, step, value) in
            self.scheduler.journal().metric_series_after(&ids, &o.metric, run.last_row)?
        {
            run.reports.push(Report { trial: task_trial[&task], step, value });
            run.report_tasks.push(task);
            run.last_row = row;
        }
        if run.reports.len() <= run.decided {
            return Ok(());
        }
        let reports = &run.reports;
        let mut points: BTreeMap<usize, Point> =
            run.trials.iter().map(|t| (t.index as usize, point_of(t))).collect();
        for k in run.decided..reports.len() {
            let r = reports[k];
            let t = &run.trials[r.trial];
            if t.state != TrialState::Running
                || current_task.get(&r.trial) != Some(&run.report_tasks[k])
            {
                continue;
            }
            let d = run.sweep.settings.scheduler.decide(
                o.mode,
                &reports[..k],
                r,
                &points,
                &run.sweep.space,
            );
            if d == Decision::Stop {
                let mut t = t.clone();
                for &job in &t.jobs {
                    self.scheduler.cancel_if_running(job)?;
                }
                let best = reports[..=k]
                    .iter()
                    .filter(|x| x.trial == r.trial)
                    .map(|x| x.value)
                    .min_by(|a, b| o.mode.loss(*a).total_cmp(&o.mode.loss(*b)));
                t.state = TrialState::Stopped;
                t.value = best;
                t.error = format!("stopped early at step {} ({})", r.step, r.value);
                self.scheduler.journal().upsert_trial(&t)?;
                run.trials[r.trial] = t;
            } else if let Decision::Exploit { source, point } = d
                && let Some(job) = self.exploit(
                    &run.sweep,
                    run.record.id,
                    &mut run.trials,
                    r,
                    source,
                    &point,
                    planner,
                )?
            {
                points.insert(r.trial, point);
                // The trial's reports now come from its new job's task.
                if let Some(task) = self.scheduler.task_by_name(job, &o.task) {
                    task_trial.insert(task.record.id, r.trial);
                    current_task.insert(r.trial, task.record.id);
                }
            }
        }
        run.decided = reports.len();
        Ok(())
    }

    /// PBT's exploit step for the trial of report `r`: cancels its job and continues it as a new
    /// job with the explored `point`, its objective task warm-started from `source`'s latest
    /// checkpoint. Returns the new job, or `None` (the trial goes on as it is) when the source
    /// has no checkpoint yet or is no longer training: a finished trial's last checkpoint would
    /// only make a copy of it.
    #[allow(clippy::too_many_arguments)]
    fn exploit(
        &mut self,
        sweep: &Sweep,
        sweep_id: u64,
        trials: &mut [TrialRecord],
        r: Report,
        source: usize,
        point: &Point,
        planner: &dyn Planner,
    ) -> Result<Option<u64>> {
        let o = sweep.settings.objective.clone();
        let Some(src) =
            trials[source].jobs.last().and_then(|&j| self.scheduler.task_by_name(j, &o.task))
        else {
            return Ok(None);
        };
        if src.record.state != hdmi_shared::api::TaskState::Running {
            return Ok(None);
        }
        let (src_task, src_out) = (src.record.id, src.record.out.clone());
        let Some(ckpt) = self.scheduler.journal().latest_checkpoint(src_task)? else {
            return Ok(None);
        };
        let mut t = trials[r.trial].clone();
        if let Some(&old) = t.jobs.last() {
            self.scheduler.cancel_if_running(old)?;
        }
        let name = format!("{}-x{}", job_name(&sweep.settings.name, t.index, None), t.jobs.len());
        let warm = WarmStart {
            task: src_task,
            out: src_out,
            path: ckpt.path.clone().into(),
            step: ckpt.step,
            sha256: ckpt.sha256.clone(),
        };
        let submitted =
            plan_trial_job(sweep, point, 0, &name, planner).and_then(|(text, mut plan)| {
                if let Some(task) = plan.tasks.iter_mut().find(|x| x.name == o.task) {
                    let warm = serde_json::to_value(&warm).map_err(|e| ConfigError {
                        field: String::new(),
                        message: format!("the warm start of task `{}`: {e}", o.task),
                    })?;
                    task.spec[WarmStart::SPEC_FIELD] = warm;
                }
                self.scheduler.submit(&text, &plan).map_err(|e| match e {
                    SubmitError::Config(c) => c,
                    SubmitError::Internal(e) => {
                        ConfigError { field: String::new(), message: e.to_string() }
                    }
                })
            });
        let job = match submitted {
            Ok(job) => job,
            Err(e) => {
                t.state = TrialState::Failed;
                t.error = format!("exploit at step {}: {e}", r.step);
                self.scheduler.journal().upsert_trial(&t)?;
                trials[r.trial] = t;
                return Ok(None);
            }
        };
        t.point = serde_json::to_value(point).unwrap_or_default();
        t.jobs.push(job);
        self.scheduler.journal().upsert_trial(&t)?;
        self.scheduler.journal().insert_exploit(&ExploitRecord {
            sweep_id,
            trial: t.index,
            step: r.step,
            source: source as u64,
            source_task: src_task,
            source_step: ckpt.step,
            point: t.point.clone(),
            job,
        })?;
        tracing::info!(
            "sweep {} trial {} exploits trial {source} (checkpoint at step {}) as job {job}",
            sweep_id,
            t.index,
            ckpt.step
        );
        trials[r.trial] = t;
        Ok(Some(job))
    }

    fn start_trials(&mut self, run: &mut SweepRun, planner: &dyn Planner) -> Result<()> {
        let settings = run.sweep.settings.clone();
        // First complete any trial whose submission was interrupted.
        for i in 0..run.trials.len() {
            if run.trials[i].state == TrialState::Running
                && run.trials[i].jobs.len() < settings.seeds as usize
            {
                let mut t = run.trials[i].clone();
                self.submit_trial_jobs(&run.sweep, &mut t, planner)?;
                run.trials[i] = t;
            }
        }
        while !run.exhausted
            && run.running() < settings.max_concurrent as usize
            && run.trials.len() < run.sweep.num_trials
        {
            let index = run.trials.len();
            let finished: Vec<(Point, f64)> =
                run.trials.iter().filter_map(|t| t.value.map(|v| (point_of(t), v))).collect();
            let Some(point) = search::propose(
                &run.sweep.space,
                &settings.search,
                settings.objective.mode,
                index,
                &finished,
            ) else {
                run.exhausted = true;
                break;
            };
            let mut t = TrialRecord {
                sweep_id: run.record.id,
                index: index as u64,
                point: serde_json::to_value(&point).unwrap_or_default(),
                jobs: Vec::new(),
                state: TrialState::Running,
                value: None,
                error: String::new(),
            };
            self.scheduler.journal().upsert_trial(&t)?;
            self.submit_trial_jobs(&run.sweep, &mut t, planner)?;
            run.trials.push(t);
        }
        Ok(())
    }

    /// Submits the trial's missing jobs; a trial whose config is refused fails with the reason.
    fn submit_trial_jobs(
        &mut self,
        sweep: &Sweep,
        t: &mut TrialRecord,
        planner: &dyn Planner,
    ) -> Result<()> {
        let seeds = sweep.settings.seeds;
        let point = point_of(t);
        while (t.jobs.len() as i64) < seeds {
            let seed = t.jobs.len() as i64;
            let name = job_name(&sweep.settings.name, t.index, (seeds > 1).then_some(seed));
            let planned = plan_trial_job(sweep, &point, seed, &name, planner);
            let outcome = match planned {
                Ok((text, plan)) => self.scheduler.submit(&text, &plan).map_err(|e| match e {
                    SubmitError::Config(c) => c.to_string(),
                    SubmitError::Internal(e) => e.to_string(),
                }),
                Err(e) => Err(e.to_string()),
            };
            match outcome {
                Ok(job) => t.jobs.push(job),
                Err(e) => {
                    t.state = TrialState::Failed;
                    t.error = e;
                    break;
                }
            }
            self.scheduler.journal().upsert_trial(t)?;
        }
        self.scheduler.journal().upsert_trial(t)
    }

    /// The checkpoints behind a settled trial's value, one per current job: the objective task's
    /// checkpoint at or before its best-scoring report when it keeps checkpoints (a trainer),
    /// else the latest checkpoint of each of the job's tasks that keep them (the models an
    /// evaluation or report scored). Nothing is deleted: these stay in the artifact store.
    pub fn trial_checkpoints(&self, run: &SweepRun, t: &TrialRecord) -> Result<Vec<String>> {
        let o = &run.sweep.settings.objective;
        let mut out = Vec::new();
        if t.value.is_none() {
            return Ok(out);
        }
        for &job in current_jobs(t, run.sweep.settings.seeds as usize) {
            let Some(task) = self.scheduler.task_by_name(job, &o.task) else { continue };
            let series = self.scheduler.journal().metric_series(&[task.record.id], &o.metric)?;
            let best = series
                .iter()
                .min_by(|a, b| o.mode.loss(a.3).total_cmp(&o.mode.loss(b.3)))
                .map_or(u64::MAX, |r| r.2);
            if let Some(c) = self.scheduler.journal().checkpoint_for_step(task.record.id, best)? {
                out.push(task.record.out.join(c.path).display().to_string());
                continue;
            }
            let tasks = self.scheduler.jobs.get(&job).map(|j| j.tasks.clone()).unwrap_or_default();
            for id in tasks {
                if let (Some(c), Some(task)) =
                    (self.scheduler.journal().latest_checkpoint(id)?, self.scheduler.tasks.get(&id))
                {
                    out.push(task.record.out.join(c.path).display().to_string());
                }
            }
        }
        Ok(out)
    }

    /// Tasks of the sweep's jobs done from the cache and done by running: (cached, executed).
    pub fn sweep_task_counts(&self, id: u64) -> (usize, usize) {
        let Some(run) = self.sweeps.get(&id) else { return (0, 0) };
        let mut counts = (0, 0);
        for job in run.trials.iter().flat_map(|t| &t.jobs) {
            for task in self.scheduler.jobs.get(job).map(|j| j.tasks.as_slice()).unwrap_or_default()
            {
                let Some(task) = self.scheduler.tasks.get(task) else { continue };
                if task.record.state != hdmi_shared::api::TaskState::Done {
                    continue;
                }
                if task.record.cached {
                    counts.0 += 1;
                } else {
                    counts.1 += 1;
                }
            }
        }
        counts
    }
}

/// The job config (named `name`) and plan of a trial's job number `seed` at `point`.
fn plan_trial_job(
    sweep: &Sweep,
    point: &Point,
    seed: i64,
    name: &str,
    planner: &dyn Planner,
) -> std::result::Result<(String, crate::dag::JobPlan), ConfigError> {
    let text = sweep.trial_config(point, seed)?;
    let mut table: toml::Table = toml::from_str(&text)
        .map_err(|e| ConfigError { field: String::new(), message: e.to_string() })?;
    set_path(&mut table, "name", toml::Value::String(name.to_owned()))
        .map_err(|m| ConfigError { field: "name".into(), message: m })?;
    let text = toml::to_string(&table)
        .map_err(|e| ConfigError { field: String::new(), message: e.to_string() })?;
    let plan = planner.plan(&text, name)?;
    Ok((text, plan))
}
