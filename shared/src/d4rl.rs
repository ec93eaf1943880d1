//! Offline datasets in the D4RL HDF5 layout.
//!
//! The layout (D4RL `maze2d-*-v1` files, reference/maze2d.md §5.2): float32 `observations` (N, S),
//! `actions` (N, A), `rewards` (N,), bool `terminals` (N,) and `timeouts` (N,), and for Maze2D float32
//! `infos/goal` (N, 2), `infos/qpos` (N, nq), `infos/qvel` (N, nv). Everything gzip-compressed.
//!
//! [`D4rlDataset::read_hdf5`] loads any file in that layout (the user's own D4RL downloads too):
//! `observations`, `actions`, `rewards` and `terminals` are required; `timeouts` (absent from old v0
//! files) and the `infos/*` keys are optional but checked when present. Float keys may be stored as
//! float32 or float64 (converted to f32); flag keys as bool or integers. Any problem is an [`Error`]
//! that names the file and the key.
//!
//! D4RL's v2 locomotion files add `next_observations` (N, S), `infos/action_log_probs` (N,) and
//! `metadata/*`; hdmi writes its metadata as scalar UTF-8 strings.
//!
//! [`D4rlDataset::write_hdf5`] writes atomically (temporary file in the same folder, then rename), so
//! an interrupted write never leaves a half-written dataset under the final name.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::{TypeDescriptor, VarLenUnicode};

use crate::error::{Error, Result};

/// The keys every D4RL-layout file must have, as said in error messages.
const REQUIRED_KEYS: &str = "observations, actions, rewards, terminals";
/// The keys a locomotion file needs (D4RL's v2 layout; `infos/*` and `metadata/*` are optional).
const LOCOMOTION_KEYS: &str =
    "observations, actions, next_observations, rewards, terminals, timeouts";

/// The first bytes of every HDF5 file without a user block.
const HDF5_SIGNATURE: [u8; 8] = [0x89, b'H', b'D', b'F', b'\r', b'\n', 0x1a, b'\n'];

/// A row-major 2-D float array: `len()` rows of `width` values each.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rows {
    /// Row-major values, `len() * width` of them.
    pub data: Vec<f32>,
    /// Values per row.
    pub width: usize,
}

impl Rows {
    /// An empty array whose rows will have `width` values.
    pub fn new(width: usize) -> Self {
        Self { data: Vec::new(), width }
    }

    /// An empty array with room for `rows` rows.
    pub fn with_capacity(width: usize, rows: usize) -> Self {
        Self { data: Vec::with_capacity(width * rows), width }
    }

    /// Wraps row-major `data`; fails unless its length is a multiple of `width`.
    pub fn from_vec(data: Vec<f32>, width: usize) -> Result<Self> {
        if width == 0 || !data.len().is_multiple_of(width) {
            return Err(Error::Inconsistent(format!(
                "{} values cannot be split into rows of {width}",
                data.len()
            )));
        }
        Ok(Self { data, width })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.width).unwrap_or(0)
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.width..(i + 1) * self.width]
    }

    /// Appends one row; `row.len()` must equal `width`.
    pub fn push(&mut self, row: &[f32]) {
        debug_assert_eq!(row.len(), self.width);
        self.data.extend_from_slice(row);
    }
}

/// One D4RL-layout dataset held in memory: one row per transition.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct D4rlDataset {
    /// `observations` (N, S).
    pub observations: Rows,
    /// `actions` (N, A).
    pub actions: Rows,
    /// `rewards` (N,).
    pub rewards: Vec<f32>,
    /// `terminals` (N,): the MDP ended at this row.
    pub terminals: Vec<bool>,
    /// `timeouts` (N,): the episode was cut at this row (time limit or, in Maze2D, target reached).
    /// `None` when the file has no such key (old D4RL v0 files).
    pub timeouts: Option<Vec<bool>>,
    /// `infos/goal` (N, G): the goal the data-collecting controller was steering to at this row.
    pub goals: Option<Rows>,
    /// `infos/qpos` (N, nq): the simulator's generalized positions at this row.
    pub qpos: Option<Rows>,
    /// `infos/qvel` (N, nv): the simulator's generalized velocities at this row.
    pub qvel: Option<Rows>,
    /// `next_observations` (N, S): the observation each row's action led to (D4RL's locomotion
    /// files; at an episode's last row, that episode's final observation).
    pub next_observations: Option<Rows>,
    /// `infos/action_log_probs` (N,): the log-density of each action under the policy that took it.
    pub action_log_probs: Option<Vec<f32>>,
    /// `metadata/*`: how the file was made (env, recipe, the policy's checkpoint hash, seeds), as
    /// scalar UTF-8 strings. On reading, members of another type (D4RL's policy weights, its
    /// byte strings) are left out.
    pub metadata: BTreeMap<String, String>,
}

