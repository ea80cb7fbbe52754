//! Recording spans allocates nothing once warm (the layer writes into its preallocated buffer;
//! the registry reuses its span slots).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use aligndrive_telemetry::SpanRecorder;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::{Layer, Registry};

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

struct Counting;

// SAFETY: forwards to the system allocator; only counts (per thread, so that other test
// threads do not interfere).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn frame() {
    let _stage = tracing::info_span!("perception").entered();
    {
        let _b = tracing::trace_span!("backbone").entered();
    }
    for layer in 0..6u64 {
        let _l = tracing::trace_span!("decoder_layer", layer).entered();
        let _d = tracing::trace_span!("deformable_aggregation").entered();
    }
}

#[test]
fn recording_spans_does_not_allocate_once_warm() {
    let rec = SpanRecorder::new(4096);
    let filter: Targets = "trace".parse().expect("filter");
    let sub = Registry::default().with(rec.layer().with_filter(filter));
    tracing::subscriber::with_default(sub, || {
        for _ in 0..10 {
            frame();
        }
        let before = ALLOCS.with(Cell::get);
        for _ in 0..100 {
            frame();
        }
        let after = ALLOCS.with(Cell::get);
        assert_eq!(after - before, 0, "allocations while recording 1400 spans");
        // The counter works: copying the records out does allocate.
        let _copy = rec.records();
        assert!(ALLOCS.with(Cell::get) > after);
    });
    assert_eq!(rec.records().len(), 110 * 14);
}
