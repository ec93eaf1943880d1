//! N envs stepped in one call on several cores, with auto-reset and flat buffers: Maze2D maps
//! ([`Maze2dEnv`]) and the locomotion bodies ([`LocomotionEnv`]) alike, through [`Steppable`].
//!
//! The buffers are contiguous `f32` (and `u8` for flags), row-major with one row per env, allocated
//! once: the step service ([`crate::remote`]) hands them to iceoryx2 as they are. [`VecEnv::step`] reads `actions`, writes
//! `observations`, `rewards`, `dones` and `terminals`, and allocates nothing. An env whose episode
//! ends (a terminal state or the time limit) is reset in the same call: its `dones` flag is 1
//! (`terminals` says which of the two ended it), `final_observations` holds the last observation
//! of the finished episode and `observations` the first of the new one.
//!
//! Env `i` draws from ChaCha8 seeded with `seed` on stream `i`, so a run is a function of the seed
//! and the number of envs, not of the thread count.
//!
//! **Why not rayon** (the issue asked for it, and the first version used it): one step of 64 envs
//! is ~80 µs of work per core, and waking rayon's idle worker for every call cost 25–40 % of the
//! second core (measured: 0.59–0.74 of two free-running threads; BENCHMARKS.md). The envs are
//! therefore split into one contiguous block per thread, and each extra block is stepped by a
//! persistent helper thread that spins briefly between calls (≤ 200 µs, then parks), so a caller
//! stepping in a loop never pays a wake-up.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::env::{ACT_DIM, CompiledMaze, Maze2dEnv, OBS_DIM, seeded_rng};
use crate::locomotion::{CompiledBody, LocomotionEnv};

/// How long an idle helper spins for the next call before it parks.
const HELPER_SPIN: Duration = Duration::from_micros(200);

/// The most action values one env takes (the locomotion bodies have at most 6).
pub const MAX_ACT_DIM: usize = 8;

/// What one env's step gives a [`VecEnv`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RowStep {
    /// The step's reward.
    pub reward: f32,
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode reached its time limit.
    pub truncated: bool,
}

/// An env a [`VecEnv`] steps: fixed sizes, a step on an `f32` row of actions, and a reset.
pub trait Steppable: Send + 'static {
    /// Values per observation.
    fn obs_dim(&self) -> usize;
    /// Values per action (at most [`MAX_ACT_DIM`]).
    fn act_dim(&self) -> usize;
    /// Writes the observation into `row`.
    fn write_obs(&self, row: &mut [f32]);
    /// Steps with `action` (length [`Steppable::act_dim`]).
    fn step_row(&mut self, action: &[f32]) -> RowStep;
    /// Starts a new episode.
    fn reset_episode(&mut self);
}

impl Steppable for Maze2dEnv {
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }

    fn act_dim(&self) -> usize {
        ACT_DIM
    }

    #[inline]
    fn write_obs(&self, row: &mut [f32]) {
        for (dst, src) in row.iter_mut().zip(self.obs()) {
            *dst = src as f32;
        }
    }

    #[inline]
    fn step_row(&mut self, a: &[f32]) -> RowStep {
        let s = self.step([f64::from(a[0]), f64::from(a[1])]);
        RowStep { reward: s.reward as f32, terminated: false, truncated: s.truncated }
    }

    fn reset_episode(&mut self) {
        self.reset();
    }
}

impl Steppable for LocomotionEnv {
    fn obs_dim(&self) -> usize {
        self.body().obs_dim()
    }

    fn act_dim(&self) -> usize {
        self.body().act_dim()
    }

    #[inline]
    fn write_obs(&self, row: &mut [f32]) {
        self.observe_f32(row);
    }

    #[inline]
    fn step_row(&mut self, a: &[f32]) -> RowStep {
        let mut action = [0.0f64; MAX_ACT_DIM];
        for (dst, src) in action.iter_mut().zip(a) {
            *dst = f64::from(*src);
        }
        let t = self.step(&action[..a.len()]);
        RowStep { reward: t.reward as f32, terminated: t.terminated, truncated: t.truncated }
    }

    fn reset_episode(&mut self) {
        self.reset();
    }
}