/// How a dataset's stream of rows is cut into episodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Segmentation {
    /// An episode ends at every row whose `terminals` or `timeouts` flag is set (D4RL's
    /// `sequence_dataset`, and what the Maze2D generator's flags mean).
    Flags,
    /// Diffuser's `maze2d_set_terminals` (reference/maze2d.md §6.1): ignore the stored flags; an
    /// episode ends where the agent leaves the disc of radius `threshold` (strictly inside) around
    /// the fixed `goal`, and each episode drops its last row, as Diffuser's replay buffer does.
    Diffuser {
        /// The map's fixed goal (x, y).
        goal: [f32; 2],
        /// Disc radius; Diffuser uses 0.5.
        threshold: f32,
    },
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum EpisodeEnd {
    /// `terminals` was set on its last row.
    Terminal,
    /// `timeouts` was set on its last row (or Diffuser's rule cut it there).
    Timeout,
    /// The data ran out first: the last, unfinished episode of the stream.
    EndOfData,
}

/// How a file's episodes end: the counts of each [`EpisodeEnd`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeEnds {
    /// At a terminal state.
    pub terminal: usize,
    /// At a timeout.
    pub timeout: usize,
    /// Cut by the end of the data.
    pub end_of_data: usize,
}

impl EpisodeEnds {
    /// Counts the ends of `episodes`.
    pub fn count(episodes: &[Episode]) -> Self {
        let mut ends = Self::default();
        for e in episodes {
            *match e.ended_by {
                EpisodeEnd::Terminal => &mut ends.terminal,
                EpisodeEnd::Timeout => &mut ends.timeout,
                EpisodeEnd::EndOfData => &mut ends.end_of_data,
            } += 1;
        }
        ends
    }
}

/// A run of consecutive rows `start..end` forming one episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    /// First row.
    pub start: usize,
    /// One past the last row.
    pub end: usize,
    /// Why it ended.
    pub ended_by: EpisodeEnd,
}

impl Episode {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    /// True for an episode with no rows.
    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }
}

impl D4rlDataset {
    /// Number of rows (transitions).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True when the dataset has no rows.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Appends `other`'s rows (D4RL's medium-expert: medium's rows, then expert's). Both must
    /// have the same keys of the same widths; the metadata stays this one's.
    pub fn append(&mut self, other: &D4rlDataset) -> Result<()> {
        self.check_consistent()?;
        other.check_consistent()?;
        if self.keys() != other.keys() {
            let why = format!("keys {:?} against {:?}", self.keys(), other.keys());
            return Err(Error::Inconsistent(format!("cannot append a dataset of other {why}")));
        }
        fn rows(to: &mut Rows, from: &Rows) -> Result<()> {
            if to.width != from.width && !to.is_empty() {
                let why = format!("rows of {} values to rows of {}", from.width, to.width);
                return Err(Error::Inconsistent(format!("cannot append {why}")));
            }
            to.width = from.width;
            to.data.extend_from_slice(&from.data);
            Ok(())
        }
        fn optional<T: Clone>(to: &mut Option<Vec<T>>, from: &Option<Vec<T>>) {
            if let (Some(t), Some(f)) = (to.as_mut(), from.as_ref()) {
                t.extend_from_slice(f);
            }
        }
        rows(&mut self.observations, &other.observations)?;
        rows(&mut self.actions, &other.actions)?;
        for (to, from) in [
            (&mut self.next_observations, &other.next_observations),
            (&mut self.goals, &other.goals),
            (&mut self.qpos, &other.qpos),
            (&mut self.qvel, &other.qvel),
        ] {
            if let (Some(t), Some(f)) = (to.as_mut(), from.as_ref()) {
                rows(t, f)?;
            }
        }
        self.rewards.extend_from_slice(&other.rewards);
        self.terminals.extend_from_slice(&other.terminals);
        optional(&mut self.timeouts, &other.timeouts);
        optional(&mut self.action_log_probs, &other.action_log_probs);
        Ok(())
    }

    /// Keeps the first `n` rows.
    pub fn truncate(&mut self, n: usize) {
        if n >= self.len() {
            return;
        }
        for rows in [Some(&mut self.observations), Some(&mut self.actions)]
            .into_iter()
            .chain([
                self.next_observations.as_mut(),
                self.goals.as_mut(),
                self.qpos.as_mut(),
                self.qvel.as_mut(),
            ])
            .flatten()
        {
            rows.data.truncate(n * rows.width);
        }
        self.rewards.truncate(n);
        self.terminals.truncate(n);
        if let Some(t) = &mut self.timeouts {
            t.truncate(n);
        }
        if let Some(p) = &mut self.action_log_probs {
            p.truncate(n);
        }
    }

    /// Checks that every array has one row per transition.
    pub fn check_consistent(&self) -> Result<()> {
        let n = self.len();
        let mut lens = vec![
            ("observations", self.observations.len()),
            ("actions", self.actions.len()),
            ("terminals", self.terminals.len()),
        ];
        if let Some(t) = &self.timeouts {
            lens.push(("timeouts", t.len()));
        }
        if let Some(p) = &self.action_log_probs {
            lens.push(("infos/action_log_probs", p.len()));
        }
        for (key, rows) in self.optional_rows() {
            if let Some(r) = rows {
                lens.push((key, r.len()));
            }
        }
        for (key, len) in lens {
            if len != n {
                return Err(Error::Inconsistent(format!(
                    "`{key}` has {len} rows, `rewards` has {n}"
                )));
            }
        }
        Ok(())
    }

