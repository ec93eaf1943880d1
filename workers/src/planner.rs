//! Planners that turn observations into actions for a batch of environments at once, each env with
//! its own goal, history and plans.
//!
//! - [`HdmiPlanner`]: Alg. 5 (goal reaching) and Alg. 3 (reward maximizing: classifier-free
//!   guidance with y = `return_target` when the goal diffuser was trained with returns). The goal
//!   diffuser samples the subgoal sequence with the start and the reached subgoals inpainted as a
//!   prefix (receding-horizon control: each replan after a subgoal is reached has one free
//!   position fewer) and, when reaching a goal, the goal inpainted last; the trajectory diffuser
//!   samples the states to the next subgoal with the recent state history inpainted as a prefix and
//!   the subgoal last (with its stride channel, the plan is read back in env time: one state per
//!   env step, so its second state is ŝ_{t+1}; see [`in_env_steps`]); the action comes from the
//!   inverse dynamics on (s_t, ŝ_{t+k}), k the env steps it was trained to reach (1 as Alg. 5
//!   writes it), from Diffuser's tracking rule (`action = "track"`) or from D4RL's waypoint controller toward the
//!   planned position (`"waypoint"`). Once at the goal it holds it at rest (`hold_goal`), as
//!   Diffuser does after its plan has run out.
//!
//!   Reward maximizing (a reset with no goals: the locomotion protocol) leaves the sequence's end
//!   free and needs a goal diffuser trained that way (`condition.goal = false`). A subgoal there
//!   is a body state, not a place to be within a radius of: it counts as reached once the env has
//!   run the env steps that the first state plan toward it spanned (its stride times its length;
//!   a goal-level replan starts that count again), and the state reached joins the prefix. Once
//!   every position of the sequence is fixed, the goal level plans a new one from the current
//!   state (the paper's `while not done`).
//! - [`FlatPlanner`]: one diffuser over the whole horizon, start and goal inpainted (Diffuser's
//!   protocol: plan once, track the planned states; `replan_every` re-plans from the current state).
//!   Reward maximizing (no goals) inpaints the start alone and guides a return-conditioned model
//!   toward y = `return_target`, re-planning at least when the plan runs out: Decision Diffuser's
//!   planner, with its inverse dynamics for the action.
//!
//! Goals are positions; a goal state has zero velocity, as in Diffuser (or, with `goal_dims`,
//! only its position is inpainted). Noise comes from one
//! generator per env, seeded from the planner seed and the env's start observation, so planning
//! a batch draws for each env what planning it alone would.

use hdmi_shared::serde_defaults::{is_one, is_zero, one};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::diffusion::{Inpaint, SamplerConfig, Schedule, WarmStart, sample_with};
use crate::error::{Result, invalid};
use crate::models::{Dit, InverseDynamics};
use crate::normalizer::Normalizer;
use crate::train::hierarchical::{DiffuserMeta, InverseMeta, Level, LevelDiffuser};
use crate::train::{Bc, Flat, InverseLearner, Loaded};

/// How actions follow the planned next state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionRule {
    /// a = F(s_t, ŝ_{t+1}) (the paper), or F(s_t, ŝ_{t+k}) with an inverse dynamics trained to
    /// reach k env steps (its checkpoint's `gap`).
    InverseDynamics,
    /// Diffuser's Maze2D controller: a = (p̂ − p) + (v̂ − v) toward the planned next state.
    Track,
    /// The controller that made the D4RL data, toward a planned position as its waypoint:
    /// a = 10 (p̂ − p) − v (reference/maze2d.md §4), p̂ the next planned position or, with a
    /// `lookahead` distance, the first planned position at least that far from the agent. It
    /// reads no planned velocity, so it works with plans whose velocities do not match their
    /// motion (states resampled in time, or a plan that starts out of its data).
    Waypoint,
}

/// Which of HDMI's levels plan: both (the method), or one replaced by the simplest stand-in, for
/// the reference rows that show what each learned level contributes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Levels {
    /// The goal and the trajectory diffusers.
    #[default]
    Both,
    /// No goal level: the next subgoal is the goal itself.
    NoGoal,
    /// No trajectory level: the plan to the next subgoal is the straight line in state space
    /// (M states; with a stride channel, read in env time at the middle of the data's strides).
    NoTrajectory,
    /// Neither: the shortest path over the maze's free cells, walked at `oracle_speed`
    /// ([`crate::oracle`]): what the action rule makes of a route that is always right. Reads
    /// only the inverse dynamics.
    Oracle,
    /// No goal level, reward maximizing: the subgoals are a goal sequence of the hierarchical
    /// dataset (the evaluation takes the one with the highest return label), walked in order
    /// from its second entry whatever the start, its last entry repeated once it runs out
    /// ([`HdmiPlanner::follow_data_goals`]). What the trajectory level and the inverse dynamics
    /// make of subgoals that a trajectory of the data did reach.
    DataGoals,
}

impl Levels {
    fn is_both(&self) -> bool {
        *self == Self::Both
    }
}

/// Reward maximizing with a trajectory diffuser that plans its stride: how each state plan's
/// stride (the env steps between its states) is set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StrideRule {
    /// Sampled with every plan. The first plan toward a subgoal sets when it counts as reached
    /// (its span); each re-plan toward it spans what its own sampled stride says, from the
    /// current state, however much of that time has gone.
    #[default]
    Sampled,
    /// Sampled by the first plan toward a subgoal, which sets when it is due; every re-plan toward
    /// it has its stride inpainted so that it spans the env steps left until then (within the
    /// data's strides): the remaining horizon shrinks as time passes, so the next planned state
    /// is one env step along a way that arrives on time.
    Remaining,
}

impl StrideRule {
    fn is_sampled(&self) -> bool {
        *self == Self::Sampled
    }
}

fn oracle_speed() -> f32 {
    3.0
}

fn is_oracle_speed(v: &f32) -> bool {
    *v == oracle_speed()
}

/// Which weights a planner's networks carry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weights {
    /// The checkpoints' (EMA) weights.
    #[default]
    Trained,
    /// The weights each trainer started from: its networks built with libtorch seeded as at its
    /// step 0, with the checkpoint's normalizers (see [`crate::train::load_initial`]).
    Initial,
}

impl Weights {
    pub(crate) fn is_trained(&self) -> bool {
        *self == Self::Trained
    }
}

/// How one level samples and how often it re-plans.
///
/// Each goal re-plan starts the trajectory level's state plan afresh, so with the goal level
/// re-planning every step (`goal.replan_every = 1`) the trajectory level's `replan_every` and
/// `warm_start` change nothing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LevelSampling {
    /// DDPM or DDIM, guidance w, temperature α.
    pub sampler: SamplerConfig,
    /// Re-plan every this many env steps (1 = every step, as the paper); 0 = only when the plan
    /// runs out (the goal level also re-plans whenever a subgoal is reached).
    pub replan_every: usize,
    /// Warm start: a re-plan starts from the previous plan noised this far up the schedule
    /// (0 = off: from pure noise).
    pub warm_start: f64,
}