/// N envs and their step buffers.
pub struct VecEnv<E: Steppable = Maze2dEnv> {
    envs: Vec<E>,
    obs_dim: usize,
    act_dim: usize,
    /// Env index where each block starts; block 0 is stepped by the caller, block `k` by helper
    /// `k − 1`; the last entry is `envs.len()`.
    block_starts: Vec<usize>,
    helpers: Vec<Helper<E>>,
    /// (N, obs) observations after the last call.
    pub observations: Vec<f32>,
    /// (N, obs) last observation of each episode that ended in the last step (valid where `dones`).
    pub final_observations: Vec<f32>,
    /// (N, act) actions for the next step, written by the caller.
    pub actions: Vec<f32>,
    /// (N,) rewards of the last step.
    pub rewards: Vec<f32>,
    /// (N,) 1 where the last step ended the episode (a terminal state or the time limit) and the
    /// env was reset.
    pub dones: Vec<u8>,
    /// (N,) 1 where the last step ended the episode in a terminal state (not the time limit).
    pub terminals: Vec<u8>,
}

impl VecEnv<Maze2dEnv> {
    /// `n` envs of `compiled`, seeded from `seed`, reset, stepped on as many threads as the
    /// machine has cores (at most one per env).
    pub fn new(compiled: &CompiledMaze, n: usize, seed: u64) -> Self {
        Self::with_threads(compiled, n, seed, available_cores())
    }

    /// As [`VecEnv::new`], stepped on `threads` threads (the caller's included).
    pub fn with_threads(compiled: &CompiledMaze, n: usize, seed: u64, threads: usize) -> Self {
        let envs =
            (0..n).map(|i| Maze2dEnv::with_rng(compiled, seeded_rng(seed, i as u64))).collect();
        Self::from_envs(envs, OBS_DIM, ACT_DIM, threads)
    }
}

impl VecEnv<LocomotionEnv> {
    /// `n` envs of the body `compiled`, seeded from `seed` as [`VecEnv::new`], on `threads`
    /// threads.
    pub fn locomotion(compiled: &CompiledBody, n: usize, seed: u64, threads: usize) -> Self {
        let envs =
            (0..n).map(|i| LocomotionEnv::with_rng(compiled, seeded_rng(seed, i as u64))).collect();
        let body = compiled.body;
        Self::from_envs(envs, body.obs_dim(), body.act_dim(), threads)
    }
}

fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |c| c.get())
}

impl<E: Steppable> VecEnv<E> {
    /// Steps `envs` (each of `obs_dim` observations and `act_dim` actions) on `threads` threads.
    fn from_envs(envs: Vec<E>, obs_dim: usize, act_dim: usize, threads: usize) -> Self {
        assert!(act_dim <= MAX_ACT_DIM, "{act_dim} actions per env, at most {MAX_ACT_DIM}");
        let n = envs.len();
        let blocks = threads.clamp(1, n.max(1));
        let block_starts: Vec<usize> = (0..=blocks).map(|k| k * n / blocks).collect();
        let mut vec_env = Self {
            envs,
            obs_dim,
            act_dim,
            helpers: (1..blocks).map(|_| Helper::spawn()).collect(),
            block_starts,
            final_observations: vec![0.0; n * obs_dim],
            observations: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            rewards: vec![0.0; n],
            dones: vec![0; n],
            terminals: vec![0; n],
        };
        vec_env.refresh_observations();
        vec_env
    }
}

impl<E: Steppable> VecEnv<E> {
    /// Number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when there are no envs.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Values per observation.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Values per action.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Threads that step the envs (the caller's included).
    pub fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Rewrites `observations` from the envs (after their state was set from outside).
    pub fn refresh_observations(&mut self) {
        let o = self.obs_dim;
        for (env, row) in self.envs.iter().zip(self.observations.chunks_exact_mut(o)) {
            env.write_obs(row);
        }
    }

    /// The envs.
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// The envs (for targets, tiles, direct inspection).
    pub fn envs_mut(&mut self) -> &mut [E] {
        &mut self.envs
    }