    /// The optional 2-D keys with their rows, in D4RL order.
    fn optional_rows(&self) -> [(&'static str, &Option<Rows>); 4] {
        [
            ("next_observations", &self.next_observations),
            ("infos/goal", &self.goals),
            ("infos/qpos", &self.qpos),
            ("infos/qvel", &self.qvel),
        ]
    }

    /// Checks the dataset against a locomotion body, as D4RL's v2 files of that body are laid
    /// out: `observations` and `next_observations` of the body's observation size, `actions` of
    /// its action size, `infos/qpos` and `infos/qvel` (where present) of its joints, and
    /// `timeouts` present and never set on a row whose `terminals` is set. `path` names the file
    /// in the errors.
    pub fn check_body(&self, body: crate::body::Body, path: &Path) -> Result<()> {
        let (nq, nv, _) = body.model_dims();
        let bad_shape = |key: &str, width: usize, rows: &Rows| Error::BadShape {
            path: path.to_owned(),
            key: key.to_owned(),
            expected: format!("({}, {width}) for {body}", rows.len()),
            found: vec![rows.len(), rows.width],
        };
        let missing = |key: &str| Error::MissingKey {
            path: path.to_owned(),
            key: key.to_owned(),
            required: LOCOMOTION_KEYS,
        };
        let next = self.next_observations.as_ref().ok_or_else(|| missing("next_observations"))?;
        for (key, rows, width) in [
            ("observations", &self.observations, body.obs_dim()),
            ("next_observations", next, body.obs_dim()),
            ("actions", &self.actions, body.act_dim()),
        ] {
            if rows.width != width {
                return Err(bad_shape(key, width, rows));
            }
        }
        for (key, rows, width) in [("infos/qpos", &self.qpos, nq), ("infos/qvel", &self.qvel, nv)] {
            if let Some(rows) = rows.as_ref().filter(|r| r.width != width) {
                return Err(bad_shape(key, width, rows));
            }
        }
        let timeouts = self.timeouts.as_ref().ok_or_else(|| missing("timeouts"))?;
        if let Some(row) = self.terminals.iter().zip(timeouts).position(|(t, o)| *t && *o) {
            return Err(Error::BadValue {
                path: path.to_owned(),
                key: "timeouts".into(),
                problem: format!(
                    "row {row} is set in both `terminals` and `timeouts` (a D4RL episode ends \
                     one way: a terminal state or the time limit)"
                ),
            });
        }
        Ok(())
    }

    /// The episode-end flag of row `t`: `terminals[t] || timeouts[t]`.
    pub fn episode_ends_at(&self, t: usize) -> bool {
        self.terminals[t] || self.timeouts.as_ref().is_some_and(|to| to[t])
    }

    /// Cuts the rows into episodes. Episodes are in order, disjoint, and (for [`Segmentation::Flags`])
    /// cover every row; a trailing run without an end flag is returned as [`EpisodeEnd::EndOfData`].
    pub fn episodes(&self, segmentation: Segmentation) -> Vec<Episode> {
        match segmentation {
            Segmentation::Flags => {
                let mut episodes = Vec::new();
                let mut start = 0;
                for t in 0..self.len() {
                    if self.episode_ends_at(t) {
                        let ended_by = if self.terminals[t] {
                            EpisodeEnd::Terminal
                        } else {
                            EpisodeEnd::Timeout
                        };
                        episodes.push(Episode { start, end: t + 1, ended_by });
                        start = t + 1;
                    }
                }
                if start < self.len() {
                    episodes.push(Episode {
                        start,
                        end: self.len(),
                        ended_by: EpisodeEnd::EndOfData,
                    });
                }
                episodes
            }
            Segmentation::Diffuser { goal, threshold } => {
                let at_goal = |t: usize| {
                    let o = self.observations.row(t);
                    ((o[0] - goal[0]).powi(2) + (o[1] - goal[1]).powi(2)).sqrt() < threshold
                };
                let mut episodes = Vec::new();
                let mut start = 0;
                let n = self.len();
                for t in 0..n {
                    // Diffuser: timeout[t] = at_goal[t] and not at_goal[t + 1]; terminals still count.
                    let leaves_goal = t + 1 < n && at_goal(t) && !at_goal(t + 1);
                    if leaves_goal || self.terminals[t] {
                        let ended_by = if self.terminals[t] {
                            EpisodeEnd::Terminal
                        } else {
                            EpisodeEnd::Timeout
                        };
                        // Diffuser's buffer drops each episode's last row.
                        if t > start {
                            episodes.push(Episode { start, end: t, ended_by });
                        }
                        start = t + 1;
                    }
                }
                if n > start + 1 {
                    episodes.push(Episode { start, end: n - 1, ended_by: EpisodeEnd::EndOfData });
                }
                episodes
            }
        }
    }

    /// Writes the dataset to `path` in the D4RL layout, gzip-compressed, atomically.
    pub fn write_hdf5(&self, path: &Path) -> Result<()> {
        self.check_consistent()?;
        let tmp = temporary_sibling(path);
        let result = self.write_hdf5_at(&tmp, path);
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
            return result;
        }
        crate::fs::rename_durably(&tmp, path)
            .map_err(|reason| Error::Io { path: path.to_owned(), reason })
    }