impl Default for LevelSampling {
    fn default() -> Self {
        Self { sampler: SamplerConfig::default(), replan_every: 1, warm_start: 0.0 }
    }
}

/// The hierarchical planner's knobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HdmiPlannerConfig {
    /// The goal level (re-plans when a subgoal is reached, and every `replan_every` steps if > 0).
    pub goal: LevelSampling,
    /// The trajectory level.
    pub trajectory: LevelSampling,
    /// A subgoal counts as reached within this distance of its position.
    pub subgoal_radius: f32,
    /// At most this many recent states are inpainted as the trajectory plan's prefix (≥ 1: the
    /// current state).
    pub history: usize,
    /// The return condition y of a return-conditioned goal diffuser (Alg. 3: 1).
    pub return_target: f32,
    /// How the action follows the plan.
    pub action: ActionRule,
    /// Which levels plan (reference rows replace one by a stand-in).
    #[serde(default, skip_serializing_if = "Levels::is_both")]
    pub levels: Levels,
    /// With `levels = "oracle"`: the speed (units per second) at which the oracle walks its path
    /// (the maze2d-umaze data's median speed is 3.2).
    #[serde(default = "oracle_speed", skip_serializing_if = "is_oracle_speed")]
    pub oracle_speed: f32,
    /// The networks' weights: trained, or as their trainers initialized them (the reference rows
    /// of untrained models: the same pipeline at step 0).
    #[serde(default, skip_serializing_if = "Weights::is_trained")]
    pub weights: Weights,
    /// The goal (last in the subgoal plan) and the next subgoal (last in the state plan) are
    /// inpainted in their first `goal_dims` values only (0: the whole state, as Alg. 3/5 and
    /// Diffuser, whose goal is the position at rest). On Maze2D, 2 fixes positions and leaves
    /// the velocity of arrival to the diffusers: the data passes the goal moving, not at rest.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub goal_dims: usize,
    /// With `action = "waypoint"`: steer toward the first state of the plan, from the next one
    /// on, whose position is at least this far from the agent's (the plan's last state if none is);
    /// 0 = the next planned state. D4RL's controller steers toward cell centres, about a cell
    /// ahead; toward the next planned state, one env step ahead, it brakes to a crawl.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub lookahead: f32,
    /// Reward maximizing, with a trajectory diffuser that plans its stride: how a state plan's
    /// stride is set.
    #[serde(default, skip_serializing_if = "StrideRule::is_sampled")]
    pub stride: StrideRule,
    /// Once within `subgoal_radius` of the goal, stop planning and hold the goal at rest: the
    /// action rule steers toward (goal position, zero velocity), as Diffuser's protocol does once
    /// its plan has run out (reference/maze2d.md §6.4). Without it an agent that reached the goal
    /// drifts off again (on maze2d-umaze, episodes started at the goal scored 5 to 23 instead of
    /// 200).
    pub hold_goal: bool,
}

impl Default for HdmiPlannerConfig {
    fn default() -> Self {
        Self {
            goal: LevelSampling { replan_every: 0, ..LevelSampling::default() },
            trajectory: LevelSampling::default(),
            subgoal_radius: 0.5,
            history: 1,
            return_target: 1.0,
            action: ActionRule::InverseDynamics,
            levels: Levels::Both,
            oracle_speed: oracle_speed(),
            weights: Weights::Trained,
            goal_dims: 0,
            lookahead: 0.0,
            stride: StrideRule::Sampled,
            hold_goal: true,
        }
    }
}

impl HdmiPlannerConfig {
    /// Checks the knobs; errors name the field.
    pub fn validate(&self) -> Result<()> {
        for (name, l) in [("goal", &self.goal), ("trajectory", &self.trajectory)] {
            if !(0.0..=1.0).contains(&l.warm_start) {
                return Err(invalid(&format!("{name}.warm_start"), "must be in [0, 1]"));
            }
            if l.sampler.temperature.is_nan() || l.sampler.temperature <= 0.0 {
                return Err(invalid(&format!("{name}.sampler.temperature"), "must be positive"));
            }
        }
        if self.history < 1 {
            return Err(invalid("history", "must be at least 1 (the current state)"));
        }
        if self.subgoal_radius.is_nan() || self.subgoal_radius <= 0.0 {
            return Err(invalid("subgoal_radius", "must be positive"));
        }
        if !self.oracle_speed.is_finite() || self.oracle_speed <= 0.0 {
            return Err(invalid("oracle_speed", "must be a positive speed"));
        }
        validate_lookahead(self.action, self.lookahead)
    }
}

/// What a planner did for one env, for records and figures.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    /// The first subgoal plan (positions), if the planner has a goal level.
    pub first_plan: Vec<[f32; 2]>,
    /// The subgoals reached, in order.
    pub reached: Vec<[f32; 2]>,
    /// Goal-level and trajectory-level samplings.
    pub plans: [usize; 2],
    /// Steps whose action followed a plan (not holding the goal), and of those, the steps whose
    /// aim point was the plan's inpainted end (the subgoal or goal, or past the plan's end)
    /// rather than a state the model planned.
    #[serde(default)]
    pub aims: AimCounts,
}

/// How often a planner's aim point was a planned state, and how often its plan's inpainted end.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AimCounts {
    /// Steps whose action followed a plan.
    pub decisions: usize,
    /// Of those, the steps that aimed at the plan's inpainted end.
    pub at_end: usize,
}

impl AimCounts {
    fn count(&mut self, at_end: bool) {
        self.decisions += 1;
        self.at_end += usize::from(at_end);
    }
}

/// Action tracking: how far the states an env reached were from the planned states its actions
/// aimed at one env step on ([`Policy::aimed`]), in raw observation units.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    /// Steps compared (a step that ended its episode is not: the sim actor has reset that env).
    pub steps: usize,
    /// Σ over those steps of |s_{t+1} − ŝ_{t+1}|², summed over the state's values.
    pub squared_miss: f64,
}

impl Tracking {
    /// Counts one step: the observation reached against the state aimed at.
    pub fn add(&mut self, reached: &[f32], aimed: &[f32]) {
        self.steps += 1;
        self.squared_miss +=
            reached.iter().zip(aimed).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>();
    }

    /// Adds another count.
    pub fn merge(&mut self, other: Tracking) {
        self.steps += other.steps;
        self.squared_miss += other.squared_miss;
    }

    /// The root mean over steps of the squared miss (a distance in state space), if any step
    /// was compared.
    pub fn rms_miss(&self) -> Option<f64> {
        (self.steps > 0).then(|| (self.squared_miss / self.steps as f64).sqrt())
    }
}