    /// Steps every env with its row of `actions`: block 0 on the calling thread, the others on
    /// the helpers, all at once.
    pub fn step(&mut self) {
        // Every view below derives from these base pointers (`Vec::as_mut_ptr` creates no
        // reference to the whole buffer), so the blocks stay disjoint borrows.
        let base = Block {
            envs: self.envs.as_mut_ptr(),
            obs: self.observations.as_mut_ptr(),
            fin: self.final_observations.as_mut_ptr(),
            act: self.actions.as_ptr(),
            rew: self.rewards.as_mut_ptr(),
            done: self.dones.as_mut_ptr(),
            term: self.terminals.as_mut_ptr(),
            len: self.envs.len(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
        };
        for (k, helper) in self.helpers.iter().enumerate() {
            helper.post(base.sub_block(self.block_starts[k + 1], self.block_starts[k + 2]));
        }
        // Waits for every helper even if the caller's own block panics, so no helper is left
        // writing into buffers that unwinding frees.
        let _wait = WaitForHelpers(&self.helpers);
        // SAFETY: block 0 is disjoint from the posted blocks, and `&mut self` keeps all of them
        // alive and otherwise untouched until `_wait` has seen every helper finish.
        unsafe { base.sub_block(0, self.block_starts[1]).step() };
    }
}

/// The rows of one block's buffers.
struct Rows<'a> {
    obs: &'a mut [f32],
    fin: &'a mut [f32],
    act: &'a [f32],
    rew: &'a mut [f32],
    done: &'a mut [u8],
    term: &'a mut [u8],
}

/// Steps one contiguous block of envs with their rows of the buffers.
fn step_block<E: Steppable>(envs: &mut [E], rows: Rows<'_>, obs_dim: usize, act_dim: usize) {
    for (i, env) in envs.iter_mut().enumerate() {
        let s = env.step_row(&rows.act[i * act_dim..(i + 1) * act_dim]);
        let ended = s.terminated || s.truncated;
        rows.rew[i] = s.reward;
        rows.done[i] = u8::from(ended);
        rows.term[i] = u8::from(s.terminated);
        if ended {
            env.write_obs(&mut rows.fin[i * obs_dim..(i + 1) * obs_dim]);
            env.reset_episode();
        }
        env.write_obs(&mut rows.obs[i * obs_dim..(i + 1) * obs_dim]);
    }
}

/// Raw views of one block of a [`VecEnv`]'s envs and buffers, handed to a helper for one call.
struct Block<E> {
    envs: *mut E,
    obs: *mut f32,
    fin: *mut f32,
    act: *const f32,
    rew: *mut f32,
    done: *mut u8,
    term: *mut u8,
    len: usize,
    obs_dim: usize,
    act_dim: usize,
}

// SAFETY: a `Block` is only sent to a helper by `VecEnv::step`, which holds `&mut VecEnv` until
// the helper reports the block done; the block's ranges are disjoint from every other block's.
// The envs themselves are `Send` (`Steppable: Send`; MuJoCo data is owned, models behind `Arc`s).
unsafe impl<E: Send> Send for Block<E> {}

// The claim above relies on this: both env kinds may move to another thread.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Maze2dEnv>();
    assert_send::<LocomotionEnv>();
};

impl<E: Steppable> Block<E> {
    /// Envs `start..end` of this block (`start ≤ end ≤ len`).
    fn sub_block(&self, start: usize, end: usize) -> Block<E> {
        debug_assert!(start <= end && end <= self.len);
        let (od, ad) = (self.obs_dim, self.act_dim);
        // `wrapping_add` keeps this safe to call; the offsets stay inside the allocations.
        Block {
            envs: self.envs.wrapping_add(start),
            obs: self.obs.wrapping_add(start * od),
            fin: self.fin.wrapping_add(start * od),
            act: self.act.wrapping_add(start * ad),
            rew: self.rew.wrapping_add(start),
            done: self.done.wrapping_add(start),
            term: self.term.wrapping_add(start),
            len: end - start,
            obs_dim: od,
            act_dim: ad,
        }
    }

