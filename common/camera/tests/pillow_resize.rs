//! The project's preprocessing against Pillow 10.4 itself, on the committed fixture written by
//! `tests/reference/make_resize_fixture.py` (a 400x225 BGR image, scale 0.4 as 1600x900 ->
//! 640x360; Pillow's resize; libjpeg-turbo's quality-20 round trip through Pillow, which uses
//! the library and defaults OpenCV's `imencode`/`imdecode` use).
//!
//! Asserted: our resize is within 1 (u8) of Pillow's everywhere, our JPEG round trip equals
//! libjpeg-turbo's byte for byte, and the whole JPEG + resize chain is within 1 of Pillow's.
//!
//! A second fixture from the same script, `libjpeg_turbo_round_trips.bin`, holds libjpeg-turbo
//! 3.0.3's round trips of small images on the format's other code paths (odd sides, partial
//! blocks, a chroma plane two samples wide, a single pixel, the tiny config's frame, both
//! branches of the quality scaling and the baseline limit): each must match byte for byte, in
//! the AVX2 and the baseline build.

use aligndrive_camera::jpeg::JpegRoundTrip;
use aligndrive_camera::resize::PillowBicubic;

struct Fixture {
    w: usize,
    h: usize,
    ow: usize,
    oh: usize,
    quality: u8,
    image: Vec<u8>,
    resized: Vec<u8>,
    jpeg: Vec<u8>,
    jpeg_resized: Vec<u8>,
}

fn fixture() -> Fixture {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/pillow_resize.bin"
    );
    let bytes = std::fs::read(path).unwrap_or_else(|e| {
        panic!("{path}: {e}; regenerate it with tests/reference/make_resize_fixture.py")
    });
    assert_eq!(&bytes[..8], b"ADRSZ001", "{path}: not a resize fixture");
    let word =
        |i: usize| u32::from_le_bytes(bytes[8 + 4 * i..12 + 4 * i].try_into().unwrap()) as usize;
    let (w, h, ow, oh, q) = (word(0), word(1), word(2), word(3), word(4));
    let (big, small) = (w * h * 3, ow * oh * 3);
    let mut at = 28;
    let mut take = |n: usize| {
        let v = bytes[at..at + n].to_vec();
        at += n;
        v
    };
    let f = Fixture {
        w,
        h,
        ow,
        oh,
        quality: q as u8,
        image: take(big),
        resized: take(small),
        jpeg: take(big),
        jpeg_resized: take(small),
    };
    assert_eq!(at, bytes.len(), "{path}: trailing bytes");
    f
}

/// (max, mean, share of values that differ) of |a − b|.
fn diff(a: &[u8], b: &[u8]) -> (u8, f64, f64) {
    assert_eq!(a.len(), b.len());
    let max = a
        .iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap_or(0);
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    let n = a.iter().zip(b).filter(|(x, y)| x != y).count();
    (max, sum as f64 / a.len() as f64, n as f64 / a.len() as f64)
}

#[test]
fn resize_is_within_one_of_pillow() {
    let f = fixture();
    assert_eq!(
        (f.w * 2, f.h * 2),
        (f.ow * 5, f.oh * 5),
        "the fixture keeps the 0.4 scale"
    );
    let mut r = PillowBicubic::new(f.w, f.h, f.ow, f.oh).unwrap();
    let mut out = vec![0u8; f.ow * f.oh * 3];
    r.run(&f.image, &mut out).unwrap();
    let (max, mean, share) = diff(&out, &f.resized);
    eprintln!(
        "resize vs Pillow 10.4 BICUBIC ({}x{} -> {}x{}): max |d| = {max}, mean |d| = {mean:.5}, \
         {:.3}% of values differ",
        f.w,
        f.h,
        f.ow,
        f.oh,
        share * 100.0
    );
    assert!(max <= 1, "max difference to Pillow {max} > 1");
    // The same on the JPEG-degraded image (what the official agent resizes).
    r.run(&f.jpeg, &mut out).unwrap();
    let (max, mean, _) = diff(&out, &f.jpeg_resized);
    eprintln!("resize of the JPEG image vs Pillow: max |d| = {max}, mean |d| = {mean:.5}");
    assert!(max <= 1, "max difference to Pillow {max} > 1");
}

#[test]
fn jpeg_round_trip_is_bit_exact_with_libjpeg_turbo() {
    let f = fixture();
    let mut rt = JpegRoundTrip::new(f.quality, f.w, f.h).unwrap();
    let mut ours = vec![0u8; f.image.len()];
    rt.run(&f.image, &mut ours).unwrap();
    let (max, mean, share) = diff(&ours, &f.jpeg);
    let (_, err_ours, _) = diff(&ours, &f.image);
    let (_, err_turbo, _) = diff(&f.jpeg, &f.image);
    eprintln!(
        "JPEG q{} round trip vs libjpeg-turbo: max |d| = {max}, mean |d| = {mean:.3}, {:.1}% \
         differ; error to the original: ours {err_ours:.3}, libjpeg-turbo {err_turbo:.3}",
        f.quality,
        share * 100.0,
    );
    // libjpeg-turbo's lossy core with its settings: the same bytes.
    assert_eq!(
        max, 0,
        "the round trip differs from libjpeg-turbo's (mean {mean})"
    );
    // The whole chain of the official agent up to the crop.
    let mut r = PillowBicubic::new(f.w, f.h, f.ow, f.oh).unwrap();
    let mut out = vec![0u8; f.ow * f.oh * 3];
    r.run(&ours, &mut out).unwrap();
    let (max, mean, _) = diff(&out, &f.jpeg_resized);
    eprintln!("JPEG + resize vs libjpeg-turbo + Pillow: max |d| = {max}, mean |d| = {mean:.3}");
    assert!(
        max <= 1,
        "the chain differs from libjpeg-turbo + Pillow by {max}"
    );
}

/// Little-endian u32 at `at`.
fn u32_at(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]) as usize
}

#[test]
fn every_jpeg_case_matches_libjpeg_turbo_byte_for_byte() {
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
        let mut got = vec![0u8; n];
        JpegRoundTrip::new(q as u8, w, h)
            .expect("round trip")
            .run(image, &mut got)
            .expect("run");
        let (max, _, share) = diff(&got, want);
        eprintln!(
            "{w}x{h} q{q}: {:.2}% of {n} bytes differ from libjpeg-turbo (max {max})",
            share * 100.0
        );
        assert_eq!(
            max, 0,
            "{w}x{h} at quality {q}: the round trip differs from libjpeg-turbo's"
        );
        // The baseline build (the AVX2 one ran above where the CPU has it), then a second
        // frame through the same buffers: the same bytes.
        let mut baseline = JpegRoundTrip::new(q as u8, w, h)
            .expect("round trip")
            .with_avx2(false);
        let mut again = vec![0u8; n];
        for frame in 0..2 {
            baseline.run(image, &mut again).expect("run");
            assert_eq!(
                again, got,
                "{w}x{h}: the baseline build's frame {frame} differs"
            );
        }
    }
    assert_eq!(at, bytes.len(), "trailing bytes in the fixture");
}