/// A batched policy: one call advances every env.
pub trait Policy {
    /// Starts one episode per env: observations (B, S) and goal positions (B, 2).
    fn reset(&mut self, observations: &[f32], goals: &[f32]) -> Result<()>;
    /// The actions (B, A) for the observations (B, S).
    fn act(&mut self, observations: &[f32]) -> Result<Vec<f32>>;
    /// What it did for env `i`.
    fn trace(&self, i: usize) -> Trace;
    /// The state (raw observation values) that env `i`'s last action was chosen to reach at the
    /// next env step, where the action rule aimed at a planned state one step on: what the
    /// evaluation compares the next observation with (action tracking). `None` for policies
    /// that plan no states.
    fn aimed(&self, _i: usize) -> Option<&[f32]> {
        None
    }
}

/// One generator per env, for noise that does not depend on the batch.
struct EnvNoise(Vec<ChaCha8Rng>);

impl EnvNoise {
    /// One generator per env of `observations` (B × `s` values).
    fn new(seed: u64, observations: &[f32], s: usize) -> Self {
        Self(
            observations
                .chunks_exact(s)
                .map(|obs| {
                    let stream = obs.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, x| {
                        (h ^ u64::from(x.to_bits())).wrapping_mul(0x0100_0000_01b3)
                    });
                    let mut r = ChaCha8Rng::seed_from_u64(seed);
                    r.set_stream(stream);
                    r
                })
                .collect(),
        )
    }

    /// A (rows.len(), L, S) standard normal draw, row j from env rows[j]'s generator.
    fn draw(&mut self, rows: &[usize], l: i64, s: i64, device: Device) -> Tensor {
        let per = (l * s) as usize;
        let mut v = Vec::with_capacity(rows.len() * per);
        for &r in rows {
            v.extend((0..per).map(|_| {
                let x: f32 = StandardNormal.sample(&mut self.0[r]);
                x
            }));
        }
        Tensor::from_slice(&v).view([rows.len() as i64, l, s]).to_device(device)
    }
}

/// A loaded diffuser level.
struct Diffuser {
    dit: Dit,
    schedule: Schedule,
    length: i64,
    cond_dim: i64,
}

impl Diffuser {
    fn new(dit: Dit, steps: usize, length: i64, cond_dim: i64) -> Self {
        Self { dit, schedule: Schedule::cosine(steps), length, cond_dim }
    }

    /// Samples sequences for the envs `rows`: each with its constrained `(position, state)`
    /// entries (normalized; a NaN value leaves that dim free), and optionally warm-started from
    /// `previous` (rows.len(), L, S).
    #[allow(clippy::too_many_arguments)]
    fn plan(
        &self,
        rows: &[usize],
        constraints: &[Vec<(i64, Vec<f32>)>],
        sampling: &LevelSampling,
        y: Option<f32>,
        previous: Option<&Tensor>,
        noise: &mut EnvNoise,
        s: i64,
        device: Device,
    ) -> Tensor {
        let (b, l) = (rows.len() as i64, self.length);
        let mut mask = vec![0f32; (b * l * s) as usize];
        let mut values = vec![0f32; (b * l * s) as usize];
        for (j, cs) in constraints.iter().enumerate() {
            for (pos, state) in cs {
                let at = (j as i64 * l * s + pos * s) as usize;
                for (d, v) in state.iter().enumerate().filter(|(_, v)| !v.is_nan()) {
                    mask[at + d] = 1.0;
                    values[at + d] = *v;
                }
            }
        }
        let shape = [b, l, s];
        let inpaint = Inpaint {
            mask: Tensor::from_slice(&mask).view(shape).to_device(device),
            values: Tensor::from_slice(&values).view(shape).to_device(device),
        };
        let cond = (self.cond_dim > 0)
            .then(|| Tensor::full([b, 1], f64::from(y.unwrap_or(1.0)), (Kind::Float, device)));
        let warm = match (previous, sampling.warm_start > 0.0) {
            (Some(plan), true) => Some(WarmStart { plan, depth: sampling.warm_start }),
            _ => None,
        };
        let mut draw = || noise.draw(rows, l, s, device);
        sample_with(
            &self.dit,
            &self.schedule,
            shape,
            cond.as_ref(),
            Some(&inpaint),
            &sampling.sampler,
            warm,
            &mut draw,
        )
    }
}

fn row(t: &Tensor, j: i64) -> Vec<f32> {
    Vec::<f32>::try_from(t.get(j).to_kind(Kind::Float).contiguous().view([-1])).unwrap_or_default()
}

/// Per-env state of the hierarchical planner (normalized units).
#[derive(Clone, Default)]
struct EnvState {
    /// The goal state; empty when reward maximizing.
    goal: Vec<f32>,
    /// h_g: the start, then every reached subgoal.
    reached: Vec<Vec<f32>>,
    /// The current subgoal plan (N × S).
    goal_plan: Vec<f32>,
    /// Steps since the goal level planned.
    goal_age: usize,
    /// h_s: states since the last subgoal.
    history: Vec<Vec<f32>>,
    /// The trajectory diffuser's last sample (M × its width), for warm starts.
    traj_sample: Vec<f32>,
    /// The current state plan (M × S, or one state per env step with the stride channel) and how
    /// many history states it had as prefix.
    traj_plan: Vec<f32>,
    traj_prefix: usize,
    traj_age: usize,
    replan_goal: bool,
    /// At the goal and holding it (`hold_goal`).
    holding: bool,
    /// Env steps since the episode began.
    clock: usize,
    /// Reward maximizing: the step at which the next subgoal counts as reached (set by the first
    /// state plan toward it).
    subgoal_due: Option<usize>,
    /// The planned state the last action aimed at, one env step on (raw; see [`Policy::aimed`]).
    aimed: Option<Vec<f32>>,
    trace: Trace,
}

/// HDMI's planner (see the module docs).
pub struct HdmiPlanner {
    cfg: HdmiPlannerConfig,
    goal: Diffuser,
    trajectory: Diffuser,
    inverse: InverseDynamics,
    states: Normalizer,
    actions: Normalizer,
    /// The trajectory diffuser's stride channel (see [`in_env_steps`]).
    stride: Option<Normalizer>,
    /// The env steps the inverse dynamics reaches: its target is the plan's state that far on.
    inverse_gap: usize,
    /// Whether the goal diffuser's sequences end at a goal (`condition.goal`).
    goal_inpainted: bool,
    /// Reward maximizing: the envs were reset with no goals.
    reward: bool,
    /// With `levels = "data_goals"`: the goal sequence its subgoals are taken from (normalized,
    /// L × S).
    data_goals: Vec<f32>,
    device: Device,
    s: i64,
    seed: u64,
    noise: EnvNoise,
    envs: Vec<EnvState>,
}

