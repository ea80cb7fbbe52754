//! What the preprocessing allocates per frame after warm-up, at the official size (one camera
//! of 1600x900 -> 640x352), with the counting allocator of `aligndrive-testkit`: nothing, with
//! and without the JPEG round trip. The frame-sized buffers, the JPEG planes and the resize's
//! coefficient tables are the preprocessor's own, made at construction.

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
fn the_preprocessing_allocates_nothing_per_frame_with_or_without_the_jpeg_round_trip() {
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
        assert_eq!(
            calls, 0,
            "the preprocessing (JPEG round trip {jpeg}) allocated {calls} times per frame"
        );
    }
    // The JPEG round trip alone, from its first frame on.
    let mut rt = JpegRoundTrip::new(20, 1600, 900).unwrap();
    let mut out = vec![0u8; f.len()];
    let c0 = alloc_count::allocations();
    rt.run(&f, &mut out).unwrap();
    let calls = alloc_count::allocations() - c0;
    eprintln!("JPEG q20 round trip of one 1600x900 frame: {calls} allocations");
    assert_eq!(calls, 0, "the JPEG round trip allocated {calls} times");
}
