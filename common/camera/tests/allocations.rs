//! What the preprocessing allocates per frame after warm-up, at the official size (one camera
//! of 1600x900 -> 640x352): the frame-sized buffers are the preprocessor's own, allocated at
//! construction; the crates' small per-call temporaries are counted and reported (see
//! docs/camera-input.md §5) and must be freed within the call (nothing grows per frame).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, AtomicUsize, Ordering};

use aligndrive_camera::Preprocessor;
use aligndrive_config::InputConfig;

struct Counting;

static CALLS: AtomicUsize = AtomicUsize::new(0);
static BYTES: AtomicUsize = AtomicUsize::new(0);
static LIVE: AtomicIsize = AtomicIsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        CALLS.fetch_add(1, Ordering::Relaxed);
        BYTES.fetch_add(l.size(), Ordering::Relaxed);
        LIVE.fetch_add(l.size() as isize, Ordering::Relaxed);
        // SAFETY: same layout as asked.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size() as isize, Ordering::Relaxed);
        // SAFETY: allocated by `alloc` with this layout.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn frame() -> Vec<u8> {
    (0..1600 * 900 * 3)
        .map(|k: usize| ((k * 13 + k / 4801 * 7) % 256) as u8)
        .collect()
}

#[test]
fn per_frame_temporaries_are_small_and_freed() {
    for jpeg in [false, true] {
        let input = InputConfig {
            jpeg_round_trip: jpeg,
            ..InputConfig::default()
        };
        let mut p = Preprocessor::new(&input, 1, 640, 352).unwrap();
        let f = frame();
        let mut img = vec![0.0f32; p.input_len()];
        p.images(&f, &mut img).unwrap(); // warm-up
        let (c0, b0, l0) = (
            CALLS.load(Ordering::Relaxed),
            BYTES.load(Ordering::Relaxed),
            LIVE.load(Ordering::Relaxed),
        );
        p.images(&f, &mut img).unwrap();
        let (calls, bytes, live) = (
            CALLS.load(Ordering::Relaxed) - c0,
            BYTES.load(Ordering::Relaxed) - b0,
            LIVE.load(Ordering::Relaxed) - l0,
        );
        eprintln!(
            "per camera and frame (jpeg round trip {jpeg}): {calls} allocations, {} kB, {live} B \
             still held after the call",
            bytes / 1024
        );
        assert_eq!(live, 0, "a buffer grew or leaked per frame");
        // Far below one frame: no frame-sized buffer is allocated per frame.
        assert!(bytes < 1600 * 900 * 3 / 2, "{bytes} bytes per frame");
    }
}