impl HdmiPlanner {
    /// The planner over loaded checkpoints of the three levels.
    pub fn new(
        cfg: HdmiPlannerConfig,
        goal: Loaded<LevelDiffuser>,
        trajectory: Loaded<LevelDiffuser>,
        inverse: Loaded<InverseLearner>,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        if cfg.levels == Levels::Oracle {
            let why =
                "is planned by the oracle planner (hdmi_workers::oracle), not by HDMI's levels";
            return Err(invalid("levels = \"oracle\"", why));
        }
        let check = |m: &DiffuserMeta, want: Level, field: &str| {
            if m.level == want {
                Ok(())
            } else {
                Err(invalid(field, format!("is a {} diffuser", m.level.as_str())))
            }
        };
        check(&goal.meta, Level::Goal, "goal checkpoint")?;
        check(&trajectory.meta, Level::Trajectory, "trajectory checkpoint")?;
        let InverseMeta { state_normalizer, action_normalizer, gap, .. } = inverse.meta.clone();
        let s = goal.meta.dit.x_dim;
        let stride = trajectory.meta.stride_normalizer.clone();
        let width = trajectory.meta.dit.x_dim;
        if width != s + i64::from(stride.is_some()) {
            let why = format!("has {width} values per state, the goal diffuser {s}");
            return Err(invalid("trajectory checkpoint", why));
        }
        if stride.is_none() && cfg.stride == StrideRule::Remaining {
            let why = "needs a trajectory diffuser that plans its stride (this one does not)";
            return Err(invalid("stride = \"remaining\"", why));
        }
        if stride.is_some() && cfg.history != 1 {
            // A history is one env step apart; the plan's states are a stride apart.
            let why = "must be 1 with a trajectory diffuser that plans its stride";
            return Err(invalid("history", why));
        }
        if cfg.goal_dims as i64 > s {
            let why = format!("{} is more than the state's {s} values", cfg.goal_dims);
            return Err(invalid("goal_dims", why));
        }
        let device = goal.model.vs.device();
        let goal_inpainted = goal.config.condition.goal;
        let level = |l: Loaded<LevelDiffuser>| {
            let m = l.meta.dit.clone();
            Diffuser::new(l.model.nets.diffuser, l.config.diffusion.steps, m.horizon, m.cond_dim)
        };
        Ok(Self {
            cfg,
            goal: level(goal),
            trajectory: level(trajectory),
            inverse: inverse.model.nets.inverse_dynamics,
            states: state_normalizer,
            actions: action_normalizer,
            stride,
            inverse_gap: gap.max(1),
            goal_inpainted,
            reward: false,
            data_goals: Vec::new(),
            device,
            s,
            seed,
            noise: EnvNoise(Vec::new()),
            envs: Vec::new(),
        })
    }

    /// With `levels = "data_goals"`: takes the subgoals from `sequence` (L × S, the dataset's
    /// units, starting at its trajectory's initial state).
    pub fn follow_data_goals(&mut self, sequence: &[f32]) -> Result<()> {
        let s = self.s as usize;
        if self.cfg.levels != Levels::DataGoals {
            return Err(invalid("levels", "a goal sequence from the data needs \"data_goals\""));
        }
        if sequence.len() < 2 * s || !sequence.len().is_multiple_of(s) {
            let why = format!("has {} values: not two or more states of {s}", sequence.len());
            return Err(invalid("data goal sequence", why));
        }
        self.data_goals = self.normalized(sequence);
        Ok(())
    }

    fn normalized(&self, raw: &[f32]) -> Vec<f32> {
        let mut v = raw.to_vec();
        self.states.normalize(&mut v);
        v
    }

    fn position(&self, normalized: &[f32]) -> [f32; 2] {
        let mut v = normalized.to_vec();
        self.states.unnormalize(&mut v);
        [v[0], v[1]]
    }

    /// A goal or subgoal as an inpainting constraint: its values past `goal_dims` left free.
    fn goal_entries(&self, mut state: Vec<f32>) -> Vec<f32> {
        if self.cfg.goal_dims > 0 {
            state.iter_mut().skip(self.cfg.goal_dims).for_each(|v| *v = f32::NAN);
        }
        state
    }

    /// The next subgoal of env `e` (normalized): the plan's entry after the reached prefix, or the
    /// goal once the prefix fills the sequence.
    fn next_subgoal(&self, e: &EnvState) -> Vec<f32> {
        let n = self.goal.length as usize;
        let s = self.s as usize;
        let i = e.reached.len();
        if (!self.reward && i >= n - 1) || e.goal_plan.is_empty() {
            e.goal.clone()
        } else {
            e.goal_plan[i.min(n - 1) * s..(i.min(n - 1) + 1) * s].to_vec()
        }
    }

    /// How many subgoals of a sequence its prefix may fix before the goal level stops planning:
    /// all but the goal when reaching one, all when reward maximizing (which then starts anew).
    fn prefix_limit(&self) -> usize {
        self.goal.length as usize - usize::from(!self.reward)
    }

    fn plan_goals(&mut self, rows: &[usize]) {
        let n = self.goal.length;
        let limit = self.prefix_limit();
        let rows: Vec<usize> =
            rows.iter().copied().filter(|&r| self.envs[r].reached.len() < limit).collect();
        if rows.is_empty() {
            return;
        }
        if self.cfg.levels == Levels::DataGoals {
            return self.take_data_goals(&rows);
        }
        let constraints: Vec<Vec<(i64, Vec<f32>)>> = rows
            .iter()
            .map(|&r| {
                let e = &self.envs[r];
                let mut c: Vec<(i64, Vec<f32>)> =
                    e.reached.iter().enumerate().map(|(i, g)| (i as i64, g.clone())).collect();
                if !self.reward {
                    c.push((n - 1, self.goal_entries(e.goal.clone())));
                }
                c
            })
            .collect();
        let previous = self.previous(&rows, self.s, |e| &e.goal_plan);
        let plans = self.goal.plan(
            &rows,
            &constraints,
            &self.cfg.goal,
            Some(self.cfg.return_target),
            previous.as_ref(),
            &mut self.noise,
            self.s,
            self.device,
        );
        for (j, &r) in rows.iter().enumerate() {
            self.set_goal_plan(r, row(&plans, j as i64));
            self.envs[r].trace.plans[0] += 1;
        }
    }

    /// Env `r`'s new subgoal plan (normalized, N × S): the first one is traced, and the wait for
    /// the next subgoal starts again.
    fn set_goal_plan(&mut self, r: usize, plan: Vec<f32>) {
        let e = &mut self.envs[r];
        if e.trace.first_plan.is_empty() {
            let mut raw = plan.clone();
            self.states.unnormalize(&mut raw);
            e.trace.first_plan = raw.chunks_exact(self.s as usize).map(|x| [x[0], x[1]]).collect();
        }
        e.goal_plan = plan;
        e.goal_age = 0;
        e.subgoal_due = None;
    }

    /// `levels = "data_goals"`: each row's subgoal plan is the data's sequence aligned with its
    /// reached prefix, whose first entry stands for the data's entry at the subgoals reached
    /// before the prefix began, so that the plan's entry after the prefix is the data's next one.
    fn take_data_goals(&mut self, rows: &[usize]) {
        let (n, s) = (self.goal.length as usize, self.s as usize);
        let last = self.data_goals.len() / s - 1;
        for &r in rows {
            let e = &self.envs[r];
            let at = (e.trace.reached.len() + 1).saturating_sub(e.reached.len());
            let plan = (at..at + n)
                .flat_map(|i| {
                    let i = i.min(last);
                    self.data_goals[i * s..(i + 1) * s].iter().copied()
                })
                .collect();
            self.set_goal_plan(r, plan);
        }
    }