    fn write_hdf5_at(&self, tmp: &Path, path: &Path) -> Result<()> {
        let h5 = |key: Option<&str>| {
            let path = path.to_owned();
            let key = key.map(str::to_owned);
            move |e: hdf5::Error| Error::Hdf5 { path, key, message: e.to_string() }
        };
        let file = hdf5::File::create(tmp).map_err(h5(None))?;
        let infos = if self.goals.is_some()
            || self.qpos.is_some()
            || self.qvel.is_some()
            || self.action_log_probs.is_some()
        {
            Some(file.create_group("infos").map_err(h5(Some("infos")))?)
        } else {
            None
        };
        // A float array of `shape` under its key (`infos/...` in the infos group).
        let write = |key: &str, shape: Vec<usize>, values: &[f32]| -> Result<()> {
            let (group, name) = match key.strip_prefix("infos/") {
                Some(name) => {
                    (infos.as_ref().expect("infos group exists when an infos key is set"), name)
                }
                None => (&*file, key),
            };
            let ds = group
                .new_dataset::<f32>()
                .shape(shape)
                .deflate(4)
                .create(name)
                .map_err(h5(Some(key)))?;
            ds.write_raw(values).map_err(h5(Some(key)))
        };
        let write_rows =
            |key: &str, rows: &Rows| write(key, vec![rows.len(), rows.width], &rows.data);
        let write_vec = |key: &str, values: &[f32]| write(key, vec![values.len()], values);
        let write_flags = |key: &str, values: &[bool]| -> Result<()> {
            let ds = file
                .new_dataset::<bool>()
                .shape([values.len()])
                .deflate(4)
                .create(key)
                .map_err(h5(Some(key)))?;
            ds.write_raw(values).map_err(h5(Some(key)))
        };
        write_rows("observations", &self.observations)?;
        write_rows("actions", &self.actions)?;
        write_vec("rewards", &self.rewards)?;
        write_flags("terminals", &self.terminals)?;
        if let Some(t) = &self.timeouts {
            write_flags("timeouts", t)?;
        }
        if let Some(p) = &self.action_log_probs {
            write_vec("infos/action_log_probs", p)?;
        }
        for (key, rows) in self.optional_rows() {
            if let Some(r) = rows {
                write_rows(key, r)?;
            }
        }
        if !self.metadata.is_empty() {
            let group = file.create_group("metadata").map_err(h5(Some("metadata")))?;
            for (name, value) in &self.metadata {
                let key = format!("metadata/{name}");
                let text = VarLenUnicode::from_str(value).map_err(|e| Error::BadValue {
                    path: path.to_owned(),
                    key: key.clone(),
                    problem: e.to_string(),
                })?;
                let ds = group
                    .new_dataset::<VarLenUnicode>()
                    .shape(())
                    .create(name.as_str())
                    .map_err(h5(Some(&key)))?;
                ds.write_scalar(&text).map_err(h5(Some(&key)))?;
            }
        }
        file.close().map_err(h5(None))
    }

    /// Reads a D4RL-layout file, checking every key's presence, shape and dtype.
    pub fn read_hdf5(path: &Path) -> Result<Self> {
        check_signature(path)?;
        let file = hdf5::File::open(path).map_err(|e| Error::Hdf5 {
            path: path.to_owned(),
            key: None,
            message: e.to_string(),
        })?;
        let reader = Reader { file: &file, path };

        let observations = reader.rows("observations", None)?;
        let n = observations.len();
        if n == 0 {
            return Err(reader.bad_value("observations", "the dataset has no rows"));
        }
        let actions = reader.rows("actions", Some(n))?;
        let rewards = reader.column("rewards", n)?;
        let terminals = reader.flags("terminals", n)?;
        let timeouts = reader.optional("timeouts", |key| reader.flags(key, n))?;
        let goals = reader.optional("infos/goal", |key| reader.rows(key, Some(n)))?;
        let qpos = reader.optional("infos/qpos", |key| reader.rows(key, Some(n)))?;
        let qvel = reader.optional("infos/qvel", |key| reader.rows(key, Some(n)))?;
        let next_observations =
            reader.optional("next_observations", |key| reader.rows(key, Some(n)))?;
        let action_log_probs =
            reader.optional("infos/action_log_probs", |key| reader.column(key, n))?;
        let metadata = reader.metadata();

        for (key, rows) in [("observations", &observations), ("actions", &actions)] {
            if let Some(i) = rows.data.iter().position(|v| !v.is_finite()) {
                let row = i / rows.width;
                return Err(reader.bad_value(key, &format!("non-finite value at row {row}")));
            }
        }
        let dataset = Self {
            observations,
            actions,
            rewards,
            terminals,
            timeouts,
            goals,
            qpos,
            qvel,
            next_observations,
            action_log_probs,
            metadata,
        };
        dataset.check_consistent()?;
        Ok(dataset)
    }