    /// Steps the block's envs.
    ///
    /// # Safety
    /// The block must come from [`Block::sub_block`] of a live `VecEnv`'s base block, and no other
    /// thread may touch its ranges until this returns.
    unsafe fn step(self) {
        let (n, od, ad) = (self.len, self.obs_dim, self.act_dim);
        // SAFETY: the caller's contract; each range holds `len` rows of its buffer.
        let (envs, rows) = unsafe {
            (
                std::slice::from_raw_parts_mut(self.envs, n),
                Rows {
                    obs: std::slice::from_raw_parts_mut(self.obs, n * od),
                    fin: std::slice::from_raw_parts_mut(self.fin, n * od),
                    act: std::slice::from_raw_parts(self.act, n * ad),
                    rew: std::slice::from_raw_parts_mut(self.rew, n),
                    done: std::slice::from_raw_parts_mut(self.done, n),
                    term: std::slice::from_raw_parts_mut(self.term, n),
                },
            )
        };
        step_block(envs, rows, od, ad);
    }
}

/// What the caller and one helper share.
struct Mailbox<E> {
    /// The block of the current call; written before `posted` is bumped.
    block: std::sync::Mutex<Option<Block<E>>>,
    /// Calls posted so far.
    posted: AtomicU64,
    /// Calls the helper has finished.
    finished: AtomicU64,
    /// Set when the `VecEnv` is dropped.
    stop: AtomicBool,
}

/// A persistent thread that steps one block per call.
struct Helper<E> {
    mailbox: Arc<Mailbox<E>>,
    thread: Option<JoinHandle<()>>,
}

impl<E: Steppable> Helper<E> {
    fn spawn() -> Self {
        let mailbox = Arc::new(Mailbox {
            block: std::sync::Mutex::new(None),
            posted: AtomicU64::new(0),
            finished: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        });
        let theirs = mailbox.clone();
        let thread = std::thread::Builder::new()
            .name("vec-env-step".into())
            .spawn(move || helper_loop(&theirs))
            .expect("spawning a VecEnv stepping thread");
        Self { mailbox, thread: Some(thread) }
    }

    fn post(&self, block: Block<E>) {
        *self.mailbox.block.lock().unwrap_or_else(|e| e.into_inner()) = Some(block);
        self.mailbox.posted.fetch_add(1, Ordering::Release);
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }
}