    /// The previous plans of `rows` (`width` values per position) as one tensor, if every one has
    /// a plan to warm-start from.
    fn previous(
        &self,
        rows: &[usize],
        width: i64,
        plan: impl Fn(&EnvState) -> &Vec<f32>,
    ) -> Option<Tensor> {
        let mut v = Vec::new();
        for &r in rows {
            let p = plan(&self.envs[r]);
            if p.is_empty() {
                return None;
            }
            v.extend_from_slice(p);
        }
        Some(Tensor::from_slice(&v).view([rows.len() as i64, -1, width]).to_device(self.device))
    }

    fn plan_trajectories(&mut self, rows: &[usize]) {
        if rows.is_empty() {
            return;
        }
        let m = self.trajectory.length;
        let keep = self.cfg.history.min(m as usize - 1);
        let mut constraints = Vec::with_capacity(rows.len());
        for &r in rows {
            let e = &self.envs[r];
            let h = &e.history[e.history.len().saturating_sub(keep)..];
            let mut c: Vec<(i64, Vec<f32>)> =
                h.iter().enumerate().map(|(i, x)| (i as i64, x.clone())).collect();
            c.push((m - 1, self.goal_entries(self.next_subgoal(e))));
            if let (StrideRule::Remaining, true, Some(stride), Some(due)) =
                (self.cfg.stride, self.reward, &self.stride, e.subgoal_due)
            {
                let value = stride_channel(due.saturating_sub(e.clock), m as usize, stride);
                let mut entry = vec![f32::NAN; self.s as usize];
                entry.push(value);
                c.extend((0..m).map(|p| (p, entry.clone())));
            }
            constraints.push(c);
        }
        let width = self.s + i64::from(self.stride.is_some());
        if self.cfg.levels == Levels::NoTrajectory {
            for (&r, c) in rows.iter().zip(&constraints) {
                let line = self.straight_line(&c[c.len() - 2].1, &c[c.len() - 1].1, m as usize);
                let e = &mut self.envs[r];
                e.traj_sample = line.0;
                e.traj_plan = line.1;
                e.traj_prefix = 1;
                e.traj_age = 0;
            }
            return;
        }
        let previous = self.previous(rows, width, |e| &e.traj_sample);
        let plans = self.trajectory.plan(
            rows,
            &constraints,
            &self.cfg.trajectory,
            None,
            previous.as_ref(),
            &mut self.noise,
            width,
            self.device,
        );
        for (j, &r) in rows.iter().enumerate() {
            let sample = row(&plans, j as i64);
            let plan = match &self.stride {
                Some(stride) => in_env_steps(&sample, self.s as usize, stride),
                None => sample.clone(),
            };
            let e = &mut self.envs[r];
            let prefix = keep.min(e.history.len());
            let span = (plan.len() / self.s as usize).saturating_sub(prefix).max(1);
            e.subgoal_due.get_or_insert(e.clock + span);
            e.traj_sample = sample;
            e.traj_plan = plan;
            e.traj_prefix = prefix;
            e.traj_age = 0;
            e.trace.plans[1] += 1;
        }
    }

    /// The stand-in for the trajectory level: `m` states on the straight line from `from` to `to`
    /// (normalized; `to`'s free values are `from`'s), as (sample, plan): with a stride channel
    /// the sample carries the channel's middle value and the plan is read in env time.
    fn straight_line(&self, from: &[f32], to: &[f32], m: usize) -> (Vec<f32>, Vec<f32>) {
        let with_stride = self.stride.is_some();
        let mut sample = Vec::with_capacity(m * (from.len() + usize::from(with_stride)));
        for j in 0..m {
            let u = j as f32 / (m - 1).max(1) as f32;
            for (a, b) in from.iter().zip(to) {
                let b = if b.is_nan() { *a } else { *b };
                sample.push(a + u * (b - a));
            }
            if with_stride {
                sample.push(0.0);
            }
        }
        let plan = match &self.stride {
            Some(stride) => in_env_steps(&sample, from.len(), stride),
            None => sample.clone(),
        };
        (sample, plan)
    }

    /// Env `i`'s current plans in the dataset's units: the subgoal sequence (N × S) and the
    /// state sequence (M × S), and how many of the subgoal plan's entries were inpainted from
    /// the reached prefix h_g (the start and the subgoals reached).
    pub fn plans(&self, i: usize) -> (Vec<f32>, Vec<f32>, usize) {
        let e = &self.envs[i];
        let (mut g, mut t) = (e.goal_plan.clone(), e.traj_plan.clone());
        self.states.unnormalize(&mut g);
        self.states.unnormalize(&mut t);
        (g, t, e.reached.len())
    }
}

/// `lookahead` is a distance, read only by the waypoint rule.
fn validate_lookahead(action: ActionRule, lookahead: f32) -> Result<()> {
    if lookahead.is_nan() || lookahead < 0.0 {
        return Err(invalid("lookahead", "must be a distance of 0 or more"));
    }
    if lookahead > 0.0 && action != ActionRule::Waypoint {
        return Err(invalid("lookahead", "is read only by action = \"waypoint\""));
    }
    Ok(())
}

/// The index of the plan's first state from `from` on whose position (its first two values, in
/// the agent's units via `position`) is at least `distance` from `p`; the last state if none is.
pub(crate) fn lookahead_index(
    plan: &[f32],
    s: usize,
    from: usize,
    p: [f32; 2],
    distance: f32,
    position: impl Fn(&[f32]) -> [f32; 2],
) -> usize {
    let n = plan.len() / s;
    (from..n)
        .find(|&i| {
            let q = position(&plan[i * s..(i + 1) * s]);
            (q[0] - p[0]).hypot(q[1] - p[1]) >= distance
        })
        .unwrap_or(n - 1)
}

/// A sampled state plan with its stride channel (M × (S + 1), normalized) read back in env time:
/// one state per env step (K + 1 × S). The stride (env steps between consecutive plan states) is
/// the plan's mean channel value, unnormalized and exponentiated; the plan spans
/// K = round((M − 1) · stride) env steps (at least 1, at most [`MAX_PLAN_STEPS`]), and state k is
/// the plan interpolated at index k (M − 1) / K, so the first and last states are the plan's own.
pub fn in_env_steps(sample: &[f32], s: usize, stride: &Normalizer) -> Vec<f32> {
    let w = s + 1;
    let m = sample.len() / w;
    let mut channel: Vec<f32> = sample.chunks_exact(w).map(|x| x[s]).collect();
    stride.unnormalize(&mut channel);
    let ln_stride = channel.iter().sum::<f32>() / m.max(1) as f32;
    let span = (m.saturating_sub(1) as f32 * ln_stride.exp()).round();
    let k = if span.is_finite() { (span as usize).clamp(1, MAX_PLAN_STEPS) } else { 1 };
    let mut plan = Vec::with_capacity((k + 1) * s);
    for i in 0..=k {
        let u = i as f32 * m.saturating_sub(1) as f32 / k as f32;
        let lo = (u.floor() as usize).min(m - 1);
        let hi = (lo + 1).min(m - 1);
        let frac = u - lo as f32;
        let (a, b) = (&sample[lo * w..lo * w + s], &sample[hi * w..hi * w + s]);
        plan.extend(a.iter().zip(b).map(|(x, y)| x + frac * (y - x)));
    }
    plan
}