    /// The HDF5 keys this dataset has, in D4RL order.
    pub fn keys(&self) -> Vec<&'static str> {
        let mut keys = vec!["observations", "actions", "rewards", "terminals"];
        if self.timeouts.is_some() {
            keys.push("timeouts");
        }
        if self.action_log_probs.is_some() {
            keys.push("infos/action_log_probs");
        }
        keys.extend(self.optional_rows().into_iter().filter(|(_, r)| r.is_some()).map(|(k, _)| k));
        keys
    }
}

/// The spread of a dataset's episode returns, raw and on D4RL's normalized scale.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReturnSpread {
    /// Episodes that ended (a terminal state or a timeout); the unfinished tail is left out.
    pub episodes: usize,
    /// Mean, standard deviation, minimum, quartiles and maximum of the raw returns.
    pub raw: Quantiles,
    /// The same on the normalized scale.
    pub normalized: Quantiles,
}

/// Mean, standard deviation and order statistics of some values.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Quantiles {
    /// Mean.
    pub mean: f64,
    /// Standard deviation (n − 1).
    pub std: f64,
    /// Smallest.
    pub min: f64,
    /// 25th percentile.
    pub p25: f64,
    /// Median.
    pub median: f64,
    /// 75th percentile.
    pub p75: f64,
    /// Largest.
    pub max: f64,
}

impl Quantiles {
    /// Of `values` (not empty); percentiles by linear interpolation, as numpy's default.
    pub fn of(values: &[f64]) -> Self {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        let at = |q: f64| {
            let pos = q * (n - 1.0);
            let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
            v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
        };
        Self {
            mean,
            std: var.sqrt(),
            min: v[0],
            p25: at(0.25),
            median: at(0.5),
            p75: at(0.75),
            max: v[v.len() - 1],
        }
    }

    fn map(self, f: impl Fn(f64) -> f64) -> Self {
        Self {
            mean: f(self.mean),
            std: self.std,
            min: f(self.min),
            p25: f(self.p25),
            median: f(self.median),
            p75: f(self.p75),
            max: f(self.max),
        }
    }
}

impl D4rlDataset {
    /// The undiscounted return of every episode that ended (by the stored flags), normalized
    /// with `scores`; `None` when no episode ended.
    pub fn episode_returns(&self, scores: crate::score::RefScores) -> Option<ReturnSpread> {
        let returns: Vec<f64> = self
            .episodes(Segmentation::Flags)
            .iter()
            .filter(|e| e.ended_by != EpisodeEnd::EndOfData)
            .map(|e| self.rewards[e.start..e.end].iter().map(|&r| f64::from(r)).sum())
            .collect();
        if returns.is_empty() {
            return None;
        }
        let raw = Quantiles::of(&returns);
        let normalized = raw.map(|r| scores.normalize(r));
        let normalized = Quantiles { std: scores.normalize_spread(raw.std), ..normalized };
        Some(ReturnSpread { episodes: returns.len(), raw, normalized })
    }
}

/// What `hdmi dataset info` reports about a dataset.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Rows (transitions).
    pub rows: usize,
    /// Each key with its shape.
    pub keys: Vec<(String, Vec<usize>)>,
    /// Episodes under the chosen segmentation.
    pub episodes: usize,
    /// Mean, shortest and longest episode length.
    pub mean_episode_len: f64,
    /// Shortest episode.
    pub min_episode_len: usize,
    /// Longest episode.
    pub max_episode_len: usize,
    /// Episodes ended by a terminal state (a fall, for Hopper and Walker2d), by a timeout, and
    /// cut by the end of the data.
    pub ends: EpisodeEnds,
    /// Fraction of flag-ended episodes whose last row is within `reach_radius` of its `infos/goal`
    /// (`None` without `infos/goal`).
    pub goal_reach_rate: Option<f64>,
    /// The radius used for `goal_reach_rate`.
    pub reach_radius: f32,
    /// Sum and mean of `rewards`.
    pub reward_sum: f64,
}

