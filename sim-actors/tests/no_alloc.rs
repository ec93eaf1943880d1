//! `VecEnv::step` allocates nothing: a counting global allocator sees no allocation across many
//! steps on 2 threads (auto-resets included). Its own test binary, because the allocator is
//! process-wide.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use hdmi_sim::{CompiledMaze, VecEnv};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_allocates_nothing() {
    {
        let compiled = CompiledMaze::by_name("maze2d-umaze").expect("known map");
        let mut v = VecEnv::with_threads(&compiled, 64, 0, 2);
        for a in v.actions.iter_mut() {
            *a = 0.7;
        }
        for _ in 0..50 {
            v.step();
        }
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        // 700 steps: every env passes its 300-step time limit twice and auto-resets.
        let mut resets = 0;
        for _ in 0..700 {
            v.step();
            resets += v.dones.iter().map(|&d| usize::from(d)).sum::<usize>();
        }
        let allocated = ALLOCATIONS.load(Ordering::Relaxed) - before;
        assert_eq!(resets, 64 * 2, "the measured steps include auto-resets");
        assert_eq!(allocated, 0, "{allocated} allocations in 700 steps of 64 envs");
    }
}