/// The stride channel's value (normalized) for a plan of `m` states that spans `steps` env steps
/// from its first state to its last (at least 1); under min-max limits, held within the data's
/// strides.
pub fn stride_channel(steps: usize, m: usize, stride: &Normalizer) -> f32 {
    let mut v = [(steps.max(1) as f32 / m.saturating_sub(1).max(1) as f32).ln()];
    stride.normalize(&mut v);
    match stride {
        Normalizer::Limits { .. } => v[0].clamp(-1.0, 1.0),
        Normalizer::ZScore { .. } => v[0],
    }
}

/// The most env steps a plan read back by [`in_env_steps`] spans (a model's stride far out of
/// its data must not make a plan of millions of states).
pub const MAX_PLAN_STEPS: usize = 2000;

/// A goal state: the position with zero velocity.
fn goal_state(goal: &[f32], s: usize) -> Vec<f32> {
    let mut g = vec![0.0; s];
    g[..2].copy_from_slice(&goal[..2]);
    g
}

impl Policy for HdmiPlanner {
    fn reset(&mut self, observations: &[f32], goals: &[f32]) -> Result<()> {
        let s = self.s as usize;
        let b = observations.len() / s;
        self.reward = goals.is_empty();
        if !self.reward && goals.len() != 2 * b {
            return Err(invalid("goals", format!("{} values for {b} envs", goals.len())));
        }
        if !self.reward && self.cfg.stride == StrideRule::Remaining {
            let why = "is for reward maximizing (a goal-reaching subgoal is reached where it is)";
            return Err(invalid("stride = \"remaining\"", why));
        }
        if self.cfg.levels == Levels::DataGoals {
            if !self.reward {
                return Err(invalid("levels = \"data_goals\"", "is for reward maximizing"));
            }
            if self.data_goals.is_empty() {
                let why = "has no goal sequence to follow (HdmiPlanner::follow_data_goals)";
                return Err(invalid("levels = \"data_goals\"", why));
            }
        } else if self.reward == self.goal_inpainted {
            let why = if self.reward {
                "was trained to end its sequences at a goal (condition.goal = true); reward \
                 maximizing gives none: train it with condition.goal = false"
            } else {
                "was trained with no goal (condition.goal = false); goal reaching needs one"
            };
            return Err(invalid("goal checkpoint", why));
        }
        self.noise = EnvNoise::new(self.seed, observations, s);
        let goal = |i: usize| match self.reward {
            true => Vec::new(),
            false => self.normalized(&goal_state(&goals[2 * i..2 * i + 2], s)),
        };
        self.envs = (0..b)
            .map(|i| {
                let obs = self.normalized(&observations[i * s..(i + 1) * s]);
                EnvState {
                    goal: goal(i),
                    reached: vec![obs],
                    replan_goal: true,
                    ..EnvState::default()
                }
            })
            .collect();
        Ok(())
    }

    fn act(&mut self, observations: &[f32]) -> Result<Vec<f32>> {
        let s = self.s as usize;
        let b = self.envs.len();
        if observations.len() != b * s {
            return Err(invalid(
                "observations",
                format!("{} values for {b} envs of {s}", observations.len()),
            ));
        }
        let obs: Vec<Vec<f32>> =
            (0..b).map(|i| self.normalized(&observations[i * s..(i + 1) * s])).collect();
        let radius = self.cfg.subgoal_radius;
        let near = |p: [f32; 2], q: [f32; 2]| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() < radius
        };
        if self.cfg.hold_goal && !self.reward {
            for (i, o) in obs.iter().enumerate() {
                let at_goal = near(self.position(o), self.position(&self.envs[i].goal));
                self.envs[i].holding |= at_goal;
            }
        }
        // Subgoals reached: RHC keeps them as the goal plan's prefix (reward maximizing: the
        // state reached, and a new sequence once the prefix fills this one).
        let limit = self.prefix_limit();
        for (i, o) in obs.iter().enumerate() {
            let e = &self.envs[i];
            if e.holding || e.goal_plan.is_empty() || (!self.reward && e.reached.len() >= limit) {
                continue;
            }
            let sub = self.next_subgoal(e);
            let (p, q) = (self.position(o), self.position(&sub));
            let reached = match self.reward {
                true => e.subgoal_due.is_some_and(|due| e.clock >= due),
                false => near(p, q),
            };
            if reached {
                let e = &mut self.envs[i];
                e.trace.reached.push(q);
                if self.reward {
                    if e.reached.len() + 1 >= limit {
                        e.reached.clear();
                    }
                    e.reached.push(o.clone());
                    e.subgoal_due = None;
                } else {
                    e.reached.push(sub);
                }
                e.history.clear();
                e.traj_plan.clear();
                e.traj_sample.clear();
                e.replan_goal = true;
            }
        }
        let every = self.cfg.goal.replan_every;
        let goal_level = self.cfg.levels != Levels::NoGoal;
        let goal_rows: Vec<usize> = (0..b)
            .filter(|&i| {
                let e = &self.envs[i];
                goal_level && !e.holding && (e.replan_goal || (every > 0 && e.goal_age >= every))
            })
            .collect();
        self.plan_goals(&goal_rows);
        for &i in &goal_rows {
            self.envs[i].replan_goal = false;
            self.envs[i].traj_plan.clear();
            self.envs[i].traj_sample.clear();
        }
        let every = self.cfg.trajectory.replan_every;
        for (e, o) in self.envs.iter_mut().zip(&obs) {
            e.history.push(o.clone());
            e.goal_age += 1;
        }
        let traj_rows: Vec<usize> = (0..b)
            .filter(|&i| {
                let e = &self.envs[i];
                let next = e.traj_prefix + e.traj_age;
                !e.holding
                    && (e.traj_plan.is_empty()
                        || (every > 0 && e.traj_age >= every)
                        || next + 1 >= e.traj_plan.len() / s)
            })
            .collect();
        self.plan_trajectories(&traj_rows);
        // The planned next state of each env, then the action toward it.
        let mut next = Vec::with_capacity(b * s);
        // For each env following its plan (not holding), whether it aims at the plan's end, and
        // the state it aims at where that is the plan's next env step.
        let mut aims_at_end = Vec::with_capacity(b);
        let mut aimed = Vec::with_capacity(b);
        let lookahead = self.cfg.lookahead;
        for (i, e) in self.envs.iter().enumerate() {
            if e.holding {
                next.extend_from_slice(&e.goal);
                aimed.push(None);
                continue;
            }
            let reach =
                if self.cfg.action == ActionRule::InverseDynamics { self.inverse_gap } else { 1 };
            let end = e.traj_plan.len() / s - 1;
            let step_on = e.traj_prefix + e.traj_age + reach - 1;
            let mut at = step_on.min(end);
            if lookahead > 0.0 {
                let p = [observations[i * s], observations[i * s + 1]];
                let position = |x: &[f32]| self.position(x);
                at = lookahead_index(&e.traj_plan, s, at, p, lookahead, position);
            }
            let target = &e.traj_plan[at * s..(at + 1) * s];
            next.extend_from_slice(target);
            aims_at_end.push(at == end);
            aimed.push((reach == 1 && at == step_on).then(|| {
                let mut raw = target.to_vec();
                self.states.unnormalize(&mut raw);
                raw
            }));
        }
        for (e, a) in self.envs.iter_mut().zip(aimed) {
            e.aimed = a;
        }
        let following = self.envs.iter_mut().filter(|e| !e.holding);
        for (e, at_end) in following.zip(aims_at_end) {
            e.traj_age += 1;
            e.trace.aims.count(at_end);
        }
        for e in &mut self.envs {
            e.clock += 1;
        }
        let now: Vec<f32> = obs.concat();
        match self.cfg.action {
            ActionRule::InverseDynamics => {
                Ok(inverse_actions(&self.inverse, &self.actions, &now, &next, self.s, self.device))
            }
            rule => {
                let mut target = next;
                self.states.unnormalize(&mut target);
                Ok(follow(rule, observations, &target, s))
            }
        }
    }

    fn trace(&self, i: usize) -> Trace {
        self.envs[i].trace.clone()
    }

    fn aimed(&self, i: usize) -> Option<&[f32]> {
        self.envs.get(i)?.aimed.as_deref()
    }
}