impl D4rlDataset {
    /// Summarizes the dataset under `segmentation`; an episode "reaches its goal" when its last row
    /// lies within `reach_radius` of that row's `infos/goal` (Maze2D: 0.5, the sparse-reward radius).
    pub fn summary(&self, segmentation: Segmentation, reach_radius: f32) -> Summary {
        let episodes = self.episodes(segmentation);
        let lens: Vec<usize> = episodes.iter().map(Episode::len).collect();
        let mut keys = vec![
            ("observations".to_owned(), vec![self.len(), self.observations.width]),
            ("actions".to_owned(), vec![self.len(), self.actions.width]),
            ("rewards".to_owned(), vec![self.len()]),
            ("terminals".to_owned(), vec![self.len()]),
        ];
        if self.timeouts.is_some() {
            keys.push(("timeouts".to_owned(), vec![self.len()]));
        }
        if self.action_log_probs.is_some() {
            keys.push(("infos/action_log_probs".to_owned(), vec![self.len()]));
        }
        for (key, rows) in self.optional_rows() {
            if let Some(r) = rows {
                keys.push((key.to_owned(), vec![r.len(), r.width]));
            }
        }
        let goal_reach_rate = self.goals.as_ref().map(|goals| {
            let ended: Vec<_> =
                episodes.iter().filter(|e| e.ended_by != EpisodeEnd::EndOfData).collect();
            let reached = ended
                .iter()
                .filter(|e| {
                    let (o, g) = (self.observations.row(e.end - 1), goals.row(e.end - 1));
                    let d2: f32 = o.iter().zip(g).map(|(a, b)| (a - b).powi(2)).sum();
                    d2.sqrt() <= reach_radius
                })
                .count();
            reached as f64 / ended.len().max(1) as f64
        });
        Summary {
            rows: self.len(),
            keys,
            episodes: episodes.len(),
            mean_episode_len: lens.iter().sum::<usize>() as f64 / lens.len().max(1) as f64,
            min_episode_len: lens.iter().copied().min().unwrap_or(0),
            max_episode_len: lens.iter().copied().max().unwrap_or(0),
            ends: EpisodeEnds::count(&episodes),
            goal_reach_rate,
            reach_radius,
            reward_sum: self.rewards.iter().map(|&r| f64::from(r)).sum(),
        }
    }
}

/// `dir/.name.tmp-PID`: a temporary file beside `path`, so the final rename stays on one filesystem.
fn temporary_sibling(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Fails with [`Error::NotHdf5`] unless the file starts with the HDF5 signature, so a wrong file gets
/// a plain answer instead of the HDF5 library's error stack.
fn check_signature(path: &Path) -> Result<()> {
    let io = |reason| Error::Io { path: path.to_owned(), reason };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut head = [0u8; 8];
    let mut read = 0;
    while read < head.len() {
        match file.read(&mut head[read..]).map_err(io)? {
            0 => break,
            k => read += k,
        }
    }
    if read < head.len() || head != HDF5_SIGNATURE {
        return Err(Error::NotHdf5 { path: path.to_owned() });
    }
    Ok(())
}

/// Reads and checks keys of one open file.
struct Reader<'a> {
    file: &'a hdf5::File,
    path: &'a Path,
}

