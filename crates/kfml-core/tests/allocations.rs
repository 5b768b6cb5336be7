//! Heap allocations per sample of the estimator's steady state (issue 18, Must-have 3), counted
//! by a global allocator that wraps the system's. One test function, so no other test of this
//! binary allocates while it counts.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use kfml_core::data::parse_csv;
use kfml_core::estimator::{Estimator, EstimatorConfig};
use kfml_core::model::Model;

/// The system allocator, counting allocations (and reallocations, which may move).
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations per sample over samples `from..to` of case a (seed 1), after stepping the ones
/// before, with `cfg`.
fn per_sample(cfg: EstimatorConfig, from: usize, to: usize) -> f64 {
    let model = Model::from_json(
        include_str!("../../../config/models/robot-joint.json"),
        "robot-joint.json",
    )
    .unwrap();
    let data = parse_csv(
        include_str!("../../../tests/data/case_a_seed1.data.csv"),
        &model,
        "case a",
    )
    .unwrap();
    let mut est = Estimator::new("alloc", Arc::new(model), cfg);
    for k in 0..from {
        est.step_data(&data, k, true).unwrap();
    }
    let before = allocations();
    for k in from..to {
        // The estimate (the wire value) is dropped unserialised: JSON is not counted here.
        let e = est.step_data(&data, k, true).unwrap();
        assert!(e.fit.is_some(), "sample {k} was fitted");
    }
    (allocations() - before) as f64 / (to - from) as f64
}

#[test]
fn steady_state_allocations_per_sample() {
    // Samples 60–99 of case a: warm fits of healthy windows, before the fault at t = 10 s.
    let healthy = per_sample(EstimatorConfig::default(), 60, 100);
    let no_smooth = per_sample(
        EstimatorConfig {
            smooth: false,
            ..EstimatorConfig::default()
        },
        60,
        100,
    );
    println!("allocations per sample: {healthy:.1} (default), {no_smooth:.1} (smooth: false)");
    // Issue 18 sets 0 outside JSON as the target; this is the count reached so far, kept as a
    // ceiling so that no change adds allocations to the step unnoticed.
    assert!(
        healthy <= CEILING,
        "{healthy:.1} allocations per sample (ceiling {CEILING})"
    );
    assert!(
        no_smooth < healthy,
        "the smoothed window allocates: {no_smooth} vs {healthy}"
    );
}

/// The ceiling the test holds: 147.7 allocations per sample measured when it was written, 141.7
/// once the running filter and the window pass stopped cloning their states (the optimiser's
/// state and line search, each pass's per-step tables, the estimate's values remain).
const CEILING: f64 = 142.0;