/// The inverse dynamics' actions, unnormalized, for normalized states `now` and planned states
/// `next` (B × `s` each).
pub(crate) fn inverse_actions(
    net: &InverseDynamics,
    actions: &Normalizer,
    now: &[f32],
    next: &[f32],
    s: i64,
    device: Device,
) -> Vec<f32> {
    let t = |v: &[f32]| Tensor::from_slice(v).view([-1, s]).to_device(device);
    let a = net.act(&t(now), &t(next));
    let mut a =
        Vec::<f32>::try_from(a.to_kind(Kind::Float).contiguous().view([-1])).unwrap_or_default();
    actions.unnormalize(&mut a);
    a
}

/// Diffuser's Maze2D controller toward `targets` (B, S): a = (p̂ − p) + (v̂ − v), per env.
pub fn track(observations: &[f32], targets: &[f32], s: usize) -> Vec<f32> {
    observations
        .chunks_exact(s)
        .zip(targets.chunks_exact(s))
        .flat_map(|(o, t)| [(t[0] - o[0]) + (t[2] - o[2]), (t[1] - o[1]) + (t[3] - o[3])])
        .collect()
}

/// D4RL's waypoint controller toward the positions of `targets` (B, S): a = 10 (p̂ − p) − v.
pub fn waypoint(observations: &[f32], targets: &[f32], s: usize) -> Vec<f32> {
    observations
        .chunks_exact(s)
        .zip(targets.chunks_exact(s))
        .flat_map(|(o, t)| [10.0 * (t[0] - o[0]) - o[2], 10.0 * (t[1] - o[1]) - o[3]])
        .collect()
}

/// The actions of a controller rule toward `targets` (the inverse dynamics is a network, not a
/// rule: its callers run it themselves).
pub(crate) fn follow(
    rule: ActionRule,
    observations: &[f32],
    targets: &[f32],
    s: usize,
) -> Vec<f32> {
    match rule {
        ActionRule::Waypoint => waypoint(observations, targets, s),
        _ => track(observations, targets, s),
    }
}

/// The flat planner's knobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlatPlannerConfig {
    /// Sampling and re-planning (Diffuser: plan once, `replan_every = 0`).
    pub plan: LevelSampling,
    /// How the action follows the plan (Diffuser's published numbers: `track`).
    pub action: ActionRule,
    /// As [`HdmiPlannerConfig::lookahead`].
    #[serde(default, skip_serializing_if = "is_zero")]
    pub lookahead: f32,
    /// As [`HdmiPlannerConfig::weights`].
    #[serde(default, skip_serializing_if = "Weights::is_trained")]
    pub weights: Weights,
    /// The return condition y of a return-conditioned model (Decision Diffuser: the best return
    /// in the data, 1 on our [0, 1] labels).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub return_target: f32,
}

impl Default for FlatPlannerConfig {
    fn default() -> Self {
        Self {
            plan: LevelSampling { replan_every: 0, ..LevelSampling::default() },
            action: ActionRule::Track,
            lookahead: 0.0,
            weights: Weights::Trained,
            return_target: 1.0,
        }
    }
}

impl FlatPlannerConfig {
    /// Checks the knobs; errors name the field.
    pub fn validate(&self) -> Result<()> {
        validate_lookahead(self.action, self.lookahead)
    }
}

/// One diffuser over the whole horizon (Diffuser / Decision-Diffuser style; see the module docs).
pub struct FlatPlanner {
    cfg: FlatPlannerConfig,
    diffuser: Diffuser,
    inverse: InverseDynamics,
    states: Normalizer,
    actions: Normalizer,
    device: Device,
    s: i64,
    seed: u64,
    noise: EnvNoise,
    goals: Vec<Vec<f32>>,
    /// Whether the model's windows ended at an inpainted goal (`data.inpaint_last`).
    goal_inpainted: bool,
    /// How many env steps on the inverse dynamics reaches (`data.inverse_gap`).
    inverse_gap: usize,
    /// Reward maximizing: the envs were reset with no goals.
    reward: bool,
    plans: Vec<Vec<f32>>,
    ages: Vec<usize>,
    /// The planned state each env's last action aimed at, one env step on (see [`Policy::aimed`]).
    aimed: Vec<Option<Vec<f32>>>,
    traces: Vec<Trace>,
}

impl FlatPlanner {
    /// The planner over a loaded flat checkpoint.
    pub fn new(cfg: FlatPlannerConfig, model: Loaded<Flat>, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let meta = model.meta.clone();
        let device = model.model.vs.device();
        let steps = model.config.diffusion.steps;
        let goal_inpainted = model.config.data.inpaint_last;
        let inverse_gap = model.config.data.inverse_gap.max(1);
        let nets = model.model.nets;
        Ok(Self {
            cfg,
            diffuser: Diffuser::new(nets.diffuser, steps, meta.dit.horizon, meta.dit.cond_dim),
            inverse: nets.inverse_dynamics,
            states: meta.state_normalizer,
            actions: meta.action_normalizer,
            device,
            s: meta.dit.x_dim,
            seed,
            noise: EnvNoise(Vec::new()),
            goals: Vec::new(),
            goal_inpainted,
            inverse_gap,
            reward: false,
            plans: Vec::new(),
            ages: Vec::new(),
            aimed: Vec::new(),
            traces: Vec::new(),
        })
    }