impl<E> Helper<E> {
    /// Spins until the helper has finished every posted call.
    fn wait(&self) {
        let target = self.mailbox.posted.load(Ordering::Relaxed);
        let mut spins = 0u32;
        while self.mailbox.finished.load(Ordering::Acquire) < target {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(4096) {
                let dead = self.thread.as_ref().is_none_or(|t| t.is_finished());
                assert!(!dead, "a VecEnv stepping thread died");
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

impl<E> Drop for Helper<E> {
    fn drop(&mut self) {
        self.mailbox.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// Waits for every helper when dropped.
struct WaitForHelpers<'a, E>(&'a [Helper<E>]);

impl<E> Drop for WaitForHelpers<'_, E> {
    fn drop(&mut self) {
        for h in self.0 {
            h.wait();
        }
    }
}

fn helper_loop<E: Steppable>(mailbox: &Mailbox<E>) {
    let mut done = 0u64;
    loop {
        // Spin briefly for the next call (a stepping loop posts again within microseconds), then
        // park until `post` unparks us.
        let idle_since = Instant::now();
        while mailbox.posted.load(Ordering::Acquire) == done {
            if mailbox.stop.load(Ordering::Acquire) {
                return;
            }
            if idle_since.elapsed() < HELPER_SPIN {
                std::hint::spin_loop();
            } else {
                std::thread::park_timeout(Duration::from_millis(50));
            }
        }
        done += 1;
        let block = mailbox.block.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(b) = block {
            // SAFETY: `VecEnv::step` posted this block and waits for `finished` before it
            // touches the block's ranges again or frees them.
            unsafe { b.step() };
        }
        mailbox.finished.store(done, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(threads: usize, seed: u64) -> (Vec<f32>, Vec<f32>, usize) {
        let compiled = CompiledMaze::by_name("maze2d-umaze").unwrap();
        let mut v = VecEnv::with_threads(&compiled, 16, seed, threads);
        assert_eq!(v.threads(), threads);
        let mut rewards = Vec::new();
        let mut resets = 0;
        for t in 0..700 {
            for (i, a) in v.actions.chunks_exact_mut(2).enumerate() {
                a[0] = ((t + i) as f32 * 0.05).sin();
                a[1] = ((t * 3 + i) as f32 * 0.02).cos();
            }
            v.step();
            rewards.extend_from_slice(&v.rewards);
            resets += v.dones.iter().filter(|&&d| d == 1).count();
        }
        (v.observations.clone(), rewards, resets)
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let one = rollout(1, 5);
        assert_eq!(one, rollout(2, 5));
        assert_eq!(one, rollout(3, 5));
        assert_ne!(one.0, rollout(1, 6).0);
    }

    #[test]
    fn auto_reset_at_the_time_limit() {
        // 700 steps with a 300-step limit: every env resets exactly twice.
        let (_, _, resets) = rollout(2, 1);
        assert_eq!(resets, 16 * 2);
    }

    #[test]
    fn matches_single_envs_stepped_alone() {
        let compiled = CompiledMaze::by_name("maze2d-medium").unwrap();
        let mut v = VecEnv::with_threads(&compiled, 3, 9, 2);
        let mut singles: Vec<_> =
            (0..3).map(|i| Maze2dEnv::with_rng(&compiled, seeded_rng(9, i))).collect();
        for t in 0..20 {
            v.actions
                .iter_mut()
                .enumerate()
                .for_each(|(k, a)| *a = ((t * 7 + k) % 5) as f32 * 0.4 - 1.0);
            v.step();
            for (i, env) in singles.iter_mut().enumerate() {
                let a = [f64::from(v.actions[2 * i]), f64::from(v.actions[2 * i + 1])];
                let o = env.step(a).obs;
                let row: Vec<f32> = o.iter().map(|&x| x as f32).collect();
                assert_eq!(&v.observations[4 * i..4 * i + 4], &row[..]);
            }
        }
    }

    #[test]
    fn locomotion_envs_end_on_termination_reset_and_say_why() {
        use crate::locomotion::Body;
        let compiled = CompiledBody::load(Body::Hopper).unwrap();
        let (n, od, ad) = (4, Body::Hopper.obs_dim(), Body::Hopper.act_dim());
        let mut v = VecEnv::locomotion(&compiled, n, 2, 2);
        assert_eq!((v.obs_dim(), v.act_dim(), v.threads()), (od, ad, 2));
        let mut singles: Vec<_> =
            (0..n).map(|i| LocomotionEnv::with_rng(&compiled, seeded_rng(2, i as u64))).collect();
        let (mut ends, mut o) = (0, vec![0.0f32; od]);
        for t in 0..300 {
            for (k, a) in v.actions.iter_mut().enumerate() {
                *a = ((t * 5 + k) % 7) as f32 / 3.0 - 1.0;
            }
            v.step();
            for (i, env) in singles.iter_mut().enumerate() {
                let a: Vec<f64> =
                    v.actions[ad * i..ad * (i + 1)].iter().map(|&x| x.into()).collect();
                let s = env.step(&a);
                assert_eq!(v.rewards[i], s.reward as f32);
                assert_eq!((v.dones[i] == 1, v.terminals[i] == 1), (s.terminated, s.terminated));
                env.observe_f32(&mut o);
                if s.terminated {
                    assert_eq!(&v.final_observations[od * i..od * (i + 1)], &o[..]);
                    env.reset();
                    env.observe_f32(&mut o);
                    ends += 1;
                }
                assert_eq!(&v.observations[od * i..od * (i + 1)], &o[..]);
            }
        }
        assert!(ends >= n, "every hopper falls within 300 steps of these actions: {ends} ends");
    }

    #[test]
    fn more_threads_than_envs_and_no_envs() {
        let compiled = CompiledMaze::by_name("maze2d-open").unwrap();
        let mut v = VecEnv::with_threads(&compiled, 2, 0, 8);
        assert_eq!(v.threads(), 2);
        v.step();
        let mut empty = VecEnv::with_threads(&compiled, 0, 0, 4);
        empty.step();
        assert!(empty.is_empty());
    }
}
