//! What the preprocessing allocates per frame after warm-up, at the official size (one camera
//! of 1600x900 -> 640x352), with the counting allocator of `aligndrive-testkit`. The
//! frame-sized buffers are the preprocessor's own, allocated at construction, and the resize's
//! coefficient tables are made with it: without the JPEG round trip a frame allocates nothing.
//! The JPEG crates allocate their working state on every call (`jpeg_encoder::Encoder::encode`,
//! `zune_jpeg::JpegDecoder`; neither API lets a caller keep it, docs/camera-input.md §5): the
//! test reports that count and requires it to be freed within the call (nothing grows).

use aligndrive_camera::Preprocessor;
use aligndrive_camera::jpeg::JpegRoundTrip;
use aligndrive_config::InputConfig;
use aligndrive_testkit::alloc_count;

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

fn frame() -> Vec<u8> {
    (0..1600 * 900 * 3)
        .map(|k: usize| ((k * 13 + k / 4801 * 7) % 256) as u8)
        .collect()
}

#[test]
fn only_the_jpeg_crates_allocate_per_frame_and_free_it_within_the_call() {
    let f = frame();
    for jpeg in [false, true] {
        let input = InputConfig {
            jpeg_round_trip: jpeg,
            ..InputConfig::default()
        };
        let mut p = Preprocessor::new(&input, 1, 640, 352).unwrap();
        let mut img = vec![0.0f32; p.input_len()];
        p.images(&f, &mut img).unwrap(); // warm-up
        let (c0, l0) = (alloc_count::allocations(), alloc_count::live_bytes());
        p.images(&f, &mut img).unwrap();
        let (calls, live) = (
            alloc_count::allocations() - c0,
            alloc_count::live_bytes() - l0,
        );
        eprintln!(
            "per camera and frame (jpeg round trip {jpeg}): {calls} allocations, {live} B still \
             held after the call"
        );
        assert_eq!(live, 0, "a buffer grew or leaked per frame");
        if !jpeg {
            assert_eq!(
                calls, 0,
                "resize, crop and normalisation allocated {calls} times"
            );
        }
    }
    // The JPEG round trip alone: all of the preprocessing's allocations are its crates'.
    let mut rt = JpegRoundTrip::new(20, 1600, 900).unwrap();
    let mut out = vec![0u8; f.len()];
    rt.run(&f, &mut out).unwrap();
    let c0 = alloc_count::allocations();
    rt.run(&f, &mut out).unwrap();
    let calls = alloc_count::allocations() - c0;
    eprintln!("JPEG q20 round trip of one 1600x900 frame: {calls} allocations");
    assert!(
        calls > 0,
        "the JPEG crates allocate per call: if not, tighten this test to 0"
    );
}