    /// The plan env `i` follows, in raw state units (H × S values; empty before its first).
    pub fn plan(&self, i: usize) -> &[f32] {
        self.plans.get(i).map_or(&[], Vec::as_slice)
    }
}

impl Policy for FlatPlanner {
    fn reset(&mut self, observations: &[f32], goals: &[f32]) -> Result<()> {
        let s = self.s as usize;
        let b = observations.len() / s;
        self.reward = goals.is_empty();
        if !self.reward && goals.len() != 2 * b {
            return Err(invalid("goals", format!("{} values for {b} envs", goals.len())));
        }
        if self.reward && self.goal_inpainted {
            let why = "was trained with each window's last state inpainted (data.inpaint_last = \
                       true); reward maximizing gives no goal: train it with inpaint_last = false";
            return Err(invalid("flat checkpoint", why));
        }
        self.noise = EnvNoise::new(self.seed, observations, s);
        self.goals = (0..b)
            .map(|i| {
                if self.reward {
                    return Vec::new();
                }
                let mut g = goal_state(&goals[2 * i..2 * i + 2], s);
                self.states.normalize(&mut g);
                g
            })
            .collect();
        self.plans = vec![Vec::new(); b];
        self.ages = vec![0; b];
        self.aimed = vec![None; b];
        self.traces = vec![Trace::default(); b];
        Ok(())
    }

    fn act(&mut self, observations: &[f32]) -> Result<Vec<f32>> {
        let s = self.s as usize;
        let b = self.goals.len();
        if observations.len() != b * s {
            return Err(invalid("observations", format!("{} values", observations.len())));
        }
        let h = self.diffuser.length as usize;
        let every = self.cfg.plan.replan_every;
        // How many states along its plan an env aims: the inverse dynamics' reach, else one.
        let reach =
            if self.cfg.action == ActionRule::InverseDynamics { self.inverse_gap } else { 1 };
        // Reward maximizing has no goal to hold past the plan's end: it plans again there.
        let ran_out = |age: usize| self.reward && age + reach >= h;
        let rows: Vec<usize> = (0..b)
            .filter(|&i| {
                self.plans[i].is_empty()
                    || (every > 0 && self.ages[i] >= every)
                    || ran_out(self.ages[i])
            })
            .collect();
        if !rows.is_empty() {
            let constraints: Vec<Vec<(i64, Vec<f32>)>> = rows
                .iter()
                .map(|&i| {
                    let mut o = observations[i * s..(i + 1) * s].to_vec();
                    self.states.normalize(&mut o);
                    match self.reward {
                        true => vec![(0, o)],
                        false => vec![(0, o), (h as i64 - 1, self.goals[i].clone())],
                    }
                })
                .collect();
            let plans = self.diffuser.plan(
                &rows,
                &constraints,
                &self.cfg.plan,
                Some(self.cfg.return_target),
                None,
                &mut self.noise,
                self.s,
                self.device,
            );
            for (j, &i) in rows.iter().enumerate() {
                let mut p = row(&plans, j as i64);
                self.states.unnormalize(&mut p);
                if self.traces[i].first_plan.is_empty() {
                    self.traces[i].first_plan = p.chunks_exact(s).map(|x| [x[0], x[1]]).collect();
                }
                self.plans[i] = p;
                self.ages[i] = 0;
                self.traces[i].plans[1] += 1;
            }
        }
        // Diffuser's rule: track ŝ_{t+1} (or the lookahead state); the inverse dynamics aims as
        // far along the plan as it reaches; past the plan's end, its last position at rest.
        let mut targets = Vec::with_capacity(b * s);
        for i in 0..b {
            let step_on = self.ages[i] + reach;
            let mut t = step_on;
            let p = &self.plans[i];
            if t < h && self.cfg.lookahead > 0.0 {
                let at = [observations[i * s], observations[i * s + 1]];
                t = lookahead_index(p, s, t, at, self.cfg.lookahead, |x| [x[0], x[1]]);
            }
            self.traces[i].aims.count(t >= h - 1);
            let one_step_on = reach == 1 && t == step_on && t < h;
            self.aimed[i] = one_step_on.then(|| p[t * s..(t + 1) * s].to_vec());
            if t < h {
                targets.extend_from_slice(&p[t * s..(t + 1) * s]);
            } else {
                let mut last = p[(h - 1) * s..h * s].to_vec();
                last[2..].fill(0.0);
                targets.extend(last);
            }
            self.ages[i] += 1;
        }
        match self.cfg.action {
            rule @ (ActionRule::Track | ActionRule::Waypoint) => {
                Ok(follow(rule, observations, &targets, s))
            }
            ActionRule::InverseDynamics => {
                let (mut now, mut next) = (observations.to_vec(), targets);
                self.states.normalize(&mut now);
                self.states.normalize(&mut next);
                Ok(inverse_actions(&self.inverse, &self.actions, &now, &next, self.s, self.device))
            }
        }
    }

    fn trace(&self, i: usize) -> Trace {
        self.traces[i].clone()
    }

    fn aimed(&self, i: usize) -> Option<&[f32]> {
        self.aimed.get(i)?.as_deref()
    }
}

/// The behaviour-cloned policy as a [`Policy`]: the locomotion table's BC row. It plans nothing
/// and takes no goal.
pub struct BcPolicy {
    model: Loaded<Bc>,
    device: Device,
    b: usize,
}

impl BcPolicy {
    /// The policy of a loaded BC checkpoint.
    pub fn new(model: Loaded<Bc>) -> Self {
        let device = model.model.vs.device();
        Self { model, device, b: 0 }
    }
}

impl Policy for BcPolicy {
    fn reset(&mut self, observations: &[f32], goals: &[f32]) -> Result<()> {
        if !goals.is_empty() {
            return Err(invalid("goals", "a cloned policy reaches no goal (the reward protocol)"));
        }
        self.b = observations.len() / self.model.meta.state_dim.max(1) as usize;
        Ok(())
    }

    fn act(&mut self, observations: &[f32]) -> Result<Vec<f32>> {
        let s = self.model.meta.state_dim as usize;
        if observations.len() != self.b * s {
            return Err(invalid("observations", format!("{} values", observations.len())));
        }
        Ok(crate::train::bc::act(
            &self.model.model.nets,
            &self.model.meta,
            observations,
            self.device,
        ))
    }

    fn trace(&self, _: usize) -> Trace {
        Trace::default()
    }
}

#[cfg(test)]
mod tests {
    use super::Tracking;

    #[test]
    fn tracking_is_the_root_mean_square_miss_over_the_steps_compared() {
        let mut t = Tracking::default();
        assert_eq!(t.rms_miss(), None);
        // Misses of length 5 (3-4-0) and 0, then a merged count of one miss of length 1.
        t.add(&[3.0, 4.0, 1.0], &[0.0, 0.0, 1.0]);
        t.add(&[1.0, 1.0, 1.0], &[1.0, 1.0, 1.0]);
        t.merge(Tracking { steps: 1, squared_miss: 1.0 });
        assert_eq!(t.steps, 3);
        assert!((t.rms_miss().unwrap() - (26.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }
}
