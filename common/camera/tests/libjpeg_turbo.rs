//! The JPEG round trip against libjpeg-turbo 3.0.3's own (through Pillow 10.4.0, the defaults
//! OpenCV uses), byte for byte, on the sizes and qualities that take the format's other code
//! paths: odd sides, partial blocks, a chroma plane two samples wide, a single pixel, the tiny
//! config's frame, both branches of the quality scaling and the baseline limit
//! (`tests/reference/make_jpeg_fixture.py` writes the fixture).

use aligndrive_camera::jpeg::JpegRoundTrip;

/// Little-endian u32 at `at`.
fn u32_at(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]) as usize
}

#[test]
fn every_case_matches_libjpeg_turbo_byte_for_byte() {
    let bytes = include_bytes!("fixtures/libjpeg_turbo_round_trips.bin");
    assert_eq!(&bytes[..8], b"ADJPG001", "not a round-trip fixture");
    let cases = u32_at(bytes, 8);
    let mut at = 12;
    for _ in 0..cases {
        let (w, h, q) = (
            u32_at(bytes, at),
            u32_at(bytes, at + 4),
            u32_at(bytes, at + 8),
        );
        at += 12;
        let n = w * h * 3;
        let (image, want) = (&bytes[at..at + n], &bytes[at + n..at + 2 * n]);
        at += 2 * n;
        let mut rt = JpegRoundTrip::new(q as u8, w, h).expect("round trip");
        let mut got = vec![0u8; n];
        rt.run(image, &mut got).expect("run");
        // The baseline build (the AVX2 one ran above where the CPU has it): the same bytes.
        let mut baseline = vec![0u8; n];
        JpegRoundTrip::new(q as u8, w, h)
            .expect("round trip")
            .with_avx2(false)
            .run(image, &mut baseline)
            .expect("run");
        assert_eq!(
            baseline, got,
            "{w}x{h}: the baseline and the AVX2 builds differ"
        );
        let differ = got.iter().zip(want).filter(|(a, b)| a != b).count();
        let max = got
            .iter()
            .zip(want)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        eprintln!("{w}x{h} q{q}: {differ} of {n} bytes differ from libjpeg-turbo (max {max})");
        assert_eq!(
            differ, 0,
            "{w}x{h} at quality {q}: {differ} bytes differ, max {max}"
        );
        // A second frame through the same buffers gives the same bytes.
        let mut again = vec![0u8; n];
        rt.run(image, &mut again).expect("run");
        assert_eq!(
            again, got,
            "{w}x{h}: the second frame differs from the first"
        );
    }
    assert_eq!(at, bytes.len(), "trailing bytes in the fixture");
}