impl Reader<'_> {
    fn h5(&self, key: &str) -> impl Fn(hdf5::Error) -> Error + '_ {
        let key = key.to_owned();
        move |e| Error::Hdf5 {
            path: self.path.to_owned(),
            key: Some(key.clone()),
            message: e.to_string(),
        }
    }

    fn bad_value(&self, key: &str, problem: &str) -> Error {
        Error::BadValue {
            path: self.path.to_owned(),
            key: key.to_owned(),
            problem: problem.to_owned(),
        }
    }

    fn exists(&self, key: &str) -> bool {
        // `link_exists` on "infos/goal" is false, not an error, when "infos" itself is missing.
        match key.split_once('/') {
            Some((group, _)) => self.file.link_exists(group) && self.file.link_exists(key),
            None => self.file.link_exists(key),
        }
    }

    fn dataset(&self, key: &str) -> Result<hdf5::Dataset> {
        if !self.exists(key) {
            return Err(Error::MissingKey {
                path: self.path.to_owned(),
                key: key.to_owned(),
                required: REQUIRED_KEYS,
            });
        }
        self.file.dataset(key).map_err(self.h5(key))
    }

    /// The scalar string members of `metadata/` (none when the group is missing).
    fn metadata(&self) -> BTreeMap<String, String> {
        let Ok(group) = self.file.group("metadata") else { return BTreeMap::new() };
        let names = group.member_names().unwrap_or_default();
        names
            .into_iter()
            .filter_map(|name| {
                let ds = group.dataset(&name).ok()?;
                let value: VarLenUnicode = ds.read_scalar().ok()?;
                Some((name, value.as_str().to_owned()))
            })
            .collect()
    }

    fn optional<T>(&self, key: &str, read: impl FnOnce(&str) -> Result<T>) -> Result<Option<T>> {
        if self.exists(key) { read(key).map(Some) } else { Ok(None) }
    }

    fn descriptor(&self, key: &str, ds: &hdf5::Dataset) -> Result<TypeDescriptor> {
        ds.dtype().and_then(|t| t.to_descriptor()).map_err(self.h5(key))
    }

    fn bad_shape(&self, key: &str, expected: String, found: Vec<usize>) -> Error {
        Error::BadShape { path: self.path.to_owned(), key: key.to_owned(), expected, found }
    }

    fn read_floats(&self, key: &str, ds: &hdf5::Dataset) -> Result<Vec<f32>> {
        match self.descriptor(key, ds)? {
            TypeDescriptor::Float(_) => ds.read_raw::<f32>().map_err(self.h5(key)),
            other => Err(Error::BadDtype {
                path: self.path.to_owned(),
                key: key.to_owned(),
                expected: "float32 (or float64)",
                found: other.to_string(),
            }),
        }
    }

    /// A 2-D float key (N, D); `rows` is the required N, `None` to take it from the file.
    fn rows(&self, key: &str, rows: Option<usize>) -> Result<Rows> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        let expected = || match rows {
            Some(n) => format!("({n}, D)"),
            None => "(N, D)".to_owned(),
        };
        let [n, width] = shape[..] else { return Err(self.bad_shape(key, expected(), shape)) };
        if rows.is_some_and(|r| r != n) || width == 0 {
            return Err(self.bad_shape(key, expected(), shape));
        }
        Ok(Rows { data: self.read_floats(key, &ds)?, width })
    }

    /// A 1-D float key of `n` values; (n, 1) is accepted too, as some D4RL writers store it.
    fn column(&self, key: &str, n: usize) -> Result<Vec<f32>> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        if shape != [n] && shape != [n, 1] {
            return Err(self.bad_shape(key, format!("({n},)"), shape));
        }
        self.read_floats(key, &ds)
    }

    /// A 1-D flag key of `n` values, stored as bool or as integers (non-zero = set).
    fn flags(&self, key: &str, n: usize) -> Result<Vec<bool>> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        if shape != [n] && shape != [n, 1] {
            return Err(self.bad_shape(key, format!("({n},)"), shape));
        }
        match self.descriptor(key, &ds)? {
            TypeDescriptor::Boolean => ds.read_raw::<bool>().map_err(self.h5(key)),
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
                let raw = ds.read_raw::<i64>().map_err(self.h5(key))?;
                Ok(raw.into_iter().map(|v| v != 0).collect())
            }
            other => Err(Error::BadDtype {
                path: self.path.to_owned(),
                key: key.to_owned(),
                expected: "bool",
                found: other.to_string(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(n: usize) -> D4rlDataset {
        let mut d = D4rlDataset {
            observations: Rows::new(4),
            actions: Rows::new(2),
            goals: Some(Rows::new(2)),
            qpos: Some(Rows::new(2)),
            qvel: Some(Rows::new(2)),
            timeouts: Some(Vec::new()),
            ..Default::default()
        };
        for t in 0..n {
            let x = t as f32;
            d.observations.push(&[x, -x, 0.5 * x, 1.0]);
            d.actions.push(&[0.1 * x, -0.1]);
            d.rewards.push(if t % 3 == 0 { 1.0 } else { 0.0 });
            d.terminals.push(false);
            d.timeouts.as_mut().unwrap().push(t % 4 == 3);
            d.goals.as_mut().unwrap().push(&[1.0, 2.0]);
            d.qpos.as_mut().unwrap().push(&[x, -x]);
            d.qvel.as_mut().unwrap().push(&[0.5 * x, 1.0]);
        }
        d
    }

    #[test]
    fn round_trip_preserves_every_array() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.hdf5");
        let d = tiny(10);
        d.write_hdf5(&path).unwrap();
        let back = D4rlDataset::read_hdf5(&path).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.keys().len(), 8);
        // No temporary file is left beside the result.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn flags_segmentation_covers_all_rows() {
        let d = tiny(10);
        let eps = d.episodes(Segmentation::Flags);
        let lens: Vec<_> = eps.iter().map(Episode::len).collect();
        assert_eq!(lens, [4, 4, 2]);
        assert_eq!(eps[2].ended_by, EpisodeEnd::EndOfData);
        assert_eq!(eps.iter().map(Episode::len).sum::<usize>(), 10);
    }

    #[test]
    fn diffuser_segmentation_cuts_where_the_agent_leaves_the_goal() {
        // x walks 0..10 along the first axis; the goal disc (radius 0.5) holds only x = 3.
        let mut d = tiny(10);
        for t in 0..10 {
            d.observations.data[t * 4 + 1] = 0.0;
        }
        let eps = d.episodes(Segmentation::Diffuser { goal: [3.0, 0.0], threshold: 0.5 });
        // Leaves the goal after row 3: first episode rows 0..=3 minus its last row; then 4..=9 minus last.
        assert_eq!(eps[0], Episode { start: 0, end: 3, ended_by: EpisodeEnd::Timeout });
        assert_eq!(eps[1], Episode { start: 4, end: 9, ended_by: EpisodeEnd::EndOfData });
        assert_eq!(eps.len(), 2);
    }

    /// A Hopper-shaped dataset of `n` rows in D4RL's v2 layout, episodes of 4 rows ending by
    /// turns in a terminal state and at the time limit.
    fn hopper(n: usize) -> D4rlDataset {
        let mut d = D4rlDataset {
            observations: Rows::new(11),
            actions: Rows::new(3),
            next_observations: Some(Rows::new(11)),
            qpos: Some(Rows::new(6)),
            qvel: Some(Rows::new(6)),
            timeouts: Some(Vec::new()),
            action_log_probs: Some(Vec::new()),
            ..Default::default()
        };
        for t in 0..n {
            let x = t as f32 * 0.1;
            d.observations.push(&[x; 11]);
            d.next_observations.as_mut().unwrap().push(&[x + 0.1; 11]);
            d.actions.push(&[x, -x, 0.5]);
            d.rewards.push(1.0 + x);
            d.terminals.push(t % 8 == 3);
            d.timeouts.as_mut().unwrap().push(t % 8 == 7);
            d.action_log_probs.as_mut().unwrap().push(-x);
            d.qpos.as_mut().unwrap().push(&[x; 6]);
            d.qvel.as_mut().unwrap().push(&[-x; 6]);
        }
        d.metadata.insert("env".into(), "hopper-medium-v2".into());
        d.metadata.insert("policy_sha256".into(), "ab".repeat(32));
        d
    }

    #[test]
    fn locomotion_keys_round_trip_and_are_checked_against_the_body() {
        use crate::body::Body;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hopper.hdf5");
        let d = hopper(16);
        d.write_hdf5(&path).unwrap();
        let back = D4rlDataset::read_hdf5(&path).unwrap();
        assert_eq!(back, d);
        assert!(back.keys().contains(&"next_observations"));
        assert!(back.keys().contains(&"infos/action_log_probs"));
        back.check_body(Body::Hopper, &path).unwrap();
        let e = back.check_body(Body::Walker2d, &path).unwrap_err().to_string();
        assert!(e.contains("`observations`") && e.contains("(16, 17) for walker2d"), "{e}");
        let mut both = d.clone();
        both.terminals[7] = true;
        let e = both.check_body(Body::Hopper, &path).unwrap_err().to_string();
        assert!(e.contains("row 7 is set in both"), "{e}");
        let no_next = D4rlDataset { next_observations: None, ..d.clone() };
        let e = no_next.check_body(Body::Hopper, &path).unwrap_err().to_string();
        assert!(e.contains("missing key `next_observations`"), "{e}");
        let mut short_qpos = d;
        short_qpos.qpos = Some(Rows::from_vec(vec![0.0; 16 * 5], 5).unwrap());
        let e = short_qpos.check_body(Body::Hopper, &path).unwrap_err().to_string();
        assert!(e.contains("`infos/qpos`") && e.contains("(16, 6)"), "{e}");
    }

    #[test]
    fn append_concatenates_and_truncate_cuts_every_key() {
        let (a, b) = (hopper(8), hopper(12));
        let mut both = a.clone();
        both.append(&b).unwrap();
        assert_eq!(both.len(), 20);
        both.check_consistent().unwrap();
        assert_eq!(both.observations.row(8), b.observations.row(0));
        assert_eq!(both.qvel.as_ref().unwrap().row(19), b.qvel.as_ref().unwrap().row(11));
        assert_eq!(&both.action_log_probs.as_ref().unwrap()[8..], &b.action_log_probs.unwrap()[..]);
        both.truncate(8);
        assert_eq!(both, a);
        let e = both.append(&tiny(3)).unwrap_err().to_string();
        assert!(e.contains("cannot append a dataset of other keys"), "{e}");
    }

    #[test]
    fn episode_returns_count_finished_episodes_and_normalize() {
        // 18 rows: episodes of 4 rows ending at rows 3, 7, 11, 15, and an unfinished tail.
        let d = hopper(18);
        let scores = crate::score::RefScores { min: 0.0, max: 10.0 };
        let r = d.episode_returns(scores).unwrap();
        assert_eq!(r.episodes, 4);
        // Episode k's rows t = 4k..4k+3 earn 1 + 0.1·t: 4 + 0.1·(16k + 6).
        let returns = [4.6, 6.2, 7.8, 9.4];
        assert!((r.raw.mean - 7.0).abs() < 1e-5 && (r.raw.min - returns[0]).abs() < 1e-5);
        assert!((r.raw.median - 7.0).abs() < 1e-5 && (r.raw.p25 - 5.8).abs() < 1e-5);
        assert!((r.normalized.max - 94.0).abs() < 1e-4);
        // numpy: np.std([4.6, 6.2, 7.8, 9.4], ddof=1) = 2.0655911179772892.
        assert!((r.raw.std - 2.065_591_117_977_289).abs() < 1e-5);
        assert!((r.normalized.std - 20.655_911).abs() < 1e-4);
    }

    #[test]
    fn inconsistent_lengths_are_refused_before_writing() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = tiny(5);
        d.actions.data.truncate(4);
        let err = d.write_hdf5(&dir.path().join("x.hdf5")).unwrap_err();
        assert!(err.to_string().contains("`actions` has 2 rows"), "{err}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
